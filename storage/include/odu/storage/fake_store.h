// An in-memory Store for tests of what sits above the storage interface (the library module):
// the contract of store.h without files, with hooks to pause or fail any call.
//
// Two FakeStores made over one State see the same data, as two opens of one database file
// would: a test "restarts" a library by opening a new FakeStore over the old one's state.
// Durability is trivially that of the process. Backup is UNIMPLEMENTED (there is no file).
//
// Thread safety: as store.h says; one lock over the state, never held while calling a ForEach
// callback or a hook (a walk reads a copy of the rows it started on).
#pragma once

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <set>
#include <string>
#include <vector>

#include "absl/strings/string_view.h"
#include "odu/core/mutex.h"
#include "odu/storage/store.h"

namespace odu::storage {

class FakeStore final : public Store {
 public:
  // Called at the start of every Store call with the method's name ("AddView", "PutWords",
  // ...), on the caller's thread, before the call looks at the data. A non-OK status fails the
  // call with it and changes nothing; a hook may also block (a test pausing a retrain).
  using Hook = std::function<absl::Status(absl::string_view method)>;

  struct State;
  // A new, empty library.
  FakeStore();
  // Another handle on `state` (FakeStore::state() of an earlier one).
  explicit FakeStore(std::shared_ptr<State> state);
  ~FakeStore() override;

  std::shared_ptr<State> state() const { return state_; }
  // Replaces the hook (nullptr: none). Safe while other threads call the store.
  void SetHook(Hook hook);
  // Counts for tests: views with words under `model_id`; models stored.
  size_t WordRowsOf(int64_t model_id) const;
  size_t NumModels() const;
  int64_t LastModelId() const;  // the newest model ever created (0: none), deleted or not

  absl::StatusOr<AddViewResult> AddView(const NewView& view) override;
  absl::StatusOr<bool> DeleteView(uint64_t view_id) override;
  absl::StatusOr<std::vector<uint64_t>> DeleteObject(const std::string& label) override;
  absl::StatusOr<std::vector<ObjectRecord>> ListObjects() override;
  absl::StatusOr<ObjectRecord> GetObject(const std::string& label) override;
  absl::StatusOr<std::vector<ViewRecord>> ListViews(uint64_t object_id) override;
  absl::StatusOr<ViewRecord> GetView(uint64_t view_id) override;
  absl::StatusOr<std::optional<ViewRecord>> FindRequest(const std::string& request_id) override;
  absl::StatusOr<uint64_t> CountViews() override;
  absl::StatusOr<uint64_t> CountObjects() override;
  absl::StatusOr<std::string> LoadImage(uint64_t view_id) override;
  absl::StatusOr<core::Features> LoadFeatures(uint64_t view_id, uint64_t feature_hash) override;
  absl::Status PutFeatures(uint64_t view_id, uint64_t feature_hash,
                           const core::Features& features) override;
  absl::Status ForEachFeatures(
      uint64_t feature_hash,
      const std::function<absl::Status(const ViewRecord&, core::Features&&)>& fn) override;
  absl::StatusOr<std::vector<uint64_t>> ViewsWithoutFeatures(uint64_t feature_hash) override;
  absl::StatusOr<int64_t> CreateModel(const ModelRecord& model) override;
  absl::Status PutWords(int64_t model_id, const std::vector<ViewWords>& words) override;
  absl::Status ActivateModel(int64_t model_id, const std::vector<ViewWords>& catch_up) override;
  absl::Status DeleteWordsBefore(int64_t model_id) override;
  absl::Status DeleteModelWords(int64_t model_id) override;
  absl::Status DeleteModel(int64_t model_id) override;
  absl::StatusOr<int> PruneModels(int keep_retired, bool never_activated) override;
  absl::Status SetCalibration(int64_t model_id, const std::string& calibration) override;
  absl::StatusOr<std::optional<ModelRecord>> LoadActiveModel() override;
  absl::Status ForEachWords(
      int64_t model_id,
      const std::function<absl::Status(const ViewRecord&, std::vector<uint32_t>&&)>& fn) override;
  absl::StatusOr<std::vector<uint64_t>> ViewsWithoutWords(int64_t model_id) override;
  absl::StatusOr<std::vector<uint32_t>> LoadWords(int64_t model_id, uint64_t view_id) override;
  absl::Status Backup(const std::string& path) override;
  absl::Status Checkpoint() override;
  absl::Status ProbeWrite() override;
  absl::StatusOr<std::string> IntegrityCheck() override;

 private:
  absl::Status Enter(absl::string_view method);

  std::shared_ptr<State> state_;
  mutable core::Mutex hook_mu_;
  Hook hook_ ABSL_GUARDED_BY(hook_mu_);
};

}  // namespace odu::storage
