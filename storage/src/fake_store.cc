#include "odu/storage/fake_store.h"

#include <algorithm>
#include <chrono>
#include <optional>
#include <utility>
#include <vector>

#include "absl/strings/str_cat.h"
#include "odu/storage/sha256.h"

namespace odu::storage {
namespace {

struct StoredView {
  ViewRecord record;
  std::string image;
  std::map<uint64_t, core::Features> features;  // by feature hash
};

int64_t NowMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

core::Features Copy(const core::Features& f) {
  core::Features c = f;
  c.descriptors = f.descriptors.clone();  // cv::Mat copies share pixels
  return c;
}

absl::Status CheckFeatures(const core::Features& f, absl::string_view op) {
  const cv::Mat& d = f.descriptors;
  if (f.keypoints.empty() && d.empty()) return absl::OkStatus();
  if (d.type() != CV_8UC1 || d.cols != core::kDescriptorSize ||
      d.rows != static_cast<int>(f.keypoints.size())) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": descriptors are ", d.rows, "x", d.cols,
                                                   " type ", d.type(), " for ", f.size(),
                                                   " keypoints; want keypoints x 128 CV_8UC1"));
  }
  return absl::OkStatus();
}

}  // namespace

struct FakeStore::State {
  core::Mutex mu;
  std::map<uint64_t, StoredView> views ABSL_GUARDED_BY(mu);         // by id
  std::map<std::string, ObjectRecord> objects ABSL_GUARDED_BY(mu);  // by label
  std::map<std::string, uint64_t> requests ABSL_GUARDED_BY(mu);     // request id -> view id
  std::map<int64_t, ModelRecord> models ABSL_GUARDED_BY(mu);
  // (model id, view id) -> words
  std::map<std::pair<int64_t, uint64_t>, std::vector<uint32_t>> words ABSL_GUARDED_BY(mu);
  uint64_t last_view ABSL_GUARDED_BY(mu) = 0;
  uint64_t last_object ABSL_GUARDED_BY(mu) = 0;
  int64_t last_model ABSL_GUARDED_BY(mu) = 0;

  void EraseView(uint64_t id) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
    auto it = views.find(id);
    if (it == views.end()) return;
    requests.erase(it->second.record.request_id);
    for (auto w = words.begin(); w != words.end();) {
      w = w->first.second == id ? words.erase(w) : std::next(w);
    }
    views.erase(it);
  }
  void EraseModel(int64_t id) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
    for (auto w = words.begin(); w != words.end();) {
      w = w->first.first == id ? words.erase(w) : std::next(w);
    }
    models.erase(id);
  }
  ObjectRecord* ObjectById(uint64_t id) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
    for (auto& [label, o] : objects) {
      if (o.id == id) return &o;
    }
    return nullptr;
  }
  absl::Status RequireModel(int64_t id, absl::string_view op) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
    if (!models.contains(id)) return absl::NotFoundError(absl::StrCat(op, ": no model ", id));
    return absl::OkStatus();
  }
  // NOT_FOUND for an unknown model, FAILED_PRECONDITION for the active one (as SQLite's).
  absl::Status RequireInactiveModel(int64_t id, absl::string_view op)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
    if (absl::Status found = RequireModel(id, op); !found.ok()) return found;
    if (models.at(id).active) {
      return absl::FailedPreconditionError(
          absl::StrCat(op, ": model ", id, " is the active model; it stays"));
    }
    return absl::OkStatus();
  }
  // All or nothing, as one transaction.
  absl::Status InsertWords(int64_t model_id, const std::vector<ViewWords>& rows,
                           absl::string_view op) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
    for (const ViewWords& w : rows) {
      if (!views.contains(w.view_id)) {
        return absl::NotFoundError(absl::StrCat(op, ": no view ", w.view_id));
      }
    }
    for (const ViewWords& w : rows) words[{model_id, w.view_id}] = w.words;
    return absl::OkStatus();
  }
};

