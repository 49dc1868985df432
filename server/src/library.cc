#include "library.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <limits>
#include <list>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <shared_mutex>
#include <unordered_map>
#include <unordered_set>
#include <utility>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "odu/core/calibration.h"
#include "odu/core/training_sample.h"
#include "odu/storage/sha256.h"

namespace odu::server {
namespace {

int64_t NowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

double NowSeconds() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

absl::Status Annotate(const absl::Status& s, const std::string& what) {
  if (s.ok()) return s;
  return absl::Status(s.code(), absl::StrCat(what, ": ", std::string(s.message())));
}

}  // namespace

// ---------------------------------------------------------------------------------------------

absl::Status LibraryOptions::Validate() const {
  if (absl::Status s = model.Validate(); !s.ok()) return s;
  if (absl::Status s = recognizer.Validate(); !s.ok()) return s;
  if (calibration_queries < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("calibration_queries is ", calibration_queries, ", must be >= 0"));
  }
  if (load_threads < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("load_threads is ", load_threads, ", must be >= 1"));
  }
  if (retrain_threads < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("retrain_threads is ", retrain_threads, ", must be >= 1"));
  }
  return absl::OkStatus();
}

std::string ModelParametersJson(const core::ModelOptions& o, const ModelInfo& info) {
  nlohmann::json j;
  j["tree"] = {{"branching", o.tree.branching},
               {"levels", o.tree.levels},
               {"seed", o.tree.seed},
               {"max_iterations", o.tree.max_iterations}};
  const core::FeatureOptions& f = o.features;
  j["features"] = {{"max_image_side", f.max_image_side},
                   {"min_image_side", f.min_image_side},
                   {"upsample_first_octave", f.upsample_first_octave},
                   {"contrast_threshold", f.contrast_threshold},
                   {"edge_threshold", f.edge_threshold},
                   {"max_keypoints", f.max_keypoints},
                   {"root_sift", f.root_sift}};
  j["index"] = {{"stop_word_fraction", o.index.stop_word_fraction},
                {"idf_refresh_fraction", o.index.idf_refresh_fraction}};
  j["max_training_descriptors"] = o.max_training_descriptors;
  j["stats"] = {{"words", info.words},
                {"views", info.views},
                {"objects", info.objects},
                {"training_descriptors", info.training_descriptors},
                {"build_seconds", info.build_seconds}};
  return j.dump();
}

absl::StatusOr<core::ModelOptions> ParseModelParameters(const std::string& text, ModelInfo* info) {
  nlohmann::json j = nlohmann::json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded() || !j.is_object()) {
    return absl::DataLossError("model parameters are not a JSON object");
  }
  core::ModelOptions o;
  try {
    o.tree.branching = j.at("tree").at("branching").get<int>();
    o.tree.levels = j.at("tree").at("levels").get<int>();
    o.tree.seed = j.at("tree").at("seed").get<uint64_t>();
    o.tree.max_iterations = j.at("tree").at("max_iterations").get<int>();
    const nlohmann::json& f = j.at("features");
    o.features.max_image_side = f.at("max_image_side").get<int>();
    o.features.min_image_side = f.at("min_image_side").get<int>();
    o.features.upsample_first_octave = f.at("upsample_first_octave").get<bool>();
    o.features.contrast_threshold = f.at("contrast_threshold").get<double>();
    o.features.edge_threshold = f.at("edge_threshold").get<double>();
    o.features.max_keypoints = f.at("max_keypoints").get<int>();
    o.features.root_sift = f.at("root_sift").get<bool>();
    o.index.stop_word_fraction = j.at("index").at("stop_word_fraction").get<double>();
    o.index.idf_refresh_fraction = j.at("index").at("idf_refresh_fraction").get<double>();
    o.max_training_descriptors = j.at("max_training_descriptors").get<int>();
    if (info != nullptr) {
      const nlohmann::json& s = j.at("stats");
      info->branching = o.tree.branching;
      info->levels = o.tree.levels;
      info->seed = o.tree.seed;
      info->words = s.at("words").get<uint64_t>();
      info->views = s.at("views").get<uint64_t>();
      info->objects = s.at("objects").get<uint64_t>();
      info->training_descriptors = s.at("training_descriptors").get<uint64_t>();
      info->build_seconds = s.at("build_seconds").get<double>();
    }
  } catch (const nlohmann::json::exception& e) {
    return absl::DataLossError(absl::StrCat("model parameters: ", e.what()));
  }
  return o;
}

// ---------------------------------------------------------------------------------------------

RetrainStatus RetrainJob::status() const {
  std::lock_guard<std::mutex> lock(mu_);
  return status_;
}

uint64_t RetrainJob::Subscribe(Listener listener) {
  RetrainStatus now;
  uint64_t handle;
  {
    std::lock_guard<std::mutex> lock(mu_);
    handle = next_handle_++;
    listeners_.emplace(handle, listener);
    now = status_;
  }
  listener(now);
  return handle;
}

void RetrainJob::Unsubscribe(uint64_t handle) {
  std::lock_guard<std::mutex> lock(mu_);
  listeners_.erase(handle);
}

