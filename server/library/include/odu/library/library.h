// The model library: the stored views (storage::Store) and the in-memory model that recognizes
// them (core::Model), kept in step. What the gRPC service serves, without gRPC: no protobuf,
// gRPC or logging library in this header or on this module's link line (the service decodes a
// call, calls one method here, encodes the answer).
//
// Snapshots: the model in use is a Snapshot held by shared_ptr and replaced whole by a
// retrain. A Recognize takes the current snapshot, extracts features without any lock, then
// reads the model under the snapshot's reader lock (query + verification, ~10 ms). AddView
// extracts and quantizes without any lock, stores the view (one durable transaction), then
// takes the writer lock only to insert the words into the index (microseconds; about once per
// 10 % growth of the library the IDF table is refreshed inside that lock, O(postings)).
// core::FairSharedMutex lets a waiting writer in first, so a steady stream of readers cannot
// starve AddView.
//
// Memory: the snapshot keeps the tree, the index and each view's words; keypoints and
// descriptors stay in the store and are read for the views being verified, through an LRU cache
// (`feature_cache_views`).
//
// Before the first retrain there is no model: AddView stores views (features, no words) and
// Recognize fails with FAILED_PRECONDITION saying that a retrain is needed. The choice: a tree
// trained on a handful of views recognizes poorly and silently; an explicit status lets the
// operator decide when the library is big enough.
//
// A retrain runs on its own thread, in named phases (RetrainStatus::phase): "features"
// (re-extracted from the stored images when the feature options changed), "tree-sample" and
// "tree", "index", "calibration", "swap". Views added or deleted while it runs are caught up at
// the swap, which holds the writers' lock: the new model is made active in the store in one
// transaction and the snapshot replaced. A view deleted during an earlier phase is left out
// (it never fails the retrain). The replaced snapshot is retired: when its last recognition
// releases it, its model's words are deleted from the store, on the library's housekeeping
// thread. A failed or cancelled retrain's words are deleted the same way.
//
// Replicas: on a store that several servers share (Store::LastChange answers: PostgreSQL), a
// follower thread applies the other servers' changes from the store's change log, in order:
// a view added elsewhere is indexed here (its words under this model read from the store, or
// quantized from its stored features and stored), a view deleted elsewhere leaves the index,
// and a model activated elsewhere is loaded and swapped in. The thread waits on
// Store::WaitForChange (LISTEN/NOTIFY), at most `follow_poll_ms` between reads of the log, so a
// missed wake-up costs latency, never a change; after any gap (a lost connection, a restart)
// it resumes from the last change it applied. Changes this server made are already applied
// (AddView and deletes update the index themselves: read your writes) and are skipped. In this
// mode verification reads a view deleted elsewhere as "no evidence" instead of failing, and a
// replaced model's words stay until retention prunes the model (other replicas may still serve
// it for a moment).
//
// Thread safety: every public method may be called concurrently.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <thread>
#include <unordered_map>
#include <vector>

#include "absl/status/statusor.h"
#include "odu/core/mutex.h"
#include "odu/core/recognizer.h"
#include "odu/core/thread_pool.h"
#include "odu/storage/store.h"

