// Persistence of the model library: objects, views (the image, its features per feature-option
// hash, its visual words per model), and trained models (tree blob + manifest).
//
// The server talks to this interface only, so that a second backend (PostgreSQL, for fleets
// that outgrow one machine) can follow without touching it. SQLite is the default
// (sqlite_store.h).
//
// Durability: every mutating call is one transaction; when it returns OK the change is on disk
// (SQLite: WAL with synchronous=FULL) and survives a crash or power loss.
// Thread safety: every method may be called from any thread; implementations serialize writes
// internally and let reads run alongside them. The ForEach callbacks run on the calling thread
// and may call the store again (reads and writes); a walk sees the snapshot it started on.
//
// Ids (objects, views, models) are never reused, even after a delete.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "odu/core/features.h"

namespace odu::storage {

struct ObjectRecord {
  uint64_t id = 0;
  std::string label;
  uint64_t num_views = 0;
  int64_t created_at_ms = 0;  // Unix epoch milliseconds
};

struct ViewRecord {
  uint64_t id = 0;
  uint64_t object_id = 0;
  std::string label;
  std::string request_id;
  std::string source;
  std::string robot_id;
  int image_width = 0;
  int image_height = 0;
  int num_keypoints = 0;
  int64_t created_at_ms = 0;
};

// A view to store. `features` were extracted with options of hash `feature_hash`; `words`
// (one per keypoint) are its quantization under model `model_id` (0: no model yet, no words).
struct NewView {
  std::string label;
  std::string request_id;
  std::string source;
  std::string robot_id;
  std::string image;  // the encoded image as received (kept for retraining with new options)
  uint64_t feature_hash = 0;
  core::Features features;
  int64_t model_id = 0;
  std::vector<uint32_t> words;
  int64_t created_at_ms = 0;  // 0: the time of AddView (the new object's too)
};

struct AddViewResult {
  ViewRecord view;
  bool duplicate = false;  // request_id was stored before; `view` is the original, nothing added
};

// A trained model: the serialized vocabulary tree and its manifest.
struct ModelRecord {
  int64_t id = 0;               // the model version, increasing
  std::string tree;             // VocabularyTree::Serialize bytes
  std::string calibration;      // serialized confidence model (may be empty)
  std::string parameters_json;  // K, L, seed, feature options, statistics
  uint64_t feature_hash = 0;
  std::string sha256;         // hex SHA-256 of `tree` (Sha256Hex in sha256.h)
  int64_t created_at_ms = 0;  // 0: the time of CreateModel
  bool active = false;
};

// A change that other servers on the same database apply to their in-memory model (replicas,
// postgres_store.h). Sequence numbers increase in commit order (they may skip values).
struct Change {
  enum class Kind { kViewAdded, kViewDeleted, kModelActivated };
  int64_t seq = 0;
  Kind kind = Kind::kViewAdded;
  uint64_t view_id = 0;  // kViewAdded, kViewDeleted
  int64_t model_id = 0;  // kModelActivated; kViewAdded: the model its words are under (0: none)
};

// Who holds the fleet-wide retrain lease (Store::AcquireRetrainLease).
struct RetrainLease {
  std::string owner;          // e.g. "host-a:50051 retrain 3"
  int64_t started_at_ms = 0;  // the database's clock, Unix epoch milliseconds
  int64_t expires_at_ms = 0;
};

class Store {
 public:
  virtual ~Store() = default;

  // Adds a view; creates the object when the label is new. An existing request_id returns the
  // stored view with duplicate = true and changes nothing (whatever the other fields say).
  // INVALID_ARGUMENT for an empty label or request_id, or words.size() != keypoints when
  // model_id != 0; NOT_FOUND for an unknown model_id. Also INVALID_ARGUMENT: descriptors that
  // are not keypoints x 128 CV_8UC1 (empty for no keypoints), words with model_id 0.
  virtual absl::StatusOr<AddViewResult> AddView(const NewView& view) = 0;
  // Deletes a view with its features and words; deletes its object too when it was the last
  // view (returns true then). NOT_FOUND for an unknown id.
  virtual absl::StatusOr<bool> DeleteView(uint64_t view_id) = 0;
  // Deletes an object and all its views; returns the ids of the deleted views.
  // NOT_FOUND for an unknown label.
  virtual absl::StatusOr<std::vector<uint64_t>> DeleteObject(const std::string& label) = 0;