void RetrainJob::Update(const RetrainStatus& s) {
  std::vector<Listener> to_call;
  {
    std::lock_guard<std::mutex> lock(mu_);
    status_ = s;
    for (const auto& [h, l] : listeners_) to_call.push_back(l);
  }
  for (const Listener& l : to_call) l(s);
}

// ---------------------------------------------------------------------------------------------

struct Library::Snapshot {
  std::unique_ptr<core::Model> model;  // guarded by mu
  int64_t version = 0;
  ModelInfo info;
  uint64_t feature_hash = 0;
  // Readers: Recognize. Writers: AddView's insert, deletes.
  mutable FairSharedMutex mu;
};

// LRU of what verification reads of a view from the store (features and words), keyed by
// (model id, view id): a view's words differ between models.
class Library::FeatureCache {
 public:
  explicit FeatureCache(size_t capacity) : capacity_(capacity) {}
  std::shared_ptr<const core::ExternalViewData> Get(int64_t model, uint64_t id) {
    const Key key{static_cast<uint64_t>(model), id};
    std::lock_guard<std::mutex> lock(mu_);
    auto it = map_.find(key);
    if (it == map_.end()) return nullptr;
    lru_.splice(lru_.begin(), lru_, it->second);
    return it->second->second;
  }
  void Put(int64_t model, uint64_t id, std::shared_ptr<const core::ExternalViewData> d) {
    if (capacity_ == 0) return;
    const Key key{static_cast<uint64_t>(model), id};
    std::lock_guard<std::mutex> lock(mu_);
    auto it = map_.find(key);
    if (it != map_.end()) return;
    lru_.emplace_front(key, std::move(d));
    map_[key] = lru_.begin();
    while (lru_.size() > capacity_) {
      map_.erase(lru_.back().first);
      lru_.pop_back();
    }
  }
  void Erase(uint64_t id) {
    std::lock_guard<std::mutex> lock(mu_);
    for (auto it = lru_.begin(); it != lru_.end();) {
      if (it->first.second == id) {
        map_.erase(it->first);
        it = lru_.erase(it);
      } else {
        ++it;
      }
    }
  }

 private:
  using Key = std::pair<uint64_t, uint64_t>;
  using Entry = std::pair<Key, std::shared_ptr<const core::ExternalViewData>>;
  const size_t capacity_;
  std::mutex mu_;
  std::list<Entry> lru_;                                      // guarded by mu_
  absl::flat_hash_map<Key, std::list<Entry>::iterator> map_;  // guarded by mu_
};

Library::Library(std::unique_ptr<storage::Store> store, const LibraryOptions& options)
    : store_(std::move(store)),
      options_(options),
      cache_(std::make_unique<FeatureCache>(options.feature_cache_views)) {}

Library::~Library() {
  closing_ = true;
  std::thread t;
  {
    std::lock_guard<std::mutex> lock(retrain_mu_);
    if (retrain_) retrain_->Cancel();
    t = std::move(retrain_thread_);
  }
  if (t.joinable()) t.join();
}

core::FeatureLoader Library::LoaderFor(int64_t model_id, uint64_t feature_hash) const {
  storage::Store* store = store_.get();
  FeatureCache* cache = cache_.get();
  return [store, cache, model_id, feature_hash](
             uint64_t id) -> absl::StatusOr<std::shared_ptr<const core::ExternalViewData>> {
    if (std::shared_ptr<const core::ExternalViewData> d = cache->Get(model_id, id)) return d;
    absl::StatusOr<core::Features> f = store->LoadFeatures(id, feature_hash);
    if (!f.ok()) return f.status();
    absl::StatusOr<std::vector<uint32_t>> w = store->LoadWords(model_id, id);
    if (!w.ok()) return w.status();
    auto shared = std::make_shared<const core::ExternalViewData>(
        core::ExternalViewData{*std::move(f), *std::move(w)});
    cache->Put(model_id, id, shared);
    return shared;
  };
}

absl::StatusOr<std::vector<storage::Store::ViewWords>> Library::IndexViewsWithoutWords(
    const std::vector<uint64_t>& ids, const core::FeatureOptions& options, core::Model& model) {
  const uint64_t hash = options.Hash();
  std::vector<storage::Store::ViewWords> made;
  for (uint64_t id : ids) {
    absl::StatusOr<core::Features> f = store_->LoadFeatures(id, hash);
    if (absl::IsNotFound(f.status())) {
      f = FeaturesFromImage(id, options);
      if (f.ok()) {
        if (absl::Status p = store_->PutFeatures(id, hash, *f); !p.ok()) return p;
      }
    }
    if (!f.ok()) return Annotate(f.status(), absl::StrCat("view ", id));
    if (f->size() == 0) continue;  // an untextured view adds nothing
    absl::StatusOr<storage::ViewRecord> v = store_->GetView(id);
    if (!v.ok()) return v.status();
    std::vector<uint32_t> words = model.tree().QuantizeAll(f->descriptors);
    made.push_back({id, words});
    if (absl::Status a = model.AddExternalView(v->label, std::move(words), id).status(); !a.ok()) {
      return a;
    }
  }
  return made;
}