namespace odu::library {

struct LibraryOptions {
  // Parameters of the first model (a retrain starts from the current model's and applies its
  // RetrainParams on top).
  core::ModelOptions model;
  core::RecognizerOptions recognizer;
  int calibration_queries = 200;  // warped stored images the confidence model is fitted on
  uint64_t calibration_seed = 7;
  size_t feature_cache_views = 256;  // views whose keypoints/descriptors stay cached (~200 KB each)
  // Threads of a retrain's tree build and of its calibration queries' feature extraction.
  int retrain_threads = 2;
  // Threads indexing the views at start-up and at the end of a retrain's index pass.
  int load_threads = 2;
  // Retention: how many replaced models keep their row (tree, parameters, calibration: the
  // history GetStats and a rollback by hand can use); their words go once no recognition uses
  // them. Models of failed or cancelled retrains are deleted whole, at the failure and (those
  // a crash left) at start-up. 0..1000.
  int keep_models = 2;
  // Replicas: the longest wait between two reads of the store's change log (a wake-up comes
  // sooner when the store has them). 10..60000.
  int follow_poll_ms = 500;
  // Replicas: this server's name in the retrain lease and in the messages other servers give
  // ("host-a:50051"); empty: "server".
  std::string replica_name;
  // Replicas: the retrain lease's length (renewed every third of it while the retrain runs):
  // a server that dies mid-retrain blocks other retrains this long. 1000..3600000.
  int retrain_lease_ms = 30000;
  absl::Status Validate() const;
};

struct RecognizeParams {
  int top_n = 10;  // 1..100
  bool clusters = true;
  bool verify = true;
  std::vector<std::string> scope;  // labels; empty = all
  // Acceptance threshold of this call, [0, 1]; unset = LibraryOptions::recognizer's.
  std::optional<double> min_confidence;
};

struct RecognizeResult {
  core::Recognition recognition;
  std::vector<uint64_t> object_ids;  // storage object id per recognition.objects entry
  int64_t model_version = 0;
};

struct AddViewParams {
  std::string label;
  std::string request_id;
  std::string source;
  std::string robot_id;
  std::string image_bytes;  // stored as received
  cv::Mat image;            // decoded, 8-bit BGR
  cv::Mat mask;             // optional 8-bit, image size; non-zero = ignore
};

struct AddViewResult {
  uint64_t view_id = 0;
  uint64_t object_id = 0;
  bool duplicate = false;
  int64_t model_version = 0;
  int num_keypoints = 0;
};

// What a retrain may ask for, whoever asks (an admin's request or the server's first-model
// flags), so that no option turns a retrain into a memory or CPU bomb: SIFT's memory grows
// with the pixels (about 235 bytes a pixel with the doubled first octave), the tree with K^L,
// the k-means with the training sample. StartRetrain refuses more with INVALID_ARGUMENT
// naming the option, the value and the limit. Tighter than core/model_options.h's limits,
// which also bound offline builds.
struct RetrainBounds {
  static constexpr int kMaxImageSide = 2048;       // features.max_image_side; 0 (never) refused
  static constexpr int kMaxMinImageSide = 1024;    // features.min_image_side
  static constexpr int kMaxKeypoints = 20000;      // features.max_keypoints; 0 (all) refused
  static constexpr uint64_t kMaxWords = 1u << 21;  // tree.branching ^ tree.levels
  static constexpr int kMaxIterations = 100;       // tree.max_iterations
  static constexpr int kMaxTrainingDescriptors = 8'000'000;  // 1 GB of descriptors
};
absl::Status CheckRetrainBounds(const core::ModelOptions& options);

struct RetrainParams {
  // Changes the current model's options (the first model's, before the first retrain) into
  // the new model's, which are then validated; nullptr keeps them. A non-OK status is the
  // retrain's answer.
  std::function<absl::Status(core::ModelOptions&)> change;
};

struct ModelInfo {
  int64_t version = 0;
  int branching = 0;
  int levels = 0;
  uint64_t seed = 0;
  uint64_t words = 0;
  uint64_t views = 0;
  uint64_t objects = 0;
  uint64_t training_descriptors = 0;
  std::string sha256;
  int64_t created_at_ms = 0;
  double build_seconds = 0;
};

// The phases a retrain reports, in order, then one of the three ends.
inline constexpr char kPhaseFeatures[] = "features";
inline constexpr char kPhaseTreeSample[] = "tree-sample";
inline constexpr char kPhaseTree[] = "tree";
inline constexpr char kPhaseIndex[] = "index";
inline constexpr char kPhaseCalibration[] = "calibration";
inline constexpr char kPhaseSwap[] = "swap";
inline constexpr char kPhaseDone[] = "done";
inline constexpr char kPhaseFailed[] = "failed";
inline constexpr char kPhaseCancelled[] = "cancelled";

struct RetrainStatus {
  std::string phase;  // one of the kPhase* names
  uint64_t done = 0;
  uint64_t total = 0;
  bool finished = false;
  absl::Status status;  // final status when finished
  ModelInfo model;      // when finished OK
};

// One running or finished retrain. Listeners get every status change (coalescing is theirs).
class RetrainJob {
 public:
  using Listener = std::function<void(const RetrainStatus&)>;
  RetrainStatus status() const;
  // Registers a listener and calls it at once with the current status; returns a handle for
  // Unsubscribe. Listeners are called on the retrain's thread, without the job's lock held; a
  // listener that blocks holds the retrain at that point (tests pause a phase this way).
  uint64_t Subscribe(const Listener& listener);
  void Unsubscribe(uint64_t handle);
  // Asks the retrain to stop: it ends CANCELLED at its next check (between views, between
  // k-means iterations of the tree build); the swap, once begun, completes.
  void Cancel() { cancel_ = true; }
  bool cancel_requested() const { return cancel_; }
  int64_t id() const { return id_; }

