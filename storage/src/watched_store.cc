#include "odu/storage/watched_store.h"

namespace odu::storage {
namespace {

bool IsStorageFault(absl::StatusCode code) {
  return code == absl::StatusCode::kResourceExhausted || code == absl::StatusCode::kInternal ||
         code == absl::StatusCode::kDataLoss;
}

}  // namespace

std::string WatchedStore::last_fault() const {
  core::MutexLock lock(&fault_mu_);
  return last_fault_;
}

absl::Status WatchedStore::Note(absl::Status s) {
  if (s.ok()) {
    writable_.store(true, std::memory_order_release);
  } else if (IsStorageFault(s.code())) {
    write_faults_.fetch_add(1, std::memory_order_relaxed);
    {
      core::MutexLock lock(&fault_mu_);
      last_fault_ = std::string(s.message());
    }
    writable_.store(false, std::memory_order_release);
  }
  return s;
}

absl::StatusOr<AddViewResult> WatchedStore::AddView(const NewView& view) {
  return Note(inner_->AddView(view));
}

absl::StatusOr<bool> WatchedStore::DeleteView(uint64_t view_id) {
  return Note(inner_->DeleteView(view_id));
}

absl::StatusOr<std::vector<uint64_t>> WatchedStore::DeleteObject(const std::string& label) {
  return Note(inner_->DeleteObject(label));
}

absl::StatusOr<std::vector<ObjectRecord>> WatchedStore::ListObjects() {
  return inner_->ListObjects();
}

absl::StatusOr<ObjectRecord> WatchedStore::GetObject(const std::string& label) {
  return inner_->GetObject(label);
}

absl::StatusOr<std::vector<ViewRecord>> WatchedStore::ListViews(uint64_t object_id) {
  return inner_->ListViews(object_id);
}

absl::StatusOr<ViewRecord> WatchedStore::GetView(uint64_t view_id) {
  return inner_->GetView(view_id);
}

absl::StatusOr<std::optional<ViewRecord>> WatchedStore::FindRequest(const std::string& request_id) {
  return inner_->FindRequest(request_id);
}

absl::StatusOr<uint64_t> WatchedStore::CountViews() { return inner_->CountViews(); }

absl::StatusOr<uint64_t> WatchedStore::CountObjects() { return inner_->CountObjects(); }

absl::StatusOr<std::string> WatchedStore::LoadImage(uint64_t view_id) {
  return inner_->LoadImage(view_id);
}

absl::StatusOr<core::Features> WatchedStore::LoadFeatures(uint64_t view_id, uint64_t feature_hash) {
  return inner_->LoadFeatures(view_id, feature_hash);
}

absl::Status WatchedStore::PutFeatures(uint64_t view_id, uint64_t feature_hash,
                                       const core::Features& features) {
  return Note(inner_->PutFeatures(view_id, feature_hash, features));
}

absl::Status WatchedStore::ForEachFeatures(
    uint64_t feature_hash,
    const std::function<absl::Status(const ViewRecord&, core::Features&&)>& fn) {
  return inner_->ForEachFeatures(feature_hash, fn);
}

absl::StatusOr<std::vector<uint64_t>> WatchedStore::ViewsWithoutFeatures(uint64_t feature_hash) {
  return inner_->ViewsWithoutFeatures(feature_hash);
}

absl::StatusOr<int64_t> WatchedStore::CreateModel(const ModelRecord& model) {
  return Note(inner_->CreateModel(model));
}

absl::Status WatchedStore::PutWords(int64_t model_id, const std::vector<ViewWords>& words) {
  return Note(inner_->PutWords(model_id, words));
}

absl::Status WatchedStore::ActivateModel(int64_t model_id, const std::vector<ViewWords>& catch_up) {
  return Note(inner_->ActivateModel(model_id, catch_up));
}

absl::Status WatchedStore::DeleteWordsBefore(int64_t model_id) {
  return Note(inner_->DeleteWordsBefore(model_id));
}

absl::Status WatchedStore::DeleteModelWords(int64_t model_id) {
  return Note(inner_->DeleteModelWords(model_id));
}

absl::Status WatchedStore::DeleteModel(int64_t model_id) {
  return Note(inner_->DeleteModel(model_id));
}

absl::StatusOr<int> WatchedStore::PruneModels(int keep_retired, bool never_activated) {
  return Note(inner_->PruneModels(keep_retired, never_activated));
}

absl::Status WatchedStore::SetCalibration(int64_t model_id, const std::string& calibration) {
  return Note(inner_->SetCalibration(model_id, calibration));
}

absl::StatusOr<std::optional<ModelRecord>> WatchedStore::LoadActiveModel() {
  return inner_->LoadActiveModel();
}

absl::Status WatchedStore::ForEachWords(
    int64_t model_id,
    const std::function<absl::Status(const ViewRecord&, std::vector<uint32_t>&&)>& fn) {
  return inner_->ForEachWords(model_id, fn);
}

absl::StatusOr<std::vector<uint64_t>> WatchedStore::ViewsWithoutWords(int64_t model_id) {
  return inner_->ViewsWithoutWords(model_id);
}

absl::StatusOr<std::vector<uint32_t>> WatchedStore::LoadWords(int64_t model_id, uint64_t view_id) {
  return inner_->LoadWords(model_id, view_id);
}

absl::Status WatchedStore::Backup(const std::string& path) { return inner_->Backup(path); }

absl::Status WatchedStore::Checkpoint() { return inner_->Checkpoint(); }

absl::Status WatchedStore::ProbeWrite() { return Note(inner_->ProbeWrite()); }

absl::StatusOr<std::string> WatchedStore::IntegrityCheck() { return inner_->IntegrityCheck(); }

}  // namespace odu::storage