absl::StatusOr<std::unique_ptr<Library>> Library::Open(
    std::unique_ptr<storage::Store> store, const LibraryOptions& options,
    const std::function<void(const std::string&)>& log) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  std::unique_ptr<Library> lib(new Library(std::move(store), options));
  absl::StatusOr<std::optional<storage::ModelRecord>> active = lib->store_->LoadActiveModel();
  if (!active.ok()) return Annotate(active.status(), "loading the active model");
  if (!active->has_value()) {
    if (log) log("no model yet: AddView stores views; Recognize needs a Retrain first");
    return lib;
  }
  absl::StatusOr<std::shared_ptr<Snapshot>> snap = lib->LoadSnapshot(**active, log);
  if (!snap.ok()) return snap.status();
  // Older models' words left by a stop before a retrain's clean-up (RetireOldWords).
  if (absl::Status d = lib->store_->DeleteWordsBefore((*active)->id); !d.ok() && log) {
    log(absl::StrCat("old models' words not deleted (they take space, nothing else): ",
                     d.message()));
  }
  std::lock_guard<std::mutex> lock(lib->snapshot_mu_);
  lib->snapshot_ = *std::move(snap);
  return lib;
}

absl::StatusOr<std::shared_ptr<Library::Snapshot>> Library::LoadSnapshot(
    const storage::ModelRecord& record, const std::function<void(const std::string&)>& log) {
  ModelInfo info;
  absl::StatusOr<core::ModelOptions> mo = ParseModelParameters(record.parameters_json, &info);
  if (!mo.ok()) return Annotate(mo.status(), absl::StrCat("model ", record.id));
  absl::StatusOr<std::unique_ptr<core::VocabularyTree>> tree =
      core::VocabularyTree::Deserialize(record.tree);
  if (!tree.ok()) return Annotate(tree.status(), absl::StrCat("tree of model ", record.id));
  std::shared_ptr<const core::VocabularyTree> shared_tree = *std::move(tree);
  absl::StatusOr<std::unique_ptr<core::Model>> model = core::Model::Create(shared_tree, *mo);
  if (!model.ok()) return Annotate(model.status(), absl::StrCat("model ", record.id));
  auto snap = std::make_shared<Snapshot>();
  snap->version = record.id;
  snap->feature_hash = mo->features.Hash();
  info.version = record.id;
  info.sha256 = record.sha256;
  info.created_at_ms = record.created_at_ms;
  snap->info = info;
  (*model)->SetFeatureLoader(LoaderFor(record.id, snap->feature_hash));
  if (!record.calibration.empty()) {
    absl::StatusOr<core::ConfidenceModel> cal =
        core::ConfidenceModel::Deserialize(record.calibration);
    if (!cal.ok()) return Annotate(cal.status(), absl::StrCat("calibration of model ", record.id));
    (*model)->SetCalibration(*cal);
  }
  core::Model& m = **model;
  // One IDF refresh at the end instead of one per 10 % of growth (bench_startup: the repeated
  // refreshes were half of the start-up time).
  m.SetIdfRefreshFraction(std::numeric_limits<double>::infinity());
  m.SetIndexThreads(options_.load_threads);
  // In batches: the index counts each batch's terms on load_threads threads.
  constexpr size_t kBatch = 1024;
  const double t_views = NowSeconds();
  std::vector<core::Model::ExternalView> batch;
  batch.reserve(kBatch);
  absl::Status s = store_->ForEachWords(
      record.id, [&](const storage::ViewRecord& v, std::vector<uint32_t>&& words) {
        batch.push_back({v.label, std::move(words), v.id});
        if (batch.size() < kBatch) return absl::OkStatus();
        absl::Status a = m.AddExternalViews(batch);
        batch.clear();
        return a;
      });
  if (s.ok() && !batch.empty()) s = m.AddExternalViews(batch);
  batch.clear();
  if (!s.ok()) return Annotate(s, absl::StrCat("loading the views of model ", record.id));
  // Views without words under this model (a crash between a retrain's phases cannot cause
  // this: activation and catch-up are one transaction; but a restore or manual edit can).
  absl::StatusOr<std::vector<uint64_t>> missing = store_->ViewsWithoutWords(record.id);
  if (!missing.ok()) return missing.status();
  if (!missing->empty() && log) {
    log(absl::StrCat(missing->size(), " views lack words under model ", record.id,
                     ": quantizing them"));
  }
  absl::StatusOr<std::vector<storage::Store::ViewWords>> fixed =
      IndexViewsWithoutWords(*missing, mo->features, m);
  if (!fixed.ok()) return fixed.status();
  if (!fixed->empty()) {
    if (absl::Status p = store_->PutWords(record.id, *fixed); !p.ok()) return p;
  }
  // The model's own fraction first: the lists are given room for the adds until its next
  // refresh (10 % by default), not the 50 % an unbounded fraction would leave.
  m.SetIdfRefreshFraction(mo->index.idf_refresh_fraction);
  const double t_refresh = NowSeconds();
  m.RefreshIdf();
  m.SetIndexThreads(1);  // an AddView's occasional refresh stays on its own thread
  snap->model = *std::move(model);
  if (log) {
    log(
        absl::StrFormat("model %d: %zu views, %zu objects, %u words (views read and counted in "
                        "%.2f s, index built in %.2f s)",
                        record.id, m.views().size(), m.labels().size(), m.tree().NumWords(),
                        t_refresh - t_views, NowSeconds() - t_refresh));
  }
  return snap;
}

