// A Store that forwards every call to another and keeps score of its writes, for health: the
// storage counts as unable to write from a write that failed because the storage itself did
// (RESOURCE_EXHAUSTED: a full disk or out of memory; INTERNAL: an I/O error, a read-only or
// vanished file; DATA_LOSS: corruption) until the next write that succeeds (a call's, or
// ProbeWrite's, which odufinder-server calls every few seconds while the storage is unwell).
// Errors about the request (NOT_FOUND, INVALID_ARGUMENT, ...) and transient ones (UNAVAILABLE:
// a lock held too long) change nothing. Backend-neutral: it wraps SQLite or any other Store.
// Thread-safe as the inner store is.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <string>

#include "odu/core/mutex.h"
#include "odu/storage/store.h"

namespace odu::storage {

class WatchedStore final : public Store {
 public:
  explicit WatchedStore(std::unique_ptr<Store> inner) : inner_(std::move(inner)) {}

  // False from a storage fault on a write until a write succeeds.
  bool writable() const { return writable_.load(std::memory_order_acquire); }
  uint64_t write_faults() const { return write_faults_.load(std::memory_order_relaxed); }
  std::string last_fault() const;  // the last fault's message, "" when none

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
  absl::StatusOr<int64_t> LastChange() override { return inner_->LastChange(); }
  absl::StatusOr<std::vector<Change>> ChangesAfter(int64_t after_seq, int limit) override {
    return inner_->ChangesAfter(after_seq, limit);
  }
  absl::Status WaitForChange(int timeout_ms) override { return inner_->WaitForChange(timeout_ms); }
  absl::Status AcquireRetrainLease(const std::string& owner, int64_t ttl_ms,
                                   std::optional<RetrainLease>* lapsed) override {
    return inner_->AcquireRetrainLease(owner, ttl_ms, lapsed);
  }
  absl::Status RenewRetrainLease(const std::string& owner, int64_t ttl_ms) override {
    return inner_->RenewRetrainLease(owner, ttl_ms);
  }
  absl::Status ReleaseRetrainLease(const std::string& owner) override {
    return inner_->ReleaseRetrainLease(owner);
  }

 private:
  // Records the outcome of a write and returns it.
  absl::Status Note(absl::Status s);
  template <typename T>
  absl::StatusOr<T> Note(absl::StatusOr<T> s) {
    (void)Note(s.status());
    return s;
  }

  const std::unique_ptr<Store> inner_;
  std::atomic<bool> writable_{true};
  std::atomic<uint64_t> write_faults_{0};
  mutable core::Mutex fault_mu_;
  std::string last_fault_ ABSL_GUARDED_BY(fault_mu_);
};

}  // namespace odu::storage