 private:
  friend class Library;
  explicit RetrainJob(int64_t id) : id_(id) {}
  void Update(const RetrainStatus& s);
  const int64_t id_;
  std::atomic<bool> cancel_{false};  // read by the tree build directly
  mutable core::Mutex mu_;
  RetrainStatus status_ ABSL_GUARDED_BY(mu_);
  std::unordered_map<uint64_t, Listener> listeners_ ABSL_GUARDED_BY(mu_);
  uint64_t next_handle_ ABSL_GUARDED_BY(mu_) = 1;
};

struct LibraryStats {
  uint64_t objects = 0;
  uint64_t views = 0;
  uint64_t words = 0;
  int64_t model_version = 0;
  uint64_t memory_bytes = 0;
  std::optional<RetrainStatus> retrain;  // when one is running
};

class Library {
 public:
  // Loads the active model and every view's words (quantizing views that lack words under it,
  // e.g. added before the first model). `log` receives start-up messages.
  static absl::StatusOr<std::unique_ptr<Library>> Open(
      std::unique_ptr<storage::Store> store, const LibraryOptions& options,
      const std::function<void(const std::string&)>& log = nullptr);
  // Cancels and joins a running retrain, then runs the housekeeping already queued.
  ~Library();

  // `cancelled` is polled between stages; CANCELLED when it returns true.
  absl::StatusOr<RecognizeResult> Recognize(const cv::Mat& image, const RecognizeParams& params,
                                            const std::function<bool()>& cancelled) const;
  // A request_id seen before: the view stored then (duplicate = true) when the label and the
  // image bytes are the same, ALREADY_EXISTS naming that view when either differs.
  absl::StatusOr<AddViewResult> AddView(const AddViewParams& params);
  // FAILED_PRECONDITION when a retrain runs (naming it) or the library has no views.
  absl::StatusOr<std::shared_ptr<RetrainJob>> StartRetrain(const RetrainParams& params);
  // False when no retrain is running.
  bool CancelRetrain();
  std::shared_ptr<RetrainJob> running_retrain() const;

  absl::StatusOr<bool> DeleteView(uint64_t view_id);
  absl::StatusOr<std::vector<uint64_t>> DeleteObject(const std::string& label);
  storage::Store& store() { return *store_; }
  LibraryStats Stats() const;
  int64_t model_version() const;
  // Whether the store is shared with other servers (a follower applies their changes).
  bool replicated() const { return replicated_; }
  // The store's change log seq up to which this server has applied every change.
  int64_t applied_change() const { return applied_seq_.load(std::memory_order_acquire); }