std::shared_ptr<Library::Snapshot> Library::current() const {
  std::lock_guard<std::mutex> lock(snapshot_mu_);
  return snapshot_;
}

int64_t Library::model_version() const {
  std::shared_ptr<Snapshot> s = current();
  return s ? s->version : 0;
}

absl::StatusOr<core::Features> Library::ExtractMasked(const cv::Mat& image, const cv::Mat& mask,
                                                      const core::FeatureOptions& options) const {
  absl::StatusOr<core::Features> f = core::ExtractFeatures(image, options);
  if (!f.ok() || mask.empty()) return f;
  // Drop keypoints on masked pixels (the gripper, paper VI): their descriptors describe the
  // hand, not the object.
  core::Features kept;
  kept.image_width = f->image_width;
  kept.image_height = f->image_height;
  std::vector<int> rows;
  for (size_t i = 0; i < f->keypoints.size(); ++i) {
    const core::Keypoint& k = f->keypoints[i];
    const int x = std::clamp(static_cast<int>(k.x), 0, mask.cols - 1);
    const int y = std::clamp(static_cast<int>(k.y), 0, mask.rows - 1);
    if (mask.at<uint8_t>(y, x) == 0) rows.push_back(static_cast<int>(i));
  }
  kept.descriptors.create(static_cast<int>(rows.size()), core::kDescriptorSize, CV_8UC1);
  for (size_t j = 0; j < rows.size(); ++j) {
    kept.keypoints.push_back(f->keypoints[rows[j]]);
    f->descriptors.row(rows[j]).copyTo(kept.descriptors.row(static_cast<int>(j)));
  }
  return kept;
}

absl::StatusOr<core::Features> Library::FeaturesFromImage(uint64_t view_id,
                                                          const core::FeatureOptions& options) {
  absl::StatusOr<std::string> bytes = store_->LoadImage(view_id);
  if (!bytes.ok()) return bytes.status();
  std::vector<uint8_t> buf(bytes->begin(), bytes->end());
  absl::StatusOr<cv::Mat> img = core::DecodeImage(buf);
  if (!img.ok()) return Annotate(img.status(), absl::StrCat("stored image of view ", view_id));
  return core::ExtractFeatures(*img, options);
}

absl::StatusOr<RecognizeResult> Library::Recognize(const cv::Mat& image,
                                                   const RecognizeParams& params,
                                                   const std::function<bool()>& cancelled) const {
  std::shared_ptr<Snapshot> snap = current();
  if (!snap) {
    absl::StatusOr<uint64_t> n = store_->CountViews();
    return absl::FailedPreconditionError(
        absl::StrCat("no model yet: the library has ", n.ok() ? *n : 0,
                     " views; run Retrain once (odufinder retrain) before recognizing"));
  }
  core::RecognizerOptions opts = options_.recognizer;
  opts.top_n = params.top_n;
  opts.use_clusters = params.clusters;
  opts.verify = params.verify;
  if (absl::Status s = opts.Validate(); !s.ok()) return s;

  // Features need the snapshot's options only, not its lock (the expensive stage).
  const double t0 = NowSeconds();
  absl::StatusOr<core::Features> features =
      core::ExtractFeatures(image, snap->model->options().features);
  if (!features.ok()) return features.status();
  const double features_ms = (NowSeconds() - t0) * 1000;
  if (cancelled && cancelled()) return absl::CancelledError("cancelled after feature extraction");

  RecognizeResult out;
  out.model_version = snap->version;
  std::shared_lock<FairSharedMutex> lock(snap->mu);
  if (!params.scope.empty()) {
    auto allowed = std::make_shared<std::unordered_set<uint32_t>>();
    for (const std::string& label : params.scope) {
      absl::StatusOr<uint32_t> id = snap->model->ObjectId(label);
      if (!id.ok()) {
        return absl::InvalidArgumentError(
            absl::StrCat("scope names \"", label, "\", which is not in the library"));
      }
      allowed->insert(*id);
    }
    opts.scope = [allowed](uint32_t id) { return allowed->count(id) != 0; };
  }
  struct Steady : core::Clock {
    double NowMs() const override { return NowSeconds() * 1000; }
  } clock;
  absl::StatusOr<core::Recognition> r =
      snap->model->RecognizeFeatures(*std::move(features), opts, &clock);
  if (!r.ok()) return r.status();
  r->times.features_ms = features_ms;
  r->times.total_ms += features_ms;
  out.recognition = *std::move(r);
  // The storage lookups need nothing of the model: off the reader lock, so an AddView waiting
  // for it is not held up by SQLite reads.
  lock.unlock();
  for (const core::Detection& d : out.recognition.objects) {
    absl::StatusOr<storage::ObjectRecord> o = store_->GetObject(d.label);
    out.object_ids.push_back(o.ok() ? o->id : 0);
  }
  return out;
}

