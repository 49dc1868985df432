// A retrain, phase by phase (library.h). Each phase is one function of Library::Retrain; what
// one phase hands the next is a member. Writers keep running during every phase but the swap:
// a view added meanwhile is caught up at the swap, a view deleted meanwhile is skipped where it
// is met and left out at the swap, so neither fails the retrain.
#include <algorithm>
#include <chrono>
#include <limits>
#include <map>
#include <optional>
#include <system_error>
#include <thread>
#include <unordered_map>
#include <unordered_set>
#include <utility>

#include "absl/strings/str_cat.h"
#include "library_internal.h"
#include "odu/core/calibration_queries.h"
#include "odu/core/training_sample.h"
#include "odu/storage/sha256.h"

namespace odu::library {
class Library::Retrain {
 public:
  Retrain(Library& library, RetrainJob& job, const core::ModelOptions& options,
          std::string lease_owner)
      : lib_(library),
        job_(job),
        mo_(options),
        hash_(options.features.Hash()),
        lease_owner_(std::move(lease_owner)) {}

  // The phases in order: the new model's statistics, or the first error (CANCELLED when asked
  // to stop). `*replaced` gets the snapshot the swap replaced (null when there was none).
  absl::StatusOr<ModelInfo> Run(std::shared_ptr<Snapshot>* replaced);
  // The model row this retrain created (0 before the index phase).
  int64_t model_id() const { return model_id_; }

 private:
  absl::Status Features();
  absl::Status Tree();
  absl::Status Index();
  absl::Status Calibration();
  absl::StatusOr<ModelInfo> Swap(std::shared_ptr<Snapshot>* replaced);

  absl::Status StopIfCancelled() const {
    return job_.cancel_requested() ? absl::CancelledError("retrain cancelled") : absl::OkStatus();
  }
  void Report(const char* phase, uint64_t done, uint64_t total) {
    job_.Update({phase, done, total, false, absl::OkStatus(), {}});
  }
  // Stores words under the new model, leaving out views deleted since they were quantized.
  absl::Status PutWords(std::vector<storage::Store::ViewWords> batch);

  Library& lib_;
  RetrainJob& job_;
  const core::ModelOptions mo_;
  const uint64_t hash_;
  const std::string lease_owner_;
  const double started_ = NowSeconds();