FakeStore::FakeStore() : state_(std::make_shared<State>()) {}
FakeStore::FakeStore(std::shared_ptr<State> state) : state_(std::move(state)) {}
FakeStore::~FakeStore() = default;

void FakeStore::SetHook(Hook hook) {
  core::MutexLock l(&hook_mu_);
  hook_ = std::move(hook);
}

absl::Status FakeStore::Enter(absl::string_view method) {
  Hook hook;
  {
    core::MutexLock l(&hook_mu_);
    hook = hook_;
  }
  return hook ? hook(method) : absl::OkStatus();
}

size_t FakeStore::WordRowsOf(int64_t model_id) const {
  core::MutexLock l(&state_->mu);
  size_t n = 0;
  for (const auto& [key, w] : state_->words) n += key.first == model_id ? 1 : 0;
  return n;
}

int64_t FakeStore::LastModelId() const {
  core::MutexLock l(&state_->mu);
  return state_->last_model;
}

size_t FakeStore::NumModels() const {
  core::MutexLock l(&state_->mu);
  return state_->models.size();
}

absl::StatusOr<AddViewResult> FakeStore::AddView(const NewView& view) {
  static constexpr absl::string_view kOp = "AddView";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  if (view.label.empty()) return absl::InvalidArgumentError("AddView: empty label");
  if (view.request_id.empty()) return absl::InvalidArgumentError("AddView: empty request_id");
  State& s = *state_;
  core::MutexLock l(&s.mu);
  if (auto r = s.requests.find(view.request_id); r != s.requests.end()) {
    return AddViewResult{s.views.at(r->second).record, true};
  }
  if (absl::Status valid = CheckFeatures(view.features, kOp); !valid.ok()) return valid;
  if (view.model_id == 0 && !view.words.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat("AddView: ", view.words.size(), " words but no model_id"));
  }
  if (view.model_id != 0) {
    if (view.words.size() != view.features.keypoints.size()) {
      return absl::InvalidArgumentError(absl::StrCat("AddView: ", view.words.size(), " words for ",
                                                     view.features.size(), " keypoints"));
    }
    if (absl::Status found = s.RequireModel(view.model_id, kOp); !found.ok()) return found;
  }
  const int64_t created_at = view.created_at_ms != 0 ? view.created_at_ms : NowMs();
  auto [o, inserted] = s.objects.try_emplace(view.label);
  if (inserted) {
    o->second.id = ++s.last_object;
    o->second.label = view.label;
    o->second.created_at_ms = created_at;
  }
  ++o->second.num_views;
  StoredView v;
  v.record.id = ++s.last_view;
  v.record.object_id = o->second.id;
  v.record.label = view.label;
  v.record.request_id = view.request_id;
  v.record.source = view.source;
  v.record.robot_id = view.robot_id;
  v.record.image_width = view.features.image_width;
  v.record.image_height = view.features.image_height;
  v.record.num_keypoints = static_cast<int>(view.features.size());
  v.record.created_at_ms = created_at;
  v.image = view.image;
  v.features[view.feature_hash] = Copy(view.features);
  const ViewRecord record = v.record;
  s.views.emplace(record.id, std::move(v));
  s.requests[view.request_id] = record.id;
  if (view.model_id != 0) s.words[{view.model_id, record.id}] = view.words;
  return AddViewResult{record, false};
}

absl::StatusOr<bool> FakeStore::DeleteView(uint64_t view_id) {
  if (absl::Status h = Enter("DeleteView"); !h.ok()) return h;
  State& s = *state_;
  core::MutexLock l(&s.mu);
  auto it = s.views.find(view_id);
  if (it == s.views.end())
    return absl::NotFoundError(absl::StrCat("DeleteView: no view ", view_id));
  const std::string label = it->second.record.label;
  s.EraseView(view_id);
  ObjectRecord& o = s.objects.at(label);
  if (--o.num_views == 0) {
    s.objects.erase(label);
    return true;
  }
  return false;
}

