#include "odu/library/library.h"

#include <algorithm>
#include <limits>
#include <random>
#include <unordered_set>
#include <utility>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "library_internal.h"

namespace odu::library {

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
  if (keep_models < 0 || keep_models > 1000) {
    return absl::InvalidArgumentError(
        absl::StrCat("keep_models is ", keep_models, ", must be 0..1000"));
  }
  if (retrain_lease_ms < 1000 || retrain_lease_ms > 3600000) {
    return absl::InvalidArgumentError(
        absl::StrCat("retrain_lease_ms is ", retrain_lease_ms, ", must be 1000..3600000"));
  }
  if (follow_poll_ms < 10 || follow_poll_ms > 60000) {
    return absl::InvalidArgumentError(
        absl::StrCat("follow_poll_ms is ", follow_poll_ms, ", must be 10..60000"));
  }
  return absl::OkStatus();
}

// ---------------------------------------------------------------------------------------------

RetrainStatus RetrainJob::status() const {
  core::MutexLock lock(&mu_);
  return status_;
}

uint64_t RetrainJob::Subscribe(const Listener& listener) {
  RetrainStatus now;
  uint64_t handle;
  {
    core::MutexLock lock(&mu_);
    handle = next_handle_++;
    listeners_.emplace(handle, listener);
    now = status_;
  }
  listener(now);
  return handle;
}

void RetrainJob::Unsubscribe(uint64_t handle) {
  core::MutexLock lock(&mu_);
  listeners_.erase(handle);
}

void RetrainJob::Update(const RetrainStatus& s) {
  std::vector<Listener> to_call;
  {
    core::MutexLock lock(&mu_);
    status_ = s;
    for (const auto& [h, l] : listeners_) to_call.push_back(l);
  }
  for (const Listener& l : to_call) l(s);
}

// ---------------------------------------------------------------------------------------------

namespace {
std::string InstanceTag() {
  std::random_device rd;
  return absl::StrFormat("%08x", static_cast<uint32_t>(rd()));
}
}  // namespace

Library::Library(std::unique_ptr<storage::Store> store, const LibraryOptions& options,
                 std::unique_ptr<core::ThreadPool> housekeeping)
    : store_(std::move(store)),
      options_(options),
      cache_(std::make_unique<FeatureCache>(options.feature_cache_views)),
      instance_(InstanceTag()),
      housekeeping_(std::move(housekeeping)) {}

Library::~Library() {
  stop_following_ = true;
  if (follower_.joinable()) follower_.join();  // within one follow_poll_ms
  std::thread t;
  {
    core::MutexLock lock(&retrain_mu_);
    if (retrain_) retrain_->Cancel();
    t = std::move(retrain_thread_);
  }
  if (t.joinable()) t.join();
  // Extractions a cancelled retrain abandoned (FeaturesFromImage): each finishes its one view.
  std::vector<std::thread> stragglers;
  {
    core::MutexLock lock(&stragglers_mu_);
    stragglers.swap(stragglers_);
  }
  for (std::thread& s : stragglers) s.join();
  {
    core::MutexLock lock(&snapshot_mu_);
    snapshot_.reset();  // the served model is not retired: its words stay
  }
  housekeeping_.reset();  // runs the deletions already queued, while the store is still open
}

std::shared_ptr<Library::Snapshot> Library::MakeSnapshot(int64_t version, const ModelInfo& info,
                                                         std::unique_ptr<core::Model> model) {
  // The deleter is the retirement: the last holder of a replaced snapshot (the swap, or the
  // last recognition that was still using it) queues the deletion of its words.
  return std::shared_ptr<Snapshot>(new Snapshot(version, info, std::move(model)),
                                   [this](Snapshot* s) {
                                     if (s->retired.load(std::memory_order_acquire)) {
                                       RetireLater(s->version);
                                     }
                                     delete s;
                                   });
}

