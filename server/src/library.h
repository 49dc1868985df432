// The model library behind the service: the stored views (storage::Store) and the in-memory
// model that recognizes them (core::Model), kept in step; no gRPC here.
//
// Snapshots: the model in use is a Snapshot held by shared_ptr and replaced atomically by a
// Retrain. A Recognize takes the current snapshot, extracts features without any lock, then
// reads the model under the snapshot's reader lock (query + verification, ~10 ms). AddView
// extracts and quantizes without any lock, stores the view (one fsync'ed transaction), then
// takes the writer lock only to insert the words into the index (microseconds; about once per
// 10 % growth of the library the IDF table is refreshed inside that lock, O(postings)).
// FairSharedMutex lets a waiting writer in first, so a steady stream of readers cannot starve
// AddView.
//
// Memory: the snapshot keeps the tree, the index and each view's words; keypoints and
// descriptors stay in the database and are read for the views being verified, through an LRU
// cache (`feature_cache_views`).
//
// Before the first Retrain there is no model: AddView stores views (features, no words) and
// Recognize fails with FAILED_PRECONDITION saying that a Retrain is needed. The choice: a
// tree trained on a handful of views recognizes poorly and silently; an explicit status lets
// the operator decide when the library is big enough.
//
// Retrain runs on its own thread: features (re-extracted from the stored images when the
// feature options change), tree, index, calibration, then the swap. At the swap the writer
// mutex is held: views added or deleted during the retrain are caught up, the new model is
// made active in the database in one transaction, and the snapshot pointer is replaced.
//
// Thread safety: every public method may be called concurrently.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <list>
#include <memory>
#include <mutex>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <thread>
#include <unordered_map>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "absl/status/statusor.h"
#include "fair_shared_mutex.h"
#include "odu/core/recognizer.h"
#include "odu/storage/store.h"

namespace odu::server {

struct LibraryOptions {
  // Parameters of the first model (Retrain fields left 0 keep the current model's values).
  core::ModelOptions model;
  core::RecognizerOptions recognizer;
  int calibration_queries = 200;  // warped stored images the confidence model is fitted on
  uint64_t calibration_seed = 7;
  size_t feature_cache_views = 256;  // views whose keypoints/descriptors stay cached (~200 KB each)
  int retrain_threads = 2;
  // Threads indexing the views at start-up and at the end of a retrain's index pass.
  int load_threads = 2;
  absl::Status Validate() const;
};

struct RecognizeParams {
  int top_n = 10;  // 1..100
  bool clusters = true;
  bool verify = true;
  std::vector<std::string> scope;  // labels; empty = all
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

struct RetrainParams {
  int branching = 0;  // 0 = keep
  int levels = 0;
  uint64_t seed = 0;
  // Applied on top of the current feature options.
  std::function<void(core::FeatureOptions&)> features;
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

struct RetrainStatus {
  std::string phase;  // features, tree, index, calibration, swap, done, failed, cancelled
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
  // Unsubscribe. Listeners are called from the retrain thread, without locks held by the job.
  uint64_t Subscribe(Listener listener);
  void Unsubscribe(uint64_t handle);
  void Cancel() { cancel_ = true; }
  bool cancel_requested() const { return cancel_; }
  int64_t id() const { return id_; }

 private:
  friend class Library;
  explicit RetrainJob(int64_t id) : id_(id) {}
  void Update(const RetrainStatus& s);
  const int64_t id_;
  std::atomic<bool> cancel_{false};
  mutable std::mutex mu_;  // guards status_, listeners_, next_handle_
  RetrainStatus status_;
  std::unordered_map<uint64_t, Listener> listeners_;
  uint64_t next_handle_ = 1;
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
  // Loads the active model and every view's words (quantizing views that lack words under
  // it, e.g. added before the first model). `log` receives start-up messages.
  static absl::StatusOr<std::unique_ptr<Library>> Open(
      std::unique_ptr<storage::Store> store, const LibraryOptions& options,
      const std::function<void(const std::string&)>& log = nullptr);
  ~Library();  // cancels and joins a running retrain

  // `cancelled` is polled between stages; CANCELLED when it returns true.
  absl::StatusOr<RecognizeResult> Recognize(const cv::Mat& image, const RecognizeParams& params,
                                            const std::function<bool()>& cancelled) const;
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

 private:
  struct Snapshot;
  class FeatureCache;
  Library(std::unique_ptr<storage::Store> store, const LibraryOptions& options);
  std::shared_ptr<Snapshot> current() const;
  absl::StatusOr<std::shared_ptr<Snapshot>> LoadSnapshot(
      const storage::ModelRecord& record, const std::function<void(const std::string&)>& log);
  void RunRetrain(std::shared_ptr<RetrainJob> job, core::ModelOptions options);
  // `*replaced` gets the snapshot the swap replaced (null when there was none).
  absl::StatusOr<ModelInfo> Retrain(RetrainJob& job, const core::ModelOptions& options,
                                    std::shared_ptr<Snapshot>* replaced);
  // Deletes the stored words of the models older than `version` once `old` is no longer used
  // by any recognition (they read its views' words from the database), waiting for that at
  // most kRetireWaitSeconds; words left then go at the next retrain or start-up.
  void RetireOldWords(std::shared_ptr<Snapshot> old, int64_t version);
  absl::StatusOr<core::Features> ExtractMasked(const cv::Mat& image, const cv::Mat& mask,
                                               const core::FeatureOptions& options) const;
  // Quantizes and indexes into `model` each of `ids` (views without words under it): features
  // from the store, or extracted from the stored image under `options` (and stored) when the
  // store has none. Untextured views are skipped. Returns the words made, for the caller to
  // store (LoadSnapshot's repair, Retrain's catch-up at the swap).
  absl::StatusOr<std::vector<storage::Store::ViewWords>> IndexViewsWithoutWords(
      const std::vector<uint64_t>& ids, const core::FeatureOptions& options, core::Model& model);
  absl::StatusOr<core::Features> FeaturesFromImage(uint64_t view_id,
                                                   const core::FeatureOptions& options);
  core::FeatureLoader LoaderFor(int64_t model_id, uint64_t feature_hash) const;

  const std::unique_ptr<storage::Store> store_;
  const LibraryOptions options_;
  std::unique_ptr<FeatureCache> cache_;

  mutable std::mutex snapshot_mu_;  // guards snapshot_
  std::shared_ptr<Snapshot> snapshot_;

  // Serializes the library's writers (AddView, deletes, the retrain swap).
  std::mutex write_mu_;

  mutable std::mutex retrain_mu_;  // guards retrain_, retrain_thread_, next_job_id_
  std::shared_ptr<RetrainJob> retrain_;
  std::thread retrain_thread_;
  int64_t next_job_id_ = 1;
  std::atomic<bool> closing_{false};  // set by the destructor: RetireOldWords stops waiting
};

// Parameters of a model as stored in its manifest (models.parameters_json).
std::string ModelParametersJson(const core::ModelOptions& options, const ModelInfo& info);
absl::StatusOr<core::ModelOptions> ParseModelParameters(const std::string& json,
                                                        ModelInfo* info = nullptr);

}  // namespace odu::server