absl::StatusOr<AddViewResult> Library::AddView(const AddViewParams& p) {
  // A retry of an acknowledged request must not pay for feature extraction again.
  absl::StatusOr<std::optional<storage::ViewRecord>> seen = store_->FindRequest(p.request_id);
  if (!seen.ok()) return seen.status();
  if (seen->has_value()) {
    return AddViewResult{(*seen)->id, (*seen)->object_id, true, model_version(),
                         (*seen)->num_keypoints};
  }
  if (!p.mask.empty() && (p.mask.cols != p.image.cols || p.mask.rows != p.image.rows)) {
    return absl::InvalidArgumentError(absl::StrCat("mask is ", p.mask.cols, "x", p.mask.rows,
                                                   ", image is ", p.image.cols, "x", p.image.rows));
  }
  std::shared_ptr<Snapshot> snap = current();
  core::FeatureOptions fopts = snap ? snap->model->options().features : options_.model.features;
  absl::StatusOr<core::Features> features = ExtractMasked(p.image, p.mask, fopts);
  if (!features.ok()) return features.status();
  if (features->size() == 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "the view of \"", p.label, "\" has no keypoints (", p.image.cols, "x", p.image.rows,
        " image without texture, or all masked): it could never be recognized"));
  }

  std::lock_guard<std::mutex> write(write_mu_);
  // A retrain may have swapped the model since the extraction.
  std::shared_ptr<Snapshot> now = current();
  if (now != snap) {
    snap = now;
    const core::FeatureOptions& nf = snap->model->options().features;
    if (nf.Hash() != fopts.Hash()) {
      fopts = nf;
      features = ExtractMasked(p.image, p.mask, fopts);
      if (!features.ok()) return features.status();
      if (features->size() == 0) {
        return absl::InvalidArgumentError(absl::StrCat("the view of \"", p.label,
                                                       "\" has no keypoints under the new "
                                                       "model's feature options"));
      }
    }
  }
  storage::NewView nv;
  nv.label = p.label;
  nv.request_id = p.request_id;
  nv.source = p.source;
  nv.robot_id = p.robot_id;
  nv.image = p.image_bytes;
  nv.feature_hash = fopts.Hash();
  nv.features = *features;
  if (snap) {
    nv.model_id = snap->version;
    nv.words = snap->model->tree().QuantizeAll(features->descriptors);
  }
  nv.created_at_ms = NowUnixMs();
  absl::StatusOr<storage::AddViewResult> stored = store_->AddView(nv);
  if (!stored.ok()) return Annotate(stored.status(), "storing the view");
  AddViewResult out{stored->view.id, stored->view.object_id, stored->duplicate,
                    snap ? snap->version : 0, stored->view.num_keypoints};
  if (stored->duplicate || !snap) return out;
  cache_->Put(snap->version, stored->view.id,
              std::make_shared<const core::ExternalViewData>(
                  core::ExternalViewData{std::move(nv.features), nv.words}));
  std::unique_lock<FairSharedMutex> lock(snap->mu);
  absl::StatusOr<uint64_t> added =
      snap->model->AddExternalView(p.label, std::move(nv.words), stored->view.id);
  if (!added.ok()) {
    // Stored but not indexed: the next start-up or retrain indexes it; say so loudly.
    return absl::InternalError(
        absl::StrCat("view ", stored->view.id,
                     " was stored but not indexed: ", std::string(added.status().message())));
  }
  return out;
}

// Deletes hold the snapshot's writer lock across the store's delete and the model's: a
// recognition verifying against the view reads its features and words from the store, so it
// must not run between the two (it would fail with NOT_FOUND). Deletes are rare; the stall is
// one fsync'ed transaction.
absl::StatusOr<bool> Library::DeleteView(uint64_t view_id) {
  std::lock_guard<std::mutex> write(write_mu_);
  std::shared_ptr<Snapshot> snap = current();
  std::unique_lock<FairSharedMutex> lock;
  if (snap) lock = std::unique_lock<FairSharedMutex>(snap->mu);
  absl::StatusOr<bool> deleted = store_->DeleteView(view_id);
  if (!deleted.ok()) return deleted;
  cache_->Erase(view_id);
  if (snap && snap->model->views().count(view_id) != 0) {
    if (absl::Status s = snap->model->RemoveView(view_id); !s.ok()) return s;
  }
  return deleted;
}

absl::StatusOr<std::vector<uint64_t>> Library::DeleteObject(const std::string& label) {
  std::lock_guard<std::mutex> write(write_mu_);
  std::shared_ptr<Snapshot> snap = current();
  std::unique_lock<FairSharedMutex> lock;
  if (snap) lock = std::unique_lock<FairSharedMutex>(snap->mu);
  absl::StatusOr<std::vector<uint64_t>> ids = store_->DeleteObject(label);
  if (!ids.ok()) return ids;
  for (uint64_t id : *ids) cache_->Erase(id);
  if (snap) {
    for (uint64_t id : *ids) {
      if (snap->model->views().count(id) == 0) continue;
      if (absl::Status s = snap->model->RemoveView(id); !s.ok()) return s;
    }
  }
  return ids;
}