void Library::RetireLater(int64_t model_id) {
  storage::Store* store = store_.get();
  const int keep = options_.keep_models;
  // Replicas: another server may still serve the model for a moment (until its follower swaps):
  // its words stay until retention prunes the model.
  const bool delete_words = !replicated_;
  // Housekeeping only (the words are never read again): an error leaves them to the next
  // start-up. Pruning here never touches a model newer than the active one (a retrain that
  // may be running).
  housekeeping_->Submit([store, model_id, keep, delete_words] {
    if (delete_words) (void)store->DeleteModelWords(model_id);
    (void)store->PruneModels(keep, /*never_activated=*/false);
  });
}

void Library::DeleteModelLater(int64_t model_id) {
  storage::Store* store = store_.get();
  housekeeping_->Submit([store, model_id] { (void)store->DeleteModel(model_id); });
}

core::FeatureLoader Library::LoaderFor(int64_t model_id, uint64_t feature_hash,
                                       bool lenient) const {
  // Replicas: another server deletes views without excluding this one's recognitions.
  lenient = lenient || replicated_;
  // Replicas: the shared database down (or restarting) must not stop Recognize; the views in
  // the feature cache are verified as always, the others count as unverified meanwhile.
  const bool unavailable_is_no_evidence = replicated_;
  storage::Store* store = store_.get();
  FeatureCache* cache = cache_.get();
  return [store, cache, model_id, feature_hash, lenient, unavailable_is_no_evidence](
             uint64_t id) -> absl::StatusOr<std::shared_ptr<const core::ExternalViewData>> {
    if (std::shared_ptr<const core::ExternalViewData> d = cache->Get(model_id, id)) return d;
    absl::StatusOr<core::Features> f = store->LoadFeatures(id, feature_hash);
    absl::StatusOr<std::vector<uint32_t>> w =
        f.ok() ? store->LoadWords(model_id, id) : absl::StatusOr<std::vector<uint32_t>>(f.status());
    if (!w.ok() && unavailable_is_no_evidence && absl::IsUnavailable(w.status())) {
      return std::make_shared<const core::ExternalViewData>();  // not cached: read when back
    }
    if (!w.ok()) {
      if (lenient && absl::IsNotFound(w.status())) {
        absl::StatusOr<storage::ViewRecord> v = store->GetView(id);
        if (absl::IsNotFound(v.status())) {
          // Deleted meanwhile: no evidence, not cached (the id is never reused).
          return std::make_shared<const core::ExternalViewData>();
        }
      }
      return w.status();
    }
    auto shared = std::make_shared<const core::ExternalViewData>(
        core::ExternalViewData{*std::move(f), *std::move(w)});
    cache->Put(model_id, id, shared);
    return shared;
  };
}

absl::StatusOr<core::Features> Library::StoredFeatures(uint64_t id,
                                                       const core::FeatureOptions& options) {
  const uint64_t hash = options.Hash();
  absl::StatusOr<core::Features> f = store_->LoadFeatures(id, hash);
  if (absl::IsNotFound(f.status())) {
    f = FeaturesFromImage(id, options);
    if (absl::IsNotFound(f.status())) return f.status();  // deleted meanwhile
    if (f.ok()) {
      if (absl::Status p = store_->PutFeatures(id, hash, *f); !p.ok()) return p;
    }
  }
  if (!f.ok()) return Annotate(f.status(), absl::StrCat("view ", id));
  return f;
}