 private:
  struct Snapshot;
  class FeatureCache;
  // OK when `p` is the request that stored `seen` again (same label and image bytes).
  absl::Status SameRequest(const storage::ViewRecord& seen, const AddViewParams& p);
  class Retrain;  // the phases (retrain.cc)
  Library(std::unique_ptr<storage::Store> store, const LibraryOptions& options,
          std::unique_ptr<core::ThreadPool> housekeeping);
  std::shared_ptr<Snapshot> current() const;
  // A snapshot of model `version`; its release deletes the model's words from the store once
  // Retire() was called (on the housekeeping thread).
  std::shared_ptr<Snapshot> MakeSnapshot(int64_t version, const ModelInfo& info,
                                         std::unique_ptr<core::Model> model);
  absl::StatusOr<std::shared_ptr<Snapshot>> LoadSnapshot(
      const storage::ModelRecord& record, const std::function<void(const std::string&)>& log);
  // Queues the retirement of a replaced model (housekeeping): its words are deleted, and the
  // models beyond options_.keep_models with them. An error leaves them to the next start-up,
  // which deletes the words of every model older than the active one and prunes the rest.
  void RetireLater(int64_t model_id);
  // Queues the deletion of a model that will never be served (a failed or cancelled retrain).
  void DeleteModelLater(int64_t model_id);
  // Start-up retention (no retrain runs): Store::PruneModels(keep_models, never_activated).
  void PruneAtStart(const std::function<void(const std::string&)>& log);
  // `lease_owner`: the fleet-wide retrain lease this retrain holds (released at its end);
  // `lapsed`: a previous holder that died mid-retrain (its unfinished model is deleted first).
  void RunRetrain(const std::shared_ptr<RetrainJob>& job, const core::ModelOptions& options,
                  const std::string& lease_owner,
                  const std::optional<storage::RetrainLease>& lapsed);
  // Replicas (see the top): the follower thread's loop, one pass over the new changes, and
  // each kind of change. Reload loads the store's active model whole and swaps it in (a model
  // activated elsewhere; `force`: also when it is the one served, after the log was trimmed).
  absl::Status StartFollowing();  // the follower thread, when replicated_
  void Follow();
  absl::Status ApplyChanges();
  absl::Status ApplyViewAdded(uint64_t view_id);
  absl::Status ApplyViewDeleted(uint64_t view_id);
  absl::Status Reload(bool force);
  // Quantizes and indexes into `model` each of `ids` (views without words under it): features
  // from the store, or extracted from the stored image under `options` (and stored) when the
  // store has none. Untextured views and views deleted meanwhile are skipped. Returns the words
  // made, for the caller to store (LoadSnapshot's repair, the retrain's catch-up at the swap).
  // A view's features under `options`: the stored ones, or extracted from its stored image and
  // stored. NOT_FOUND when the view is gone; other errors name the view.
  absl::StatusOr<core::Features> StoredFeatures(uint64_t id, const core::FeatureOptions& options);
  absl::StatusOr<std::vector<storage::Store::ViewWords>> IndexViewsWithoutWords(
      const std::vector<uint64_t>& ids, const core::FeatureOptions& options, core::Model& model);
  // A stored image's features; with `cancelled`, abandoned (CANCELLED) as soon as it returns
  // true (core::ExtractFeaturesCancellable; the helper goes to stragglers_, joined by
  // ~Library).
  absl::StatusOr<core::Features> FeaturesFromImage(
      uint64_t view_id, const core::FeatureOptions& options,
      const std::function<bool()>& cancelled = nullptr);
  // What verification reads of a view: features and words from the store, through the cache.
  // `lenient`: a view deleted meanwhile reads as a view without features (no evidence), for a
  // retrain's calibration, which runs while views may be deleted; strict (NOT_FOUND fails the
  // recognition) for the served model, whose deletes exclude its readers.
  core::FeatureLoader LoaderFor(int64_t model_id, uint64_t feature_hash, bool lenient) const;

  const std::unique_ptr<storage::Store> store_;
  const LibraryOptions options_;
  const std::unique_ptr<FeatureCache> cache_;

  mutable core::Mutex snapshot_mu_;
  std::shared_ptr<Snapshot> snapshot_ ABSL_GUARDED_BY(snapshot_mu_);

  // Serializes the library's writers (AddView, deletes, the retrain's swap). Taken before a
  // snapshot's lock, never after.
  core::Mutex write_mu_ ABSL_ACQUIRED_BEFORE(snapshot_mu_);

  mutable core::Mutex retrain_mu_;
  std::shared_ptr<RetrainJob> retrain_ ABSL_GUARDED_BY(retrain_mu_);
  std::thread retrain_thread_ ABSL_GUARDED_BY(retrain_mu_);
  // Feature extractions a cancelled retrain left to finish (at most one per cancel).
  core::Mutex stragglers_mu_;
  std::vector<std::thread> stragglers_ ABSL_GUARDED_BY(stragglers_mu_);
  int64_t next_job_id_ ABSL_GUARDED_BY(retrain_mu_) = 1;

  // Replicas: set at Open, before the follower starts.
  bool replicated_ = false;
  // 8 random hex digits naming this Library instance in the retrain lease.
  const std::string instance_;
  std::function<void(const std::string&)> log_;
  std::atomic<int64_t> applied_seq_{0};
  std::atomic<bool> stop_following_{false};
  std::thread follower_;

  // One thread deleting retired models' words; declared last so that it is stopped (running
  // what is queued) while the store is still there.
  std::unique_ptr<core::ThreadPool> housekeeping_;
};

// Parameters of a model as stored in its manifest (models.parameters_json).
std::string ModelParametersJson(const core::ModelOptions& options, const ModelInfo& info);
absl::StatusOr<core::ModelOptions> ParseModelParameters(const std::string& json,
                                                        ModelInfo* info = nullptr);

}  // namespace odu::library