  virtual absl::StatusOr<std::vector<ObjectRecord>> ListObjects() = 0;           // by label
  virtual absl::StatusOr<ObjectRecord> GetObject(const std::string& label) = 0;  // NOT_FOUND
  // By id; empty for an unknown object.
  virtual absl::StatusOr<std::vector<ViewRecord>> ListViews(uint64_t object_id) = 0;
  virtual absl::StatusOr<ViewRecord> GetView(uint64_t view_id) = 0;  // NOT_FOUND
  virtual absl::StatusOr<std::optional<ViewRecord>> FindRequest(const std::string& request_id) = 0;
  virtual absl::StatusOr<uint64_t> CountViews() = 0;
  virtual absl::StatusOr<uint64_t> CountObjects() = 0;

  // The stored encoded image of a view. NOT_FOUND for an unknown id.
  virtual absl::StatusOr<std::string> LoadImage(uint64_t view_id) = 0;
  // Keypoints and descriptors of a view under a feature-option hash (image size included).
  // NOT_FOUND when the view or its features under that hash are absent.
  virtual absl::StatusOr<core::Features> LoadFeatures(uint64_t view_id, uint64_t feature_hash) = 0;
  // Stores (replaces) a view's features under a hash (retraining with new feature options).
  // NOT_FOUND for an unknown view; INVALID_ARGUMENT for descriptors as in AddView.
  virtual absl::Status PutFeatures(uint64_t view_id, uint64_t feature_hash,
                                   const core::Features& features) = 0;
  // Calls `fn` for every view that has features under `feature_hash`, by view id, with the
  // view's record and features; stops at the first non-OK status from `fn` and returns it.
  virtual absl::Status ForEachFeatures(
      uint64_t feature_hash,
      const std::function<absl::Status(const ViewRecord&, core::Features&&)>& fn) = 0;
  // Ids of every view that has no features under `feature_hash`, ascending.
  virtual absl::StatusOr<std::vector<uint64_t>> ViewsWithoutFeatures(uint64_t feature_hash) = 0;

  // Stores a new, inactive model; fills nothing else. Returns its id (= version).
  // `id` and `active` are ignored (assigned: the next id, inactive). INVALID_ARGUMENT for an
  // empty tree or a sha256 that is not Sha256Hex(tree).
  virtual absl::StatusOr<int64_t> CreateModel(const ModelRecord& model) = 0;
  // Stores words of many views under a model, in one transaction (replacing existing rows).
  // NOT_FOUND for an unknown model or view, and then nothing is written.
  struct ViewWords {
    uint64_t view_id = 0;
    std::vector<uint32_t> words;
  };
  virtual absl::Status PutWords(int64_t model_id, const std::vector<ViewWords>& words) = 0;
  // Makes `model_id` the active model, in one transaction with `catch_up` words (views added
  // while it was trained). The older models' words stay: recognitions still running on the old
  // model read them; DeleteWordsBefore drops them once none is. Model rows (trees included)
  // stay, as history. NOT_FOUND for an unknown model or catch-up view.
  virtual absl::Status ActivateModel(int64_t model_id, const std::vector<ViewWords>& catch_up) = 0;
  // Deletes the words of every model older (smaller id) than `model_id`; a newer model still
  // being trained keeps its words. NOT_FOUND for an unknown model.
  virtual absl::Status DeleteWordsBefore(int64_t model_id) = 0;
  // Deletes every word stored under `model_id`: a model retired by a newer one once its last
  // recognition ended, or a retrain that failed. NOT_FOUND for an unknown model;
  // FAILED_PRECONDITION for the active model (its words are what the library is loaded from).
  virtual absl::Status DeleteModelWords(int64_t model_id) = 0;
  // Deletes a model that was never activated or is retired: its row (tree, calibration) and
  // every word stored under it. NOT_FOUND for an unknown model; FAILED_PRECONDITION for the
  // active model.
  virtual absl::Status DeleteModel(int64_t model_id) = 0;
  // Retention, while no retrain is running: deletes the rows and words of every inactive
  // model older than the active one except the `keep_retired` newest of them, and, when
  // `never_activated`, of every inactive model newer than the active one (or every model, with
  // none active): retrains that failed, were cancelled or were cut short by a crash. Returns
  // how many models were deleted. INVALID_ARGUMENT for a negative `keep_retired`.
  virtual absl::StatusOr<int> PruneModels(int keep_retired, bool never_activated) = 0;
  // Replaces a model's calibration blob. NOT_FOUND for an unknown model.
  virtual absl::Status SetCalibration(int64_t model_id, const std::string& calibration) = 0;
  // The active model, or nullopt for a library never trained. DATA_LOSS when the stored tree
  // does not match its sha256.
  virtual absl::StatusOr<std::optional<ModelRecord>> LoadActiveModel() = 0;
  // Calls `fn` for every view with words under `model_id`, by view id (start-up): the view's
  // record and its words. Views without words under it are reported by ViewsWithoutWords.
  // Both: NOT_FOUND for an unknown model.
  virtual absl::Status ForEachWords(
      int64_t model_id,
      const std::function<absl::Status(const ViewRecord&, std::vector<uint32_t>&&)>& fn) = 0;
  virtual absl::StatusOr<std::vector<uint64_t>> ViewsWithoutWords(int64_t model_id) = 0;
  // One view's words under `model_id` (verification reads them with the view's features; the
  // server does not keep them in memory). NOT_FOUND when the view has none under it.
  virtual absl::StatusOr<std::vector<uint32_t>> LoadWords(int64_t model_id, uint64_t view_id) = 0;