  // Tree -> Calibration: the views of the training sample, in canonical order.
  std::unordered_map<uint64_t, size_t> sample_index_;  // view id -> index into key_view_ids_
  std::vector<uint64_t> key_view_ids_;
  std::vector<size_t> canonical_;  // indices into key_view_ids_
  // Tree -> Index, Swap.
  std::shared_ptr<const core::VocabularyTree> tree_;
  uint64_t training_descriptors_ = 0;
  // Index -> Calibration, Swap.
  storage::ModelRecord record_;
  int64_t model_id_ = 0;
  std::unique_ptr<core::Model> model_;
};

absl::StatusOr<ModelInfo> Library::Retrain::Run(std::shared_ptr<Snapshot>* replaced) {
  if (absl::Status s = Features(); !s.ok()) return s;
  if (absl::Status s = Tree(); !s.ok()) return s;
  if (absl::Status s = Index(); !s.ok()) return s;
  if (absl::Status s = Calibration(); !s.ok()) return s;
  if (absl::Status s = StopIfCancelled(); !s.ok()) return s;
  return Swap(replaced);
}

// 1. Features under the requested options, extracted from the stored images where the store
// has none under their hash (a retrain that changes the feature options).
absl::Status Library::Retrain::Features() {
  absl::StatusOr<std::vector<uint64_t>> todo = lib_.store_->ViewsWithoutFeatures(hash_);
  if (!todo.ok()) return todo.status();
  for (size_t i = 0; i < todo->size(); ++i) {
    if (absl::Status s = StopIfCancelled(); !s.ok()) return s;
    const uint64_t id = (*todo)[i];
    // The extraction is abandoned on cancel (core::ExtractFeaturesCancellable, joined by
    // ~Library): a cancel does not wait for the view in hand.
    absl::StatusOr<core::Features> f =
        lib_.FeaturesFromImage(id, mo_.features, [this] { return job_.cancel_requested(); });
    if (absl::IsCancelled(f.status())) return f.status();
    absl::Status stored = f.ok() ? lib_.store_->PutFeatures(id, hash_, *f) : f.status();
    if (!stored.ok() && !absl::IsNotFound(stored)) {  // NOT_FOUND: deleted meanwhile
      return Annotate(stored, absl::StrCat("view ", id));
    }
    Report(kPhaseFeatures, i + 1, todo->size());
  }
  return absl::OkStatus();
}

// 2. The tree, on an even subsample of at most max_training_descriptors in the views' canonical
// order (core/training_sample.h: the same views train the same tree whatever order the robots
// added them in). Two streaming passes, count then copy, so memory stays bounded by the sample,
// not the library. Views added between the passes are not in the sample; views deleted between
// them leave it.
absl::Status Library::Retrain::Tree() {
  std::vector<uint64_t> keys;
  std::vector<int> row_counts;
  absl::Status s =
      lib_.store_->ForEachFeatures(hash_, [&](const storage::ViewRecord& v, core::Features&& f) {
        sample_index_.emplace(v.id, keys.size());
        keys.push_back(core::DescriptorKey(f.descriptors));
        key_view_ids_.push_back(v.id);
        row_counts.push_back(f.descriptors.rows);
        return StopIfCancelled();
      });
  if (!s.ok()) return s;
  absl::StatusOr<core::TrainingSample> sample = core::TrainingSample::Create(
      keys, row_counts, static_cast<size_t>(mo_.max_training_descriptors));
  if (!sample.ok()) return sample.status();
  canonical_ = sample->order();
  const uint64_t total_rows = sample->total_rows();
  if (total_rows == 0) return absl::FailedPreconditionError("no view has keypoints to train on");
  uint64_t seen = 0;
  s = lib_.store_->ForEachFeatures(hash_, [&](const storage::ViewRecord& v, core::Features&& f) {
    const auto it = sample_index_.find(v.id);
    if (it == sample_index_.end()) return absl::OkStatus();  // added after the counting pass
    if (absl::Status t = sample->Take(it->second, f.descriptors); !t.ok()) return t;
    seen += static_cast<uint64_t>(f.descriptors.rows);
    Report(kPhaseTreeSample, seen, total_rows);
    return StopIfCancelled();
  });
  if (!s.ok()) return s;
  cv::Mat training = sample->Finish();
  training_descriptors_ = static_cast<uint64_t>(training.rows);
  // The job's cancel flag itself: the build polls it between k-means iterations.
  absl::StatusOr<std::unique_ptr<core::VocabularyTree>> tree = core::VocabularyTree::Build(
      training, mo_.tree, hash_, [&](uint64_t d, uint64_t t) { Report(kPhaseTree, d, t); },
      &job_.cancel_);
  if (!tree.ok()) return tree.status();
  tree_ = *std::move(tree);
  return absl::OkStatus();
}

absl::Status Library::Retrain::PutWords(std::vector<storage::Store::ViewWords> batch) {
  for (;;) {
    absl::Status put = lib_.store_->PutWords(model_id_, batch);
    if (!absl::IsNotFound(put)) return put;
    // A view of the batch was deleted since it was read (the store wrote nothing): leave out
    // every view that is gone now, and try again.
    std::vector<storage::Store::ViewWords> kept;
    for (storage::Store::ViewWords& w : batch) {
      absl::StatusOr<storage::ViewRecord> v = lib_.store_->GetView(w.view_id);
      if (v.ok()) {
        kept.push_back(std::move(w));
      } else if (!absl::IsNotFound(v.status())) {
        return v.status();
      }
    }
    if (kept.size() == batch.size()) return put;  // not a deleted view: the model is gone
    batch = std::move(kept);
  }
}

// 3. The index: every view quantized with the new tree, its words stored under the new model.
absl::Status Library::Retrain::Index() {
  ModelInfo stats;
  stats.words = tree_->NumWords();
  stats.training_descriptors = training_descriptors_;
  record_.tree = tree_->Serialize();
  record_.sha256 = storage::Sha256Hex(record_.tree);
  record_.feature_hash = hash_;
  record_.created_at_ms = NowUnixMs();
  record_.parameters_json = ModelParametersJson(mo_, stats);
  absl::StatusOr<int64_t> model_id = lib_.store_->CreateModel(record_);
  if (!model_id.ok()) return model_id.status();
  model_id_ = *model_id;
  absl::StatusOr<std::unique_ptr<core::Model>> model = core::Model::Create(tree_, mo_);
  if (!model.ok()) return model.status();
  model_ = *std::move(model);
  // Calibration runs while views may be deleted: a view gone then is no evidence, not an error.
  model_->SetFeatureLoader(lib_.LoaderFor(model_id_, hash_, /*lenient=*/true));
  model_->SetIdfRefreshFraction(std::numeric_limits<double>::infinity());
  std::vector<storage::Store::ViewWords> batch;
  uint64_t indexed = 0;
  // Views added since the tree pass are indexed too: count them in the total, and never let
  // done pass it (more may arrive during this pass).
  absl::StatusOr<uint64_t> index_total = lib_.store_->CountViews();
  if (!index_total.ok()) return index_total.status();
  absl::Status s =
      lib_.store_->ForEachFeatures(hash_, [&](const storage::ViewRecord& v, core::Features&& f) {
        ++indexed;
        if (f.size() > 0) {
          std::vector<uint32_t> words = tree_->QuantizeAll(f.descriptors);
          batch.push_back({v.id, words});
          if (absl::Status a = model_->AddExternalView(v.label, std::move(words), v.id).status();
              !a.ok()) {
            return a;
          }
        }
        if (batch.size() >= 512) {
          if (absl::Status p = PutWords(std::move(batch)); !p.ok()) return p;
          batch.clear();
        }
        Report(kPhaseIndex, indexed, std::max(*index_total, indexed));
        return StopIfCancelled();
      });
  if (!s.ok()) return s;
  if (!batch.empty()) {
    if (absl::Status p = PutWords(std::move(batch)); !p.ok()) return p;
  }
  model_->SetIdfRefreshFraction(mo_.index.idf_refresh_fraction);
  model_->SetIndexThreads(lib_.options_.load_threads);
  model_->RefreshIdf();
  model_->SetIndexThreads(1);
  return absl::OkStatus();
}

// 4. Calibration on warped copies of stored images (core/calibration_queries.h, as `odufinder
// build` does offline).
absl::Status Library::Retrain::Calibration() {
  const std::map<uint64_t, core::View>& views = model_->views();
  const LibraryOptions& o = lib_.options_;
  if (o.calibration_queries == 0 || views.size() < 2) return absl::OkStatus();
  // In the canonical order of the training sample (reproducible whatever the order the views
  // were added in); views added during this retrain go last, by id.
  std::vector<core::CalibrationSource> sources;
  for (size_t i : canonical_) {
    const auto v = views.find(key_view_ids_[i]);
    if (v != views.end()) sources.push_back({model_->labels()[v->second.object_id], v->first});
  }
  for (const auto& [id, v] : views) {
    if (!sample_index_.contains(id)) sources.push_back({model_->labels()[v.object_id], id});
  }
  storage::Store* store = lib_.store_.get();
  auto load_image = [store](uint64_t id) -> absl::StatusOr<cv::Mat> {
    absl::StatusOr<std::string> bytes = store->LoadImage(id);
    if (!bytes.ok()) return bytes.status();  // NOT_FOUND: deleted meanwhile, skipped
    absl::StatusOr<cv::Mat> img =
        core::DecodeImage(std::vector<uint8_t>(bytes->begin(), bytes->end()));
    if (!img.ok()) return Annotate(img.status(), absl::StrCat("stored image of view ", id));
    return img;
  };
  absl::StatusOr<std::vector<core::Model::CalibrationQuery>> queries = core::MakeCalibrationQueries(
      sources, {o.calibration_queries, o.calibration_seed, o.retrain_threads}, mo_.features,
      load_image, [this] { return job_.cancel_requested(); },
      [this](size_t done, size_t total) { Report(kPhaseCalibration, done, total); });
  if (!queries.ok()) return queries.status();
  // A fit needs both outcomes: a library of one object keeps the uncalibrated prior.
  absl::StatusOr<core::CalibrationFit> fit = core::FitCalibration(*model_, *queries, o.recognizer);
  if (!fit.ok()) return fit.status();
  return lib_.store_->SetCalibration(model_id_, model_->calibration().Serialize());
}

// 5. The swap: catch up with the writes made meanwhile, activate, replace the snapshot.
absl::StatusOr<ModelInfo> Library::Retrain::Swap(std::shared_ptr<Snapshot>* replaced) {
  Report(kPhaseSwap, 0, 1);
  core::MutexLock write(&lib_.write_mu_);
  absl::StatusOr<std::vector<uint64_t>> missing = lib_.store_->ViewsWithoutWords(model_id_);
  if (!missing.ok()) return missing.status();
  absl::StatusOr<std::vector<storage::Store::ViewWords>> catch_up =
      lib_.IndexViewsWithoutWords(*missing, mo_.features, *model_);
  if (!catch_up.ok()) return catch_up.status();
  // Views deleted meanwhile (deletes wait for the writers' lock, so none comes now).
  std::vector<uint64_t> gone;
  for (const auto& [id, v] : model_->views()) {
    absl::StatusOr<storage::ViewRecord> rec = lib_.store_->GetView(id);
    if (absl::IsNotFound(rec.status())) {
      gone.push_back(id);
    } else if (!rec.ok()) {
      return rec.status();
    }
  }
  for (uint64_t id : gone) {
    if (absl::Status r = model_->RemoveView(id); !r.ok()) return r;
  }
  if (!catch_up->empty() || !gone.empty()) model_->RefreshIdf();
  // Still this server's turn (replicas): a lease that lapsed may be another server's now.
  if (absl::Status l = lib_.store_->RenewRetrainLease(lease_owner_, lib_.options_.retrain_lease_ms);
      !l.ok()) {
    return Annotate(l, "before activating the new model");
  }
  if (absl::Status a = lib_.store_->ActivateModel(model_id_, *catch_up); !a.ok()) return a;
  // Served from now on: a view that cannot be read fails the recognition that needed it.
  model_->SetFeatureLoader(lib_.LoaderFor(model_id_, hash_, /*lenient=*/false));

  ModelInfo info;
  info.version = model_id_;
  info.branching = mo_.tree.branching;
  info.levels = mo_.tree.levels;
  info.seed = mo_.tree.seed;
  info.words = tree_->NumWords();
  info.training_descriptors = training_descriptors_;
  info.sha256 = record_.sha256;
  info.created_at_ms = record_.created_at_ms;
  info.views = model_->views().size();
  // Objects with a view now (a label stays interned after its last view is deleted).
  std::unordered_set<uint32_t> objects;
  for (const auto& [id, v] : model_->views()) objects.insert(v.object_id);
  info.objects = objects.size();
  info.build_seconds = NowSeconds() - started_;
  std::shared_ptr<Snapshot> snap = lib_.MakeSnapshot(model_id_, info, std::move(model_));
  {
    core::MutexLock lock(&lib_.snapshot_mu_);
    *replaced = std::exchange(lib_.snapshot_, std::move(snap));
  }
  Report(kPhaseSwap, 1, 1);
  return info;
}

// ---------------------------------------------------------------------------------------------

absl::Status CheckRetrainBounds(const core::ModelOptions& o) {
  using B = RetrainBounds;
  auto over = [](const char* name, auto value, auto limit, const char* note = "") {
    return absl::InvalidArgumentError(absl::StrCat(name, " is ", value,
                                                   ", a retrain allows at most ", limit, note,
                                                   " (library.h, RetrainBounds)"));
  };
  const core::FeatureOptions& f = o.features;
  if (f.max_image_side == 0 || f.max_image_side > B::kMaxImageSide) {
    return over("features.max_image_side", f.max_image_side, B::kMaxImageSide,
                f.max_image_side == 0 ? " (0, never downscaling, is not allowed)" : "");
  }
  if (f.min_image_side > B::kMaxMinImageSide) {
    return over("features.min_image_side", f.min_image_side, B::kMaxMinImageSide);
  }
  if (f.max_keypoints == 0 || f.max_keypoints > B::kMaxKeypoints) {
    return over("features.max_keypoints", f.max_keypoints, B::kMaxKeypoints,
                f.max_keypoints == 0 ? " (0, every keypoint, is not allowed)" : "");
  }
  double words = 1;
  for (int i = 0; i < o.tree.levels; ++i) words *= o.tree.branching;
  if (words > static_cast<double>(B::kMaxWords)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "tree.branching ^ tree.levels is ", o.tree.branching, "^", o.tree.levels, " = ", words,
        " words, a retrain allows at most ", B::kMaxWords, " (library.h, RetrainBounds)"));
  }
  if (o.tree.max_iterations > B::kMaxIterations) {
    return over("tree.max_iterations", o.tree.max_iterations, B::kMaxIterations);
  }
  if (o.max_training_descriptors > B::kMaxTrainingDescriptors) {
    return over("max_training_descriptors", o.max_training_descriptors, B::kMaxTrainingDescriptors);
  }
  return absl::OkStatus();
}