absl::StatusOr<std::vector<storage::Store::ViewWords>> Library::IndexViewsWithoutWords(
    const std::vector<uint64_t>& ids, const core::FeatureOptions& options, core::Model& model) {
  std::vector<storage::Store::ViewWords> made;
  for (uint64_t id : ids) {
    absl::StatusOr<storage::ViewRecord> v = store_->GetView(id);
    if (absl::IsNotFound(v.status())) continue;  // deleted since `ids` was read
    if (!v.ok()) return v.status();
    absl::StatusOr<core::Features> f = StoredFeatures(id, options);
    if (absl::IsNotFound(f.status())) continue;  // deleted meanwhile
    if (!f.ok()) return f.status();
    if (f->size() == 0) continue;  // an untextured view adds nothing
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
  absl::StatusOr<std::unique_ptr<core::ThreadPool>> housekeeping = core::ThreadPool::Create(1);
  if (!housekeeping.ok()) return Annotate(housekeeping.status(), "the housekeeping thread");
  std::unique_ptr<Library> lib(new Library(std::move(store), options, *std::move(housekeeping)));
  lib->log_ = log;
  // Read before the load: every change after it is replayed (applying one the load already
  // saw changes nothing).
  absl::StatusOr<int64_t> last_change = lib->store_->LastChange();
  if (last_change.ok()) {
    lib->replicated_ = true;
    lib->applied_seq_ = *last_change;
  } else if (!absl::IsUnimplemented(last_change.status())) {
    return Annotate(last_change.status(), "reading the change log");
  }
  absl::StatusOr<std::optional<storage::ModelRecord>> active = lib->store_->LoadActiveModel();
  if (!active.ok()) return Annotate(active.status(), "loading the active model");
  if (!active->has_value()) {
    lib->PruneAtStart(log);
    if (log) log("no model yet: AddView stores views; Recognize needs a Retrain first");
    if (absl::Status f = lib->StartFollowing(); !f.ok()) return f;
    return lib;
  }
  absl::StatusOr<std::shared_ptr<Snapshot>> snap = lib->LoadSnapshot(**active, log);
  if (!snap.ok()) return snap.status();
  // Older models' words left by a stop before their snapshot was released (replicas: another
  // server may still serve an older model; retention prunes them).
  if (absl::Status d =
          lib->replicated_ ? absl::OkStatus() : lib->store_->DeleteWordsBefore((*active)->id);
      !d.ok() && log) {
    log(absl::StrCat("old models' words not deleted (they take space, nothing else): ",
                     d.message()));
  }
  lib->PruneAtStart(log);
  {
    core::MutexLock lock(&lib->snapshot_mu_);
    lib->snapshot_ = *std::move(snap);
  }
  if (absl::Status f = lib->StartFollowing(); !f.ok()) return f;
  return lib;
}

void Library::PruneAtStart(const std::function<void(const std::string&)>& log) {
  // No retrain runs yet here: models never activated are what failed, cancelled or crashed
  // retrains left. Replicas: another server's retrain may be running; its model stays.
  absl::StatusOr<int> pruned = store_->PruneModels(options_.keep_models, !replicated_);
  if (!log) return;
  if (!pruned.ok()) {
    log(absl::StrCat("old and unfinished models not deleted (they take space, nothing else): ",
                     pruned.status().message()));
  } else if (*pruned > 0) {
    log(absl::StrCat("deleted ", *pruned, " model", *pruned == 1 ? "" : "s",
                     " of unfinished retrains or beyond --keep-models ", options_.keep_models));
  }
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
  info.version = record.id;
  info.sha256 = record.sha256;
  info.created_at_ms = record.created_at_ms;
  (*model)->SetFeatureLoader(LoaderFor(record.id, mo->features.Hash(), /*lenient=*/false));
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
  if (log) {
    log(
        absl::StrFormat("model %d: %zu views, %zu objects, %u words (views read and counted in "
                        "%.2f s, index built in %.2f s)",
                        record.id, m.views().size(), m.labels().size(), m.tree().NumWords(),
                        t_refresh - t_views, NowSeconds() - t_refresh));
  }
  return MakeSnapshot(record.id, info, *std::move(model));
}

std::shared_ptr<Library::Snapshot> Library::current() const {
  core::MutexLock lock(&snapshot_mu_);
  return snapshot_;
}

int64_t Library::model_version() const {
  std::shared_ptr<Snapshot> s = current();
  return s ? s->version : 0;
}

namespace {

// Features of `image` without the keypoints on the mask's non-zero pixels (the gripper, paper
// VI): their descriptors describe the hand, not the object.
absl::StatusOr<core::Features> ExtractMasked(const cv::Mat& image, const cv::Mat& mask,
                                             const core::FeatureOptions& options) {
  absl::StatusOr<core::Features> f = core::ExtractFeatures(image, options);
  if (!f.ok() || mask.empty()) return f;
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

}  // namespace

absl::StatusOr<core::Features> Library::FeaturesFromImage(uint64_t view_id,
                                                          const core::FeatureOptions& options,
                                                          const std::function<bool()>& cancelled) {
  absl::StatusOr<std::string> bytes = store_->LoadImage(view_id);
  if (!bytes.ok()) return bytes.status();
  std::vector<uint8_t> buf(bytes->begin(), bytes->end());
  absl::StatusOr<cv::Mat> img = core::DecodeImage(buf);
  if (!img.ok()) return Annotate(img.status(), absl::StrCat("stored image of view ", view_id));
  if (!cancelled) return core::ExtractFeatures(*img, options);
  std::thread abandoned;
  absl::StatusOr<core::Features> f =
      core::ExtractFeaturesCancellable(*img, options, cancelled, &abandoned);
  if (abandoned.joinable()) {
    core::MutexLock lock(&stragglers_mu_);
    stragglers_.push_back(std::move(abandoned));  // joined by ~Library
  }
  return f;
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
  if (params.min_confidence) opts.min_confidence = *params.min_confidence;
  if (absl::Status s = opts.Validate(); !s.ok()) return s;

  // Features need the snapshot's options only, not its lock (the expensive stage).
  const double t0 = NowSeconds();
  absl::StatusOr<core::Features> features = core::ExtractFeatures(image, snap->options.features);
  if (!features.ok()) return features.status();
  const double features_ms = (NowSeconds() - t0) * 1000;
  if (cancelled && cancelled()) return absl::CancelledError("cancelled after feature extraction");

  RecognizeResult out;
  out.model_version = snap->version;
  {
    core::ReaderLock lock(&snap->mu);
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
  }
  // The storage lookups need nothing of the model: off the reader lock, so an AddView waiting
  // for it is not held up by store reads.
  for (const core::Detection& d : out.recognition.objects) {
    absl::StatusOr<storage::ObjectRecord> o = store_->GetObject(d.label);
    out.object_ids.push_back(o.ok() ? o->id : 0);
  }
  return out;
}

absl::Status Library::SameRequest(const storage::ViewRecord& seen, const AddViewParams& p) {
  auto taken = [&](const char* what) {
    return absl::AlreadyExistsError(
        absl::StrCat("request_id ", p.request_id, " was used by view ", seen.id, " (label \"",
                     seen.label, "\") with another ", what,
                     "; a request_id names one request (a retry sends the same "
                     "label and image)"));
  };
  if (seen.label != p.label) return taken("label");
  absl::StatusOr<std::string> image = store_->LoadImage(seen.id);
  if (absl::IsNotFound(image.status())) return absl::OkStatus();  // deleted meanwhile
  if (!image.ok()) return image.status();
  if (*image != p.image_bytes) return taken("image");
  return absl::OkStatus();
}

absl::StatusOr<AddViewResult> Library::AddView(const AddViewParams& p) {
  // A retry of an acknowledged request must not pay for feature extraction again.
  absl::StatusOr<std::optional<storage::ViewRecord>> seen = store_->FindRequest(p.request_id);
  if (!seen.ok()) return seen.status();
  if (seen->has_value()) {
    if (absl::Status same = SameRequest(**seen, p); !same.ok()) return same;
    return AddViewResult{(*seen)->id, (*seen)->object_id, true, model_version(),
                         (*seen)->num_keypoints};
  }
  if (!p.mask.empty() && (p.mask.cols != p.image.cols || p.mask.rows != p.image.rows)) {
    return absl::InvalidArgumentError(absl::StrCat("mask is ", p.mask.cols, "x", p.mask.rows,
                                                   ", image is ", p.image.cols, "x", p.image.rows));
  }
  std::shared_ptr<Snapshot> snap = current();
  core::FeatureOptions fopts = snap ? snap->options.features : options_.model.features;
  absl::StatusOr<core::Features> features = ExtractMasked(p.image, p.mask, fopts);
  if (!features.ok()) return features.status();
  if (features->size() == 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "the view of \"", p.label, "\" has no keypoints (", p.image.cols, "x", p.image.rows,
        " image without texture, or all masked): it could never be recognized"));
  }

  core::MutexLock write(&write_mu_);
  // A retrain may have swapped the model since the extraction.
  std::shared_ptr<Snapshot> now = current();
  if (now != snap) {
    snap = now;
    const core::FeatureOptions& nf = snap->options.features;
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
    nv.words = snap->tree->QuantizeAll(features->descriptors);
  }
  nv.created_at_ms = NowUnixMs();
  absl::StatusOr<storage::AddViewResult> stored = store_->AddView(nv);
  if (!stored.ok()) return Annotate(stored.status(), "storing the view");
  if (stored->duplicate) {
    // The same request_id stored by a concurrent call since the check above.
    if (absl::Status same = SameRequest(stored->view, p); !same.ok()) return same;
  }
  AddViewResult out{stored->view.id, stored->view.object_id, stored->duplicate,
                    snap ? snap->version : 0, stored->view.num_keypoints};
  if (stored->duplicate || !snap) return out;
  cache_->Put(snap->version, stored->view.id,
              std::make_shared<const core::ExternalViewData>(
                  core::ExternalViewData{std::move(nv.features), nv.words}));
  core::WriterLock lock(&snap->mu);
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
// one durable transaction.
absl::StatusOr<bool> Library::DeleteView(uint64_t view_id) {
  core::MutexLock write(&write_mu_);
  std::shared_ptr<Snapshot> snap = current();
  if (!snap) return store_->DeleteView(view_id);
  core::WriterLock lock(&snap->mu);
  absl::StatusOr<bool> deleted = store_->DeleteView(view_id);
  if (!deleted.ok()) return deleted;
  cache_->Erase(view_id);
  if (snap->model->views().count(view_id) != 0) {
    if (absl::Status s = snap->model->RemoveView(view_id); !s.ok()) return s;
  }
  return deleted;
}

absl::StatusOr<std::vector<uint64_t>> Library::DeleteObject(const std::string& label) {
  core::MutexLock write(&write_mu_);
  std::shared_ptr<Snapshot> snap = current();
  if (!snap) return store_->DeleteObject(label);
  core::WriterLock lock(&snap->mu);
  absl::StatusOr<std::vector<uint64_t>> ids = store_->DeleteObject(label);
  if (!ids.ok()) return ids;
  for (uint64_t id : *ids) {
    cache_->Erase(id);
    if (snap->model->views().count(id) == 0) continue;
    if (absl::Status s = snap->model->RemoveView(id); !s.ok()) return s;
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
    core::ReaderLock lock(&snap->mu);
    s.words = snap->model->tree().NumWords();
    s.model_version = snap->version;
    s.memory_bytes = snap->model->MemoryBytes();
  }
  if (std::shared_ptr<RetrainJob> job = running_retrain()) s.retrain = job->status();
  return s;
}

std::shared_ptr<RetrainJob> Library::running_retrain() const {
  core::MutexLock lock(&retrain_mu_);
  if (retrain_ && !retrain_->status().finished) return retrain_;
  return nullptr;
}

bool Library::CancelRetrain() {
  std::shared_ptr<RetrainJob> job = running_retrain();
  if (!job) return false;
  job->Cancel();
  return true;
}

}  // namespace odu::library