  // Writes a consistent copy of the whole database to `path` while serving (online backup).
  // An existing file at `path` is replaced only once the copy is complete. INVALID_ARGUMENT
  // when `path` is the database itself.
  virtual absl::Status Backup(const std::string& path) = 0;
  // Moves the write-ahead log into the database file (shutdown). UNAVAILABLE when readers kept
  // it from finishing within the busy timeout (harmless; retry later).
  virtual absl::Status Checkpoint() = 0;
  // A small write that changes nothing the library reads (health: can the storage write?).
  // The error a real write would get (RESOURCE_EXHAUSTED for a full disk, INTERNAL for an
  // I/O error or a read-only file).
  virtual absl::Status ProbeWrite() = 0;
  // The change log of a store that several servers share (PostgreSQL). A store one server
  // owns (SQLite, the fake) has none and answers UNIMPLEMENTED: the server then runs alone.
  // The newest change's seq (0 for none).
  virtual absl::StatusOr<int64_t> LastChange() {
    return absl::UnimplementedError("this store has no change log (one server owns it)");
  }
  // Changes with seq > `after_seq`, oldest first, at most `limit` (1..100000). OUT_OF_RANGE when
  // changes after `after_seq` were already trimmed from the log: the caller must reload.
  virtual absl::StatusOr<std::vector<Change>> ChangesAfter(int64_t after_seq, int limit) {
    (void)after_seq;
    (void)limit;
    return absl::UnimplementedError("this store has no change log (one server owns it)");
  }
  // Waits until a change may have been committed (by any server) or `timeout_ms` passed; only a
  // wake-up, never a promise: OK either way, and the caller reads ChangesAfter. An error when
  // the wait could not be set up (the caller then polls).
  virtual absl::Status WaitForChange(int timeout_ms) {
    (void)timeout_ms;
    return absl::UnimplementedError("this store has no change log (one server owns it)");
  }

  // The retrain lease of a shared store: at most one retrain runs fleet-wide. Takes it for
  // `owner` for `ttl_ms` (1..3600000, the database's clock); FAILED_PRECONDITION naming the
  // holder and since when, when another owner holds one that has not expired. `*lapsed` (when
  // not null) gets the previous holder when its lease had expired unreleased (a server that
  // died mid-retrain), else nullopt. A store one server owns has no lease to take: OK (the
  // server's own one-retrain check is the lease).
  virtual absl::Status AcquireRetrainLease(const std::string& owner, int64_t ttl_ms,
                                           std::optional<RetrainLease>* lapsed) {
    (void)owner;
    (void)ttl_ms;
    if (lapsed != nullptr) lapsed->reset();
    return absl::OkStatus();
  }
  // Extends `owner`'s lease to `ttl_ms` from now; FAILED_PRECONDITION when `owner` no longer
  // holds it (it lapsed and another took it).
  virtual absl::Status RenewRetrainLease(const std::string& owner, int64_t ttl_ms) {
    (void)owner;
    (void)ttl_ms;
    return absl::OkStatus();
  }
  // Ends `owner`'s lease (nothing when it holds none).
  virtual absl::Status ReleaseRetrainLease(const std::string& owner) {
    (void)owner;
    return absl::OkStatus();
  }

  // "ok" or the integrity problems found, one per line (SQLite: integrity_check, and
  // foreign_key_check, which integrity_check leaves out). Reads the whole file.
  virtual absl::StatusOr<std::string> IntegrityCheck() = 0;
};

}  // namespace odu::storage