absl::StatusOr<std::vector<uint64_t>> FakeStore::DeleteObject(const std::string& label) {
  if (absl::Status h = Enter("DeleteObject"); !h.ok()) return h;
  State& s = *state_;
  core::MutexLock l(&s.mu);
  auto o = s.objects.find(label);
  if (o == s.objects.end()) {
    return absl::NotFoundError(absl::StrCat("DeleteObject: no object \"", label, "\""));
  }
  std::vector<uint64_t> ids;
  for (const auto& [id, v] : s.views) {
    if (v.record.object_id == o->second.id) ids.push_back(id);
  }
  for (uint64_t id : ids) s.EraseView(id);
  s.objects.erase(o);
  return ids;
}

absl::StatusOr<std::vector<ObjectRecord>> FakeStore::ListObjects() {
  if (absl::Status h = Enter("ListObjects"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  std::vector<ObjectRecord> out;
  for (const auto& [label, o] : state_->objects) out.push_back(o);
  return out;
}

absl::StatusOr<ObjectRecord> FakeStore::GetObject(const std::string& label) {
  if (absl::Status h = Enter("GetObject"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  auto o = state_->objects.find(label);
  if (o == state_->objects.end()) {
    return absl::NotFoundError(absl::StrCat("GetObject: no object \"", label, "\""));
  }
  return o->second;
}

absl::StatusOr<std::vector<ViewRecord>> FakeStore::ListViews(uint64_t object_id) {
  if (absl::Status h = Enter("ListViews"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  std::vector<ViewRecord> out;
  for (const auto& [id, v] : state_->views) {
    if (v.record.object_id == object_id) out.push_back(v.record);
  }
  return out;
}

absl::StatusOr<ViewRecord> FakeStore::GetView(uint64_t view_id) {
  if (absl::Status h = Enter("GetView"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  auto it = state_->views.find(view_id);
  if (it == state_->views.end())
    return absl::NotFoundError(absl::StrCat("GetView: no view ", view_id));
  return it->second.record;
}

absl::StatusOr<std::optional<ViewRecord>> FakeStore::FindRequest(const std::string& request_id) {
  if (absl::Status h = Enter("FindRequest"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  auto r = state_->requests.find(request_id);
  if (r == state_->requests.end()) return std::optional<ViewRecord>();
  return std::optional<ViewRecord>(state_->views.at(r->second).record);
}

absl::StatusOr<uint64_t> FakeStore::CountViews() {
  if (absl::Status h = Enter("CountViews"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  return state_->views.size();
}

absl::StatusOr<uint64_t> FakeStore::CountObjects() {
  if (absl::Status h = Enter("CountObjects"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  return state_->objects.size();
}

absl::StatusOr<std::string> FakeStore::LoadImage(uint64_t view_id) {
  if (absl::Status h = Enter("LoadImage"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  auto it = state_->views.find(view_id);
  if (it == state_->views.end())
    return absl::NotFoundError(absl::StrCat("LoadImage: no view ", view_id));
  return it->second.image;
}

absl::StatusOr<core::Features> FakeStore::LoadFeatures(uint64_t view_id, uint64_t feature_hash) {
  if (absl::Status h = Enter("LoadFeatures"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  auto it = state_->views.find(view_id);
  if (it == state_->views.end()) {
    return absl::NotFoundError(absl::StrCat("LoadFeatures: no view ", view_id));
  }
  auto f = it->second.features.find(feature_hash);
  if (f == it->second.features.end()) {
    return absl::NotFoundError(
        absl::StrCat("LoadFeatures: view ", view_id, " has no features under ", feature_hash));
  }
  return Copy(f->second);
}

absl::Status FakeStore::PutFeatures(uint64_t view_id, uint64_t feature_hash,
                                    const core::Features& features) {
  static constexpr absl::string_view kOp = "PutFeatures";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  if (absl::Status valid = CheckFeatures(features, kOp); !valid.ok()) return valid;
  core::MutexLock l(&state_->mu);
  auto it = state_->views.find(view_id);
  if (it == state_->views.end())
    return absl::NotFoundError(absl::StrCat(kOp, ": no view ", view_id));
  it->second.features[feature_hash] = Copy(features);
  return absl::OkStatus();
}

absl::Status FakeStore::ForEachFeatures(
    uint64_t feature_hash,
    const std::function<absl::Status(const ViewRecord&, core::Features&&)>& fn) {
  if (absl::Status h = Enter("ForEachFeatures"); !h.ok()) return h;
  std::vector<std::pair<ViewRecord, core::Features>> rows;
  {
    core::MutexLock l(&state_->mu);
    for (const auto& [id, v] : state_->views) {
      auto f = v.features.find(feature_hash);
      if (f != v.features.end()) rows.emplace_back(v.record, Copy(f->second));
    }
  }
  for (auto& [record, features] : rows) {
    if (absl::Status s = fn(record, std::move(features)); !s.ok()) return s;
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<uint64_t>> FakeStore::ViewsWithoutFeatures(uint64_t feature_hash) {
  if (absl::Status h = Enter("ViewsWithoutFeatures"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  std::vector<uint64_t> ids;
  for (const auto& [id, v] : state_->views) {
    if (!v.features.contains(feature_hash)) ids.push_back(id);
  }
  return ids;
}

absl::StatusOr<int64_t> FakeStore::CreateModel(const ModelRecord& model) {
  if (absl::Status h = Enter("CreateModel"); !h.ok()) return h;
  if (model.tree.empty()) return absl::InvalidArgumentError("CreateModel: empty tree");
  if (model.sha256 != Sha256Hex(model.tree)) {
    return absl::InvalidArgumentError(
        absl::StrCat("CreateModel: sha256 ", model.sha256, " is not the tree's digest"));
  }
  core::MutexLock l(&state_->mu);
  ModelRecord m = model;
  m.id = ++state_->last_model;
  m.active = false;
  if (m.created_at_ms == 0) m.created_at_ms = NowMs();
  state_->models[m.id] = m;
  return m.id;
}

absl::Status FakeStore::PutWords(int64_t model_id, const std::vector<ViewWords>& words) {
  static constexpr absl::string_view kOp = "PutWords";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  if (absl::Status found = state_->RequireModel(model_id, kOp); !found.ok()) return found;
  return state_->InsertWords(model_id, words, kOp);
}

absl::Status FakeStore::ActivateModel(int64_t model_id, const std::vector<ViewWords>& catch_up) {
  static constexpr absl::string_view kOp = "ActivateModel";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  if (absl::Status found = state_->RequireModel(model_id, kOp); !found.ok()) return found;
  if (absl::Status put = state_->InsertWords(model_id, catch_up, kOp); !put.ok()) return put;
  for (auto& [id, m] : state_->models) m.active = id == model_id;
  return absl::OkStatus();
}

absl::Status FakeStore::DeleteWordsBefore(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteWordsBefore";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  if (absl::Status found = state_->RequireModel(model_id, kOp); !found.ok()) return found;
  auto& words = state_->words;
  for (auto w = words.begin(); w != words.end();) {
    w = w->first.first < model_id ? words.erase(w) : std::next(w);
  }
  return absl::OkStatus();
}

absl::Status FakeStore::DeleteModelWords(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteModelWords";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  if (absl::Status s = state_->RequireInactiveModel(model_id, kOp); !s.ok()) return s;
  auto& words = state_->words;
  for (auto w = words.begin(); w != words.end();) {
    w = w->first.first == model_id ? words.erase(w) : std::next(w);
  }
  return absl::OkStatus();
}

absl::Status FakeStore::ProbeWrite() { return Enter("ProbeWrite"); }

absl::Status FakeStore::DeleteModel(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteModel";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  if (absl::Status s = state_->RequireInactiveModel(model_id, kOp); !s.ok()) return s;
  state_->EraseModel(model_id);
  return absl::OkStatus();
}

absl::StatusOr<int> FakeStore::PruneModels(int keep_retired, bool never_activated) {
  static constexpr absl::string_view kOp = "PruneModels";
  if (keep_retired < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(kOp, ": keep_retired is ", keep_retired, ", must be >= 0"));
  }
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  std::optional<int64_t> active;
  for (const auto& [id, m] : state_->models) {
    if (m.active) active = id;
  }
  std::vector<int64_t> doomed;
  int kept = 0;
  for (auto it = state_->models.rbegin(); it != state_->models.rend(); ++it) {
    const int64_t id = it->first;
    if (it->second.active) continue;
    if (!active || id > *active) {
      if (never_activated) doomed.push_back(id);
    } else if (kept < keep_retired) {
      ++kept;
    } else {
      doomed.push_back(id);
    }
  }
  for (int64_t id : doomed) state_->EraseModel(id);
  return static_cast<int>(doomed.size());
}

absl::Status FakeStore::SetCalibration(int64_t model_id, const std::string& calibration) {
  static constexpr absl::string_view kOp = "SetCalibration";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  if (absl::Status found = state_->RequireModel(model_id, kOp); !found.ok()) return found;
  state_->models.at(model_id).calibration = calibration;
  return absl::OkStatus();
}

absl::StatusOr<std::optional<ModelRecord>> FakeStore::LoadActiveModel() {
  if (absl::Status h = Enter("LoadActiveModel"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  for (const auto& [id, m] : state_->models) {
    if (m.active) return std::optional<ModelRecord>(m);
  }
  return std::optional<ModelRecord>();
}

absl::Status FakeStore::ForEachWords(
    int64_t model_id,
    const std::function<absl::Status(const ViewRecord&, std::vector<uint32_t>&&)>& fn) {
  static constexpr absl::string_view kOp = "ForEachWords";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  std::vector<std::pair<ViewRecord, std::vector<uint32_t>>> rows;
  {
    core::MutexLock l(&state_->mu);
    if (absl::Status found = state_->RequireModel(model_id, kOp); !found.ok()) return found;
    for (const auto& [key, w] : state_->words) {
      if (key.first == model_id) rows.emplace_back(state_->views.at(key.second).record, w);
    }
  }
  for (auto& [record, words] : rows) {
    if (absl::Status s = fn(record, std::move(words)); !s.ok()) return s;
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<uint64_t>> FakeStore::ViewsWithoutWords(int64_t model_id) {
  static constexpr absl::string_view kOp = "ViewsWithoutWords";
  if (absl::Status h = Enter(kOp); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  if (absl::Status found = state_->RequireModel(model_id, kOp); !found.ok()) return found;
  std::vector<uint64_t> ids;
  for (const auto& [id, v] : state_->views) {
    if (!state_->words.contains({model_id, id})) ids.push_back(id);
  }
  return ids;
}

absl::StatusOr<std::vector<uint32_t>> FakeStore::LoadWords(int64_t model_id, uint64_t view_id) {
  if (absl::Status h = Enter("LoadWords"); !h.ok()) return h;
  core::MutexLock l(&state_->mu);
  auto w = state_->words.find({model_id, view_id});
  if (w == state_->words.end()) {
    return absl::NotFoundError(
        absl::StrCat("LoadWords: view ", view_id, " has no words under model ", model_id));
  }
  return w->second;
}

absl::Status FakeStore::Backup(const std::string& path) {
  if (absl::Status h = Enter("Backup"); !h.ok()) return h;
  return absl::UnimplementedError(
      absl::StrCat("Backup to ", path, ": the in-memory FakeStore has no file to copy"));
}

absl::Status FakeStore::Checkpoint() { return Enter("Checkpoint"); }

absl::StatusOr<std::string> FakeStore::IntegrityCheck() {
  if (absl::Status h = Enter("IntegrityCheck"); !h.ok()) return h;
  return std::string("ok");
}

}  // namespace odu::storage