LibraryStats Library::Stats() const {
  LibraryStats s;
  absl::StatusOr<uint64_t> objects = store_->CountObjects();
  absl::StatusOr<uint64_t> views = store_->CountViews();
  s.objects = objects.ok() ? *objects : 0;
  s.views = views.ok() ? *views : 0;
  if (std::shared_ptr<Snapshot> snap = current()) {
    std::shared_lock<FairSharedMutex> lock(snap->mu);
    s.words = snap->model->tree().NumWords();
    s.model_version = snap->version;
    s.memory_bytes = snap->model->MemoryBytes();
  }
  if (std::shared_ptr<RetrainJob> job = running_retrain()) s.retrain = job->status();
  return s;
}

// ---------------------------------------------------------------------------------------------
// Retrain

std::shared_ptr<RetrainJob> Library::running_retrain() const {
  std::lock_guard<std::mutex> lock(retrain_mu_);
  if (retrain_ && !retrain_->status().finished) return retrain_;
  return nullptr;
}

bool Library::CancelRetrain() {
  std::shared_ptr<RetrainJob> job = running_retrain();
  if (!job) return false;
  job->Cancel();
  return true;
}

absl::StatusOr<std::shared_ptr<RetrainJob>> Library::StartRetrain(const RetrainParams& params) {
  std::shared_ptr<Snapshot> snap = current();
  core::ModelOptions mo = snap ? snap->model->options() : options_.model;
  if (params.branching != 0) mo.tree.branching = params.branching;
  if (params.levels != 0) mo.tree.levels = params.levels;
  if (params.seed != 0) mo.tree.seed = params.seed;
  if (params.features) params.features(mo.features);
  mo.tree.num_threads = options_.retrain_threads;
  if (absl::Status s = mo.Validate(); !s.ok()) return s;
  absl::StatusOr<uint64_t> n = store_->CountViews();
  if (!n.ok()) return n.status();
  if (*n == 0) {
    return absl::FailedPreconditionError(
        "the library is empty: add views (AddView / odufinder import) before Retrain");
  }
  std::lock_guard<std::mutex> lock(retrain_mu_);
  if (retrain_ && !retrain_->status().finished) {
    const RetrainStatus st = retrain_->status();
    return absl::FailedPreconditionError(
        absl::StrCat("retrain ", retrain_->id(), " is running (phase ", st.phase, ", ", st.done,
                     "/", st.total, "); wait for it or CancelRetrain"));
  }
  if (retrain_thread_.joinable()) retrain_thread_.join();  // the previous one has finished
  auto job = std::shared_ptr<RetrainJob>(new RetrainJob(next_job_id_++));
  job->Update({"features", 0, *n, false, absl::OkStatus(), {}});
  retrain_ = job;
  retrain_thread_ = std::thread([this, job, mo] { RunRetrain(job, mo); });
  return job;
}

void Library::RunRetrain(std::shared_ptr<RetrainJob> job, core::ModelOptions options) {
  std::shared_ptr<Snapshot> replaced;
  absl::StatusOr<ModelInfo> info = Retrain(*job, options, &replaced);
  RetrainStatus last = job->status();
  last.finished = true;
  if (info.ok()) {
    last.phase = "done";
    last.model = *info;
    last.status = absl::OkStatus();
  } else {
    last.phase = absl::IsCancelled(info.status()) ? "cancelled" : "failed";
    last.status = info.status();
  }
  job->Update(last);
  if (info.ok()) RetireOldWords(std::move(replaced), info->version);
}