absl::StatusOr<std::shared_ptr<RetrainJob>> Library::StartRetrain(const RetrainParams& params) {
  std::shared_ptr<Snapshot> snap = current();
  core::ModelOptions mo = snap ? snap->options : options_.model;
  if (params.change) {
    if (absl::Status s = params.change(mo); !s.ok()) return s;
  }
  mo.tree.num_threads = options_.retrain_threads;
  if (absl::Status s = mo.Validate(); !s.ok()) return s;
  if (absl::Status s = CheckRetrainBounds(mo); !s.ok()) return s;
  absl::StatusOr<uint64_t> n = store_->CountViews();
  if (!n.ok()) return n.status();
  if (*n == 0) {
    return absl::FailedPreconditionError(
        "the library is empty: add views (AddView / odufinder import) before Retrain");
  }
  core::MutexLock lock(&retrain_mu_);
  if (retrain_ && !retrain_->status().finished) {
    const RetrainStatus st = retrain_->status();
    return absl::FailedPreconditionError(
        absl::StrCat("retrain ", retrain_->id(), " is running (phase ", st.phase, ", ", st.done,
                     "/", st.total, "); wait for it or CancelRetrain"));
  }
  if (retrain_thread_.joinable()) retrain_thread_.join();  // the previous one has finished
  // Fleet-wide (replicas): one retrain at a time across every server on the store.
  // The instance tag tells two processes of one name apart (a restarted server, or two given
  // the same --replica-name): a lease is never taken over because its holder has our name.
  const std::string owner =
      absl::StrCat(options_.replica_name.empty() ? "server" : options_.replica_name, " retrain ",
                   next_job_id_, " [", instance_, "]");
  std::optional<storage::RetrainLease> lapsed;
  if (absl::Status l = store_->AcquireRetrainLease(owner, options_.retrain_lease_ms, &lapsed);
      !l.ok()) {
    return l;
  }
  auto job = std::shared_ptr<RetrainJob>(new RetrainJob(next_job_id_++));
  job->Update({kPhaseFeatures, 0, *n, false, absl::OkStatus(), {}});
  retrain_ = job;
  try {
    retrain_thread_ =
        std::thread([this, job, mo, owner, lapsed] { RunRetrain(job, mo, owner, lapsed); });
  } catch (const std::system_error& e) {
    (void)store_->ReleaseRetrainLease(owner);
    const absl::Status failed =
        absl::ResourceExhaustedError(absl::StrCat("cannot start the retrain's thread: ", e.what()));
    job->Update({kPhaseFailed, 0, 0, true, failed, {}});
    return failed;
  }
  return job;
}

