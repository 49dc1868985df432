// Replicas: applying the changes other servers made to the shared store (library.h, top).
#include <chrono>
#include <system_error>
#include <thread>
#include <utility>

#include "absl/strings/str_cat.h"
#include "library_internal.h"

namespace odu::library {

namespace {
// Changes read from the log per round trip.
constexpr int kChangesPerRead = 1000;
}  // namespace

absl::Status Library::StartFollowing() {
  if (!replicated_) return absl::OkStatus();
  try {
    follower_ = std::thread([this] { Follow(); });
  } catch (const std::system_error& e) {
    // Without it this server would serve its own writes only: the start-up fails instead.
    return absl::ResourceExhaustedError(
        absl::StrCat("cannot start the change follower's thread: ", e.what()));
  }
  return absl::OkStatus();
}

void Library::Follow() {
  std::string last_error;
  auto note = [&](const absl::Status& s) {
    // Each distinct trouble once (a database down for a minute is one line, not 120).
    const std::string text = s.ok() ? "" : s.ToString();
    if (text == last_error) return;
    if (log_) {
      log_(s.ok() ? std::string("change log: following again")
                  : absl::StrCat("change log: ", text, " (retrying)"));
    }
    last_error = text;
  };
  auto pause = [&] {
    const auto until =
        std::chrono::steady_clock::now() + std::chrono::milliseconds(options_.follow_poll_ms);
    while (!stop_following_ && std::chrono::steady_clock::now() < until) {
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
  };
  while (!stop_following_) {
    // A wake-up or the poll interval; when the wait itself cannot be set up (the database is
    // down), a plain sleep: the log is read either way.
    if (absl::Status w = store_->WaitForChange(options_.follow_poll_ms); !w.ok()) pause();
    if (stop_following_) break;
    absl::Status applied = ApplyChanges();
    note(applied);
    if (!applied.ok()) pause();
  }
}

absl::Status Library::ApplyChanges() {
  while (!stop_following_) {
    const int64_t after = applied_seq_.load(std::memory_order_acquire);
    absl::StatusOr<std::vector<storage::Change>> changes =
        store_->ChangesAfter(after, kChangesPerRead);
    if (absl::IsOutOfRange(changes.status())) return Reload(/*force=*/true);
    if (!changes.ok()) return changes.status();
    for (const storage::Change& c : *changes) {
      absl::Status s;
      switch (c.kind) {
        case storage::Change::Kind::kViewAdded:
          s = ApplyViewAdded(c.view_id);
          break;
        case storage::Change::Kind::kViewDeleted:
          s = ApplyViewDeleted(c.view_id);
          break;
        case storage::Change::Kind::kModelActivated: {
          std::shared_ptr<Snapshot> snap;
          {
            // A swap on this server holds the writers' lock until its snapshot is in place.
            core::MutexLock write(&write_mu_);
            snap = current();
          }
          if (!snap || snap->version != c.model_id) s = Reload(/*force=*/false);
          break;
        }
      }
      // Not past a change that failed: it is tried again at the next pass.
      if (!s.ok()) return Annotate(s, absl::StrCat("change ", c.seq));
      applied_seq_.store(c.seq, std::memory_order_release);
    }
    if (changes->size() < static_cast<size_t>(kChangesPerRead)) return absl::OkStatus();
  }
  return absl::OkStatus();
}

absl::Status Library::ApplyViewAdded(uint64_t view_id) {
  core::MutexLock write(&write_mu_);
  std::shared_ptr<Snapshot> snap = current();
  if (!snap) return absl::OkStatus();  // no model yet: views live in the store only
  {
    core::ReaderLock lock(&snap->mu);
    if (snap->model->views().count(view_id) != 0) return absl::OkStatus();  // ours, or loaded
  }
  absl::StatusOr<storage::ViewRecord> v = store_->GetView(view_id);
  if (absl::IsNotFound(v.status())) return absl::OkStatus();  // deleted since
  if (!v.ok()) return v.status();
  absl::StatusOr<std::vector<uint32_t>> words = store_->LoadWords(snap->version, view_id);
  if (absl::IsNotFound(words.status())) {
    // Stored by a server on another model (before or after its swap): quantized here, and
    // stored, so that verification reads them as for any view.
    absl::StatusOr<core::Features> f = StoredFeatures(view_id, snap->options.features);
    if (absl::IsNotFound(f.status())) return absl::OkStatus();  // deleted since
    if (!f.ok()) return f.status();
    if (f->size() == 0) return absl::OkStatus();  // an untextured view adds nothing
    words = snap->tree->QuantizeAll(f->descriptors);
    absl::Status put = store_->PutWords(snap->version, {{view_id, *words}});
    if (absl::IsNotFound(put)) return absl::OkStatus();  // deleted since
    if (!put.ok()) return put;
  }
  if (!words.ok()) return words.status();
  core::WriterLock lock(&snap->mu);
  return snap->model->AddExternalView(v->label, *std::move(words), view_id).status();
}

absl::Status Library::ApplyViewDeleted(uint64_t view_id) {
  core::MutexLock write(&write_mu_);
  std::shared_ptr<Snapshot> snap = current();
  cache_->Erase(view_id);
  if (!snap) return absl::OkStatus();
  core::WriterLock lock(&snap->mu);
  if (snap->model->views().count(view_id) == 0) return absl::OkStatus();  // ours, or never here
  return snap->model->RemoveView(view_id);
}

absl::Status Library::Reload(bool force) {
  // Everything committed up to `seq` is in what is loaded below; what follows is replayed.
  absl::StatusOr<int64_t> seq = store_->LastChange();
  if (!seq.ok()) return seq.status();
  absl::StatusOr<std::optional<storage::ModelRecord>> active = store_->LoadActiveModel();
  if (!active.ok()) return Annotate(active.status(), "loading the active model");
  if (!active->has_value()) return absl::OkStatus();
  std::shared_ptr<Snapshot> served = current();
  if (!force && served && served->version == (*active)->id) return absl::OkStatus();
  // Seconds for a large library: off every lock, Recognize and AddView carry on meanwhile on
  // the served model (views added meanwhile are replayed onto the new one).
  absl::StatusOr<std::shared_ptr<Snapshot>> fresh = LoadSnapshot(**active, log_);
  if (!fresh.ok()) return fresh.status();
  std::shared_ptr<Snapshot> replaced;
  {
    core::MutexLock write(&write_mu_);
    core::MutexLock lock(&snapshot_mu_);
    replaced = std::exchange(snapshot_, *std::move(fresh));
  }
  if (replaced) replaced->retired.store(true, std::memory_order_release);
  // Back to the position read before the load, unless the pass already went further.
  int64_t applied = applied_seq_.load(std::memory_order_acquire);
  while (applied < *seq && !applied_seq_.compare_exchange_weak(applied, *seq)) {
  }
  if (log_) {
    log_(absl::StrCat("model ", (*active)->id, " loaded from the shared store and swapped in",
                      replaced ? absl::StrCat(" (replacing model ", replaced->version, ")") : ""));
  }
  return absl::OkStatus();
}

}  // namespace odu::library