void Library::RetireOldWords(std::shared_ptr<Snapshot> old, int64_t version) {
  constexpr double kRetireWaitSeconds = 30;
  // `old` is no longer reachable through snapshot_, so its count only falls; 1 = ours alone.
  const double give_up = NowSeconds() + kRetireWaitSeconds;
  while (old && old.use_count() > 1) {
    if (closing_ || NowSeconds() > give_up) return;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  // Pairs with the release of the readers' last references: their reads came before.
  std::atomic_thread_fence(std::memory_order_acquire);
  old.reset();
  // Housekeeping only (the words are never read again): an error leaves them to the next
  // retrain or start-up, which delete everything older than the active model.
  (void)store_->DeleteWordsBefore(version);
}

absl::StatusOr<ModelInfo> Library::Retrain(RetrainJob& job, const core::ModelOptions& mo,
                                           std::shared_ptr<Snapshot>* replaced) {
  const double t_start = NowSeconds();
  const uint64_t hash = mo.features.Hash();
  auto cancelled = [&job] { return job.cancel_requested(); };
  auto report = [&job](const std::string& phase, uint64_t done, uint64_t total) {
    job.Update({phase, done, total, false, absl::OkStatus(), {}});
  };

  // 1. Features under the requested options (re-extracted from the stored images if needed).
  absl::StatusOr<std::vector<uint64_t>> todo = store_->ViewsWithoutFeatures(hash);
  if (!todo.ok()) return todo.status();
  for (size_t i = 0; i < todo->size(); ++i) {
    if (cancelled()) return absl::CancelledError("retrain cancelled");
    absl::StatusOr<core::Features> f = FeaturesFromImage((*todo)[i], mo.features);
    if (!f.ok()) return Annotate(f.status(), absl::StrCat("view ", (*todo)[i]));
    if (absl::Status s = store_->PutFeatures((*todo)[i], hash, *f); !s.ok()) return s;
    report("features", i + 1, todo->size());
  }

  // 2. The tree, on an even subsample of at most max_training_descriptors in the views'
  // canonical order (core/training_sample.h: the same views train the same tree whatever order
  // the robots added them in). Two streaming passes, count then copy, so memory stays bounded
  // by the sample, not the library. Views added between the passes are not in the sample;
  // views deleted between them leave it.
  std::unordered_map<uint64_t, size_t> sample_index;  // view id -> index into keys / rows
  std::vector<uint64_t> keys, key_view_ids;
  std::vector<int> row_counts;
  absl::Status s =
      store_->ForEachFeatures(hash, [&](const storage::ViewRecord& v, core::Features&& f) {
        sample_index.emplace(v.id, keys.size());
        keys.push_back(core::DescriptorKey(f.descriptors));
        key_view_ids.push_back(v.id);
        row_counts.push_back(f.descriptors.rows);
        return cancelled() ? absl::CancelledError("retrain cancelled") : absl::OkStatus();
      });
  if (!s.ok()) return s;
  absl::StatusOr<core::TrainingSample> sample = core::TrainingSample::Create(
      keys, row_counts, static_cast<size_t>(mo.max_training_descriptors));
  if (!sample.ok()) return sample.status();
  const uint64_t total_rows = sample->total_rows();
  if (total_rows == 0) return absl::FailedPreconditionError("no view has keypoints to train on");
  uint64_t seen = 0;
  s = store_->ForEachFeatures(hash, [&](const storage::ViewRecord& v, core::Features&& f) {
    const auto it = sample_index.find(v.id);
    if (it == sample_index.end()) return absl::OkStatus();  // added after the counting pass
    if (absl::Status t = sample->Take(it->second, f.descriptors); !t.ok()) return t;
    seen += static_cast<uint64_t>(f.descriptors.rows);
    report("tree-sample", seen, total_rows);
    return cancelled() ? absl::CancelledError("retrain cancelled") : absl::OkStatus();
  });
  if (!s.ok()) return s;
  cv::Mat training = sample->Finish();
  const uint64_t taken = static_cast<uint64_t>(training.rows);
  std::atomic<bool> cancel_flag{false};
  std::atomic<bool> stop_watch{false};
  // The tree builder polls a flag; mirror the job's cancel into it.
  std::thread watcher([&] {
    while (!stop_watch) {
      if (cancelled()) cancel_flag = true;
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
  });
  absl::StatusOr<std::unique_ptr<core::VocabularyTree>> tree = core::VocabularyTree::Build(
      training, mo.tree, hash, [&](uint64_t d, uint64_t t) { report("tree", d, t); }, &cancel_flag);
  stop_watch = true;
  watcher.join();
  if (!tree.ok()) return tree.status();
  training.release();
  std::shared_ptr<const core::VocabularyTree> shared_tree = *std::move(tree);

  // 3. The index: every view quantized with the new tree, words stored under the new model.
  ModelInfo info;
  info.branching = mo.tree.branching;
  info.levels = mo.tree.levels;
  info.seed = mo.tree.seed;
  info.words = shared_tree->NumWords();
  info.training_descriptors = taken;
  storage::ModelRecord record;
  record.tree = shared_tree->Serialize();
  record.sha256 = storage::Sha256Hex(record.tree);
  record.feature_hash = hash;
  record.created_at_ms = NowUnixMs();
  record.parameters_json = ModelParametersJson(mo, info);
  absl::StatusOr<int64_t> model_id = store_->CreateModel(record);
  if (!model_id.ok()) return model_id.status();
  absl::StatusOr<std::unique_ptr<core::Model>> model = core::Model::Create(shared_tree, mo);
  if (!model.ok()) return model.status();
  (*model)->SetFeatureLoader(LoaderFor(*model_id, hash));
  (*model)->SetIdfRefreshFraction(std::numeric_limits<double>::infinity());
  std::vector<storage::Store::ViewWords> batch;
  uint64_t indexed = 0;
  // Views added since the tree pass are indexed too: count them in the total, and never let
  // done pass it (more may arrive during this pass).
  absl::StatusOr<uint64_t> index_total = store_->CountViews();
  if (!index_total.ok()) return index_total.status();
  s = store_->ForEachFeatures(hash, [&](const storage::ViewRecord& v, core::Features&& f) {
    ++indexed;
    if (f.size() > 0) {
      std::vector<uint32_t> words = shared_tree->QuantizeAll(f.descriptors);
      batch.push_back({v.id, words});
      if (absl::Status a = (*model)->AddExternalView(v.label, std::move(words), v.id).status();
          !a.ok()) {
        return a;
      }
    }
    if (batch.size() >= 512) {
      if (absl::Status p = store_->PutWords(*model_id, batch); !p.ok()) return p;
      batch.clear();
    }
    report("index", indexed, std::max(*index_total, indexed));
    return cancelled() ? absl::CancelledError("retrain cancelled") : absl::OkStatus();
  });
  if (!s.ok()) return s;
  if (!batch.empty()) {
    if (absl::Status p = store_->PutWords(*model_id, batch); !p.ok()) return p;
    batch.clear();
  }
  (*model)->SetIdfRefreshFraction(mo.index.idf_refresh_fraction);
  (*model)->SetIndexThreads(options_.load_threads);
  (*model)->RefreshIdf();
  (*model)->SetIndexThreads(1);

  // 4. Calibration on warped copies of stored images (as `odufinder build` does offline).
  const std::map<uint64_t, core::View>& views = (*model)->views();
  if (options_.calibration_queries > 0 && views.size() >= 2) {
    // In the canonical order of the training sample (reproducible whatever the order the
    // views were added in); views added during this retrain go last, by id.
    std::vector<uint64_t> ids;
    for (size_t i : sample->order()) {
      if (views.contains(key_view_ids[i])) ids.push_back(key_view_ids[i]);
    }
    for (const auto& [id, v] : views) {
      if (!sample_index.contains(id)) ids.push_back(id);
    }
    const size_t k = static_cast<size_t>(options_.calibration_queries);
    std::vector<core::Model::CalibrationQuery> queries;
    for (size_t j = 0; j < k; ++j) {
      if (cancelled()) return absl::CancelledError("retrain cancelled");
      const uint64_t id = ids[k <= ids.size() ? j * ids.size() / k : j % ids.size()];
      absl::StatusOr<std::string> bytes = store_->LoadImage(id);
      if (!bytes.ok()) return bytes.status();
      absl::StatusOr<cv::Mat> img =
          core::DecodeImage(std::vector<uint8_t>(bytes->begin(), bytes->end()));
      if (!img.ok()) return Annotate(img.status(), absl::StrCat("stored image of view ", id));
      absl::StatusOr<core::Features> f = core::ExtractFeatures(
          core::MakeCalibrationImage(*img, options_.calibration_seed + j), mo.features);
      if (!f.ok()) return f.status();
      queries.push_back({(*model)->labels()[views.at(id).object_id], *std::move(f), id});
      report("calibration", j + 1, k);
    }
    absl::StatusOr<size_t> samples = (*model)->Calibrate(queries, options_.recognizer);
    // Too few distinct outcomes (e.g. one object) keeps the uncalibrated prior; that is
    // reported in the model statistics rather than failing the retrain.
    if (!samples.ok() && !absl::IsInvalidArgument(samples.status())) return samples.status();
    if (absl::Status c = store_->SetCalibration(*model_id, (*model)->calibration().Serialize());
        !c.ok()) {
      return c;
    }
  }
  if (cancelled()) return absl::CancelledError("retrain cancelled");

  // 5. The swap: catch up with the writes made meanwhile, activate, replace the snapshot.
  report("swap", 0, 1);
  std::lock_guard<std::mutex> write(write_mu_);
  absl::StatusOr<std::vector<uint64_t>> missing = store_->ViewsWithoutWords(*model_id);
  if (!missing.ok()) return missing.status();
  absl::StatusOr<std::vector<storage::Store::ViewWords>> caught_up =
      IndexViewsWithoutWords(*missing, mo.features, **model);
  if (!caught_up.ok()) return caught_up.status();
  const std::vector<storage::Store::ViewWords>& catch_up = *caught_up;
  // Views deleted meanwhile.
  std::vector<uint64_t> gone;
  for (const auto& [id, v] : (*model)->views()) {
    absl::StatusOr<storage::ViewRecord> rec = store_->GetView(id);
    if (absl::IsNotFound(rec.status())) {
      gone.push_back(id);
    } else if (!rec.ok()) {
      return rec.status();
    }
  }
  for (uint64_t id : gone) {
    if (absl::Status r = (*model)->RemoveView(id); !r.ok()) return r;
  }
  if (!catch_up.empty() || !gone.empty()) (*model)->RefreshIdf();
  if (absl::Status a = store_->ActivateModel(*model_id, catch_up); !a.ok()) return a;

  auto snap = std::make_shared<Snapshot>();
  snap->version = *model_id;
  snap->feature_hash = hash;
  info.version = *model_id;
  info.sha256 = record.sha256;
  info.created_at_ms = record.created_at_ms;
  info.views = (*model)->views().size();
  info.objects = (*model)->labels().size();
  info.build_seconds = NowSeconds() - t_start;
  snap->info = info;
  snap->model = *std::move(model);
  {
    std::lock_guard<std::mutex> lock(snapshot_mu_);
    *replaced = std::exchange(snapshot_, snap);
  }
  report("swap", 1, 1);
  return info;
}

}  // namespace odu::server