void Library::RunRetrain(const std::shared_ptr<RetrainJob>& job, const core::ModelOptions& options,
                         const std::string& lease_owner,
                         const std::optional<storage::RetrainLease>& lapsed) {
  if (lapsed.has_value()) {
    // A server died mid-retrain: its retrain failed; with the lease held here no other runs,
    // so every model never activated is that one's (or older crashes').
    absl::StatusOr<int> pruned = store_->PruneModels(options_.keep_models, true);
    if (log_) {
      log_(absl::StrCat("retrain ", lapsed->owner,
                        " lapsed without finishing (its server "
                        "stopped renewing the lease): marked failed, ",
                        pruned.ok() ? absl::StrCat(*pruned, " unfinished model(s) deleted")
                                    : std::string(pruned.status().message())));
    }
  }
  // The lease is renewed every third of its length; a renewal refused (another server holds
  // it) or failing for longer than the lease stops the retrain. The renewer is woken at once
  // when the retrain ends, so the lease is released right after the swap: a Retrain asked for
  // as soon as this one reports done must not find its lease still held.
  core::Mutex stop_mu;
  core::CondVar stop_cv;
  bool stop = false;  // under stop_mu
  std::atomic<bool> lost{false};
  auto renew = [&] {
    const auto period = std::chrono::milliseconds(options_.retrain_lease_ms / 3);
    auto last_ok = std::chrono::steady_clock::now();
    auto next = last_ok + period;
    for (;;) {
      {
        core::MutexLock lock(&stop_mu);
        while (!stop && std::chrono::steady_clock::now() < next) {
          stop_cv.WaitUntil(&stop_mu, next);
        }
        if (stop) return;
      }
      const absl::Status r = store_->RenewRetrainLease(lease_owner, options_.retrain_lease_ms);
      const auto now = std::chrono::steady_clock::now();
      if (r.ok()) last_ok = now;
      if (absl::IsFailedPrecondition(r) ||
          now - last_ok > std::chrono::milliseconds(options_.retrain_lease_ms)) {
        lost = true;
        job->Cancel();
        return;
      }
      next = now + period;
    }
  };
  std::thread renewer;
  absl::Status started;
  try {
    renewer = std::thread(renew);
  } catch (const std::system_error& e) {
    started = absl::ResourceExhaustedError(
        absl::StrCat("cannot start the retrain lease's renewal thread: ", e.what()));
  }
  std::shared_ptr<Snapshot> replaced;
  Retrain retrain(*this, *job, options, lease_owner);
  absl::StatusOr<ModelInfo> info = started.ok() ? retrain.Run(&replaced) : started;
  {
    core::MutexLock lock(&stop_mu);
    stop = true;
  }
  stop_cv.SignalAll();
  if (renewer.joinable()) renewer.join();
  if (lost && !info.ok()) {
    info = absl::AbortedError(
        absl::StrCat("retrain abandoned: its lease (", lease_owner, ") could not be renewed for ",
                     options_.retrain_lease_ms / 1000.0, " s, so another server may retrain now"));
  }
  (void)store_->ReleaseRetrainLease(lease_owner);  // an error: it lapses by itself
  RetrainStatus last = job->status();
  last.finished = true;
  if (info.ok()) {
    last.phase = kPhaseDone;
    last.model = *info;
    last.status = absl::OkStatus();
  } else {
    last.phase = absl::IsCancelled(info.status()) ? kPhaseCancelled : kPhaseFailed;
    last.status = info.status();
    // The model and its words: it will never be served.
    if (retrain.model_id() != 0) DeleteModelLater(retrain.model_id());
  }
  // Retired: its words go when its last recognition ends (now, when none is running).
  if (replaced) replaced->retired.store(true, std::memory_order_release);
  replaced.reset();
  job->Update(last);
}

}  // namespace odu::library
