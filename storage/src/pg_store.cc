// The PostgreSQL store (postgres_store.h).
#include <fcntl.h>
#include <spawn.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <system_error>
#include <utility>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/functional/function_ref.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/time/time.h"
#include "blob_codec.h"
#include "odu/core/mutex.h"
#include "odu/storage/postgres_store.h"
#include "odu/storage/sha256.h"
#include "pg_connection.h"
#include "pg_schema.h"

extern char** environ;

namespace odu::storage {
namespace internal::pg {
namespace {

int64_t NowMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

// Ids and hashes are stored bit for bit in bigint.
int64_t ToSql(uint64_t v) { return static_cast<int64_t>(v); }
uint64_t FromSql(int64_t v) { return static_cast<uint64_t>(v); }

// The columns of a ViewRecord, read by ReadView from column `first` on.
#define ODU_PG_VIEW_COLUMNS                                                             \
  "v.id, v.object_id, o.label, v.request_id, v.source, v.robot_id, v.width, v.height, " \
  "v.num_keypoints, v.created_at"
constexpr int kViewColumns = 10;
#define ODU_PG_VIEW_FROM " FROM views v JOIN objects o ON o.id = v.object_id"

ViewRecord ReadView(const Result& r, int row) {
  ViewRecord v;
  v.id = FromSql(r.Int(row, 0));
  v.object_id = FromSql(r.Int(row, 1));
  v.label = r.String(row, 2);
  v.request_id = r.String(row, 3);
  v.source = r.String(row, 4);
  v.robot_id = r.String(row, 5);
  v.image_width = static_cast<int>(r.Int(row, 6));
  v.image_height = static_cast<int>(r.Int(row, 7));
  v.num_keypoints = static_cast<int>(r.Int(row, 8));
  v.created_at_ms = r.Int(row, 9);
  return v;
}

ObjectRecord ReadObject(const Result& r, int row) {
  ObjectRecord o;
  o.id = FromSql(r.Int(row, 0));
  o.label = r.String(row, 1);
  o.created_at_ms = r.Int(row, 2);
  o.num_views = FromSql(r.Int(row, 3));
  return o;
}

constexpr absl::string_view kObjectColumns =
    "SELECT o.id, o.label, o.created_at,"
    " (SELECT COUNT(*) FROM views v WHERE v.object_id = o.id) FROM objects o";

// Rows a ForEach walk fetches per round trip.
constexpr int kPageRows = 256;

// Connections, idle ones kept up to a capacity (see postgres_store.h).
class Pool {
 public:
  class Lease {
   public:
    Lease(Pool* pool, std::unique_ptr<Connection> c) : pool_(pool), c_(std::move(c)) {}
    Lease(Lease&&) = default;
    Lease& operator=(Lease&&) = delete;
    ~Lease() {
      if (c_ != nullptr) pool_->Release(std::move(c_));
    }
    Connection& operator*() const { return *c_; }
    Connection* operator->() const { return c_.get(); }

   private:
    Pool* pool_;
    std::unique_ptr<Connection> c_;
  };

  Pool(std::string conninfo, const PostgresOptions& options)
      : conninfo_(std::move(conninfo)), options_(options) {}

  absl::StatusOr<Lease> Acquire() ABSL_LOCKS_EXCLUDED(mu_) {
    {
      core::MutexLock lock(&mu_);
      while (!idle_.empty()) {
        std::unique_ptr<Connection> c = std::move(idle_.back());
        idle_.pop_back();
        if (c->LooksAlive()) return Lease(this, std::move(c));
      }
    }
    absl::StatusOr<std::unique_ptr<Connection>> c =
        Connection::Open(conninfo_, options_.connect_timeout_s, options_.lock_timeout_ms);
    if (!c.ok()) return c.status();
    return Lease(this, *std::move(c));
  }

 private:
  void Release(std::unique_ptr<Connection> c) ABSL_LOCKS_EXCLUDED(mu_) {
    if (!c->healthy()) return;  // a broken connection is closed; the next Acquire reconnects
    core::MutexLock lock(&mu_);
    if (idle_.size() < static_cast<size_t>(options_.connections)) idle_.push_back(std::move(c));
  }

  const std::string conninfo_;
  const PostgresOptions options_;
  core::Mutex mu_;
  std::vector<std::unique_ptr<Connection>> idle_ ABSL_GUARDED_BY(mu_);
};

absl::StatusOr<bool> Exists(Connection& c, absl::string_view sql, int64_t id,
                            absl::string_view op) {
  absl::StatusOr<Result> r = c.Exec(sql, Params().Int(id), op);
  if (!r.ok()) return r.status();
  return r->rows() > 0;
}

absl::Status RequireModel(Connection& c, int64_t model_id, absl::string_view op) {
  absl::StatusOr<bool> found = Exists(c, "SELECT 1 FROM models WHERE id = $1", model_id, op);
  if (!found.ok()) return found.status();
  if (!*found) return absl::NotFoundError(absl::StrCat(op, ": no model ", model_id));
  return absl::OkStatus();
}

absl::Status RequireInactiveModel(Connection& c, int64_t model_id, absl::string_view op) {
  if (absl::Status found = RequireModel(c, model_id, op); !found.ok()) return found;
  absl::StatusOr<bool> active =
      Exists(c, "SELECT 1 FROM models WHERE id = $1 AND active = 1", model_id, op);
  if (!active.ok()) return active.status();
  if (*active) {
    return absl::FailedPreconditionError(
        absl::StrCat(op, ": model ", model_id, " is the active model; it stays"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<uint64_t>> QueryIds(Connection& c, absl::string_view sql,
                                               const Params& params, absl::string_view op) {
  absl::StatusOr<Result> r = c.Exec(sql, params, op);
  if (!r.ok()) return r.status();
  std::vector<uint64_t> ids;
  ids.reserve(static_cast<size_t>(r->rows()));
  for (int i = 0; i < r->rows(); ++i) ids.push_back(FromSql(r->Int(i, 0)));
  return ids;
}

// The channel that wakes other servers' WaitForChange (postgres_store.h).
constexpr absl::string_view kChangesChannel = "odufinder_changes";
// Changes older than this are trimmed from the log (a replica away longer reloads).
constexpr int64_t kChangeRetentionMs = 7LL * 24 * 3600 * 1000;

// Appends a change (in the caller's write transaction), wakes the listeners at commit, and
// every 4096 changes trims the log.
absl::Status Log(Connection& c, absl::string_view kind, uint64_t view_id, int64_t model_id,
                 absl::string_view op) {
  const int64_t now = NowMs();
  absl::StatusOr<Result> r = c.Exec(
      "INSERT INTO changes(kind, view_id, model_id, at) VALUES ($1, $2, $3, $4)"
      " RETURNING seq",
      Params().Text(kind).Int(ToSql(view_id)).Int(model_id).Int(now), op);
  if (!r.ok()) return r.status();
  // Delivered when the transaction commits; several in one transaction are delivered as one.
  if (absl::StatusOr<Result> n =
          c.Exec("SELECT pg_notify($1, '')", Params().Text(kChangesChannel), op);
      !n.ok()) {
    return n.status();
  }
  if (r->Int(0, 0) % 4096 != 0) return absl::OkStatus();
  return c
      .Exec(
          "WITH gone AS (DELETE FROM changes WHERE at < $1 RETURNING seq)"
          " UPDATE changes_trimmed SET upto = GREATEST(upto, (SELECT MAX(seq) FROM gone))"
          " WHERE EXISTS (SELECT 1 FROM gone)",
          Params().Int(now - kChangeRetentionMs), op)
      .status();
}

absl::Status InsertFeatures(Connection& c, uint64_t view_id, uint64_t feature_hash,
                            const core::Features& features, absl::string_view op) {
  const Le32Blob keypoints(features.keypoints.data(), 5 * features.keypoints.size());
  const DescriptorBlob descriptors(features.descriptors);
  return c
      .Exec(
          "INSERT INTO features(view_id, feature_hash, width, height, keypoints, descriptors)"
          " VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (view_id, feature_hash) DO UPDATE SET"
          " width = EXCLUDED.width, height = EXCLUDED.height, keypoints = EXCLUDED.keypoints,"
          " descriptors = EXCLUDED.descriptors",
          Params()
              .Int(ToSql(view_id))
              .Int(ToSql(feature_hash))
              .Int(features.image_width)
              .Int(features.image_height)
              .Bytes(keypoints.data(), keypoints.size())
              .Bytes(descriptors.data(), descriptors.size()),
          op)
      .status();
}

absl::Status InsertWords(Connection& c, int64_t model_id, const std::vector<Store::ViewWords>& rows,
                         absl::string_view op) {
  for (const Store::ViewWords& row : rows) {
    const Le32Blob words(row.words.data(), row.words.size());
    absl::Status status =
        c.Exec(
             "INSERT INTO words(model_id, view_id, words) VALUES ($1, $2, $3)"
             " ON CONFLICT (model_id, view_id) DO UPDATE SET words = EXCLUDED.words",
             Params().Int(model_id).Int(ToSql(row.view_id)).Bytes(words.data(), words.size()), op)
            .status();
    if (!status.ok()) {
      if (c.last_sqlstate() == "23503") {  // foreign_key_violation: the view is not there
        return absl::NotFoundError(absl::StrCat(op, ": no view ", row.view_id));
      }
      return status;
    }
  }
  return absl::OkStatus();
}

class PostgresStore final : public Store {
 public:
  PostgresStore(std::string conninfo, PostgresOptions options)
      : conninfo_(std::move(conninfo)), options_(std::move(options)), pool_(conninfo_, options_) {}

  absl::Status Init() {
    absl::StatusOr<Pool::Lease> c = pool_.Acquire();
    if (!c.ok()) return c.status();
    if (absl::StatusOr<Result> v = (*c)->Exec("SHOW server_version_num", "open"); !v.ok()) {
      return v.status();
    }
    return Migrate(**c, Migrations());
  }

  absl::StatusOr<AddViewResult> AddView(const NewView& view) override;
  absl::StatusOr<bool> DeleteView(uint64_t view_id) override;
  absl::StatusOr<std::vector<uint64_t>> DeleteObject(const std::string& label) override;
  absl::StatusOr<std::vector<ObjectRecord>> ListObjects() override;
  absl::StatusOr<ObjectRecord> GetObject(const std::string& label) override;
  absl::StatusOr<std::vector<ViewRecord>> ListViews(uint64_t object_id) override;
  absl::StatusOr<ViewRecord> GetView(uint64_t view_id) override;
  absl::StatusOr<std::optional<ViewRecord>> FindRequest(const std::string& request_id) override;
  absl::StatusOr<uint64_t> CountViews() override { return Count("views", "CountViews"); }
  absl::StatusOr<uint64_t> CountObjects() override { return Count("objects", "CountObjects"); }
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
  // PostgreSQL checkpoints its own WAL (and CHECKPOINT needs a superuser): nothing to do.
  absl::Status Checkpoint() override { return absl::OkStatus(); }
  absl::Status ProbeWrite() override;
  absl::StatusOr<std::string> IntegrityCheck() override;
  absl::StatusOr<int64_t> LastChange() override;
  absl::StatusOr<std::vector<Change>> ChangesAfter(int64_t after_seq, int limit) override;
  absl::Status WaitForChange(int timeout_ms) override;
  absl::Status AcquireRetrainLease(const std::string& owner, int64_t ttl_ms,
                                   std::optional<RetrainLease>* lapsed) override;
  absl::Status RenewRetrainLease(const std::string& owner, int64_t ttl_ms) override;
  absl::Status ReleaseRetrainLease(const std::string& owner) override;

 private:
  // One write transaction holding the store's write lock (postgres_store.h).
  absl::Status Write(absl::string_view op, absl::FunctionRef<absl::Status(Connection&)> body);
  // One REPEATABLE READ, READ ONLY transaction: a walk's snapshot.
  absl::Status Snapshot(absl::string_view op, absl::FunctionRef<absl::Status(Connection&)> body);
  absl::StatusOr<uint64_t> Count(absl::string_view table, absl::string_view op);

  const std::string conninfo_;
  const PostgresOptions options_;
  Pool pool_;
  // The connection that LISTENs for changes (WaitForChange), reopened when it breaks.
  core::Mutex listen_mu_;
  std::unique_ptr<Connection> listener_ ABSL_GUARDED_BY(listen_mu_);
};

absl::Status PostgresStore::Write(absl::string_view op,
                                  absl::FunctionRef<absl::Status(Connection&)> body) {
  absl::StatusOr<Pool::Lease> lease = pool_.Acquire();
  if (!lease.ok()) return lease.status();
  Connection& c = **lease;
  if (absl::Status begun = c.ExecScript("BEGIN", op); !begun.ok()) return begun;
  absl::Status status =
      c.Exec("SELECT pg_advisory_xact_lock($1)", Params().Int(kWriteLockKey), op).status();
  if (status.ok()) status = body(c);
  if (!status.ok()) {
    (void)c.ExecScript("ROLLBACK", op);  // a broken connection rolls back by itself
    return status;
  }
  if (absl::Status committed = c.ExecScript("COMMIT", op); !committed.ok()) {
    // The answer to COMMIT was lost: the server may or may not have committed.
    return absl::Status(committed.code(),
                        absl::StrCat(committed.message(), "; the change may have been applied"));
  }
  return absl::OkStatus();
}

absl::Status PostgresStore::Snapshot(absl::string_view op,
                                     absl::FunctionRef<absl::Status(Connection&)> body) {
  absl::StatusOr<Pool::Lease> lease = pool_.Acquire();
  if (!lease.ok()) return lease.status();
  Connection& c = **lease;
  if (absl::Status begun = c.ExecScript("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY", op);
      !begun.ok()) {
    return begun;
  }
  absl::Status status = body(c);
  (void)c.ExecScript(status.ok() ? "COMMIT" : "ROLLBACK", op);
  return status;
}

absl::StatusOr<uint64_t> PostgresStore::Count(absl::string_view table, absl::string_view op) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r = (*c)->Exec(absl::StrCat("SELECT COUNT(*) FROM ", table), op);
  if (!r.ok()) return r.status();
  return FromSql(r->Int(0, 0));
}

absl::StatusOr<AddViewResult> PostgresStore::AddView(const NewView& view) {
  static constexpr absl::string_view kOp = "AddView";
  if (view.label.empty()) return absl::InvalidArgumentError("AddView: empty label");
  if (view.request_id.empty()) return absl::InvalidArgumentError("AddView: empty request_id");
  AddViewResult result;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    // The duplicate check comes first: a retried request is answered whatever it carries.
    {
      absl::StatusOr<Result> r =
          c.Exec("SELECT " ODU_PG_VIEW_COLUMNS ODU_PG_VIEW_FROM " WHERE v.request_id = $1",
                 Params().Text(view.request_id), kOp);
      if (!r.ok()) return r.status();
      if (r->rows() > 0) {
        result.view = ReadView(*r, 0);
        result.duplicate = true;
        return absl::OkStatus();
      }
    }
    if (absl::Status valid = ValidateNewView(view); !valid.ok()) return valid;
    if (view.model_id != 0) {
      if (absl::Status found = RequireModel(c, view.model_id, kOp); !found.ok()) return found;
    }
    const int64_t created_at = view.created_at_ms != 0 ? view.created_at_ms : NowMs();
    int64_t object_id = 0;
    {
      absl::StatusOr<Result> r =
          c.Exec("SELECT id FROM objects WHERE label = $1", Params().Text(view.label), kOp);
      if (!r.ok()) return r.status();
      if (r->rows() > 0) object_id = r->Int(0, 0);
    }
    if (object_id == 0) {
      absl::StatusOr<Result> r =
          c.Exec("INSERT INTO objects(label, created_at) VALUES ($1, $2) RETURNING id",
                 Params().Text(view.label).Int(created_at), kOp);
      if (!r.ok()) return r.status();
      object_id = r->Int(0, 0);
    }
    uint64_t view_id = 0;
    {
      absl::StatusOr<Result> r = c.Exec(
          "INSERT INTO views(object_id, request_id, source, robot_id, created_at, width, height,"
          " num_keypoints, image) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) RETURNING id",
          Params()
              .Int(object_id)
              .Text(view.request_id)
              .Text(view.source)
              .Text(view.robot_id)
              .Int(created_at)
              .Int(view.features.image_width)
              .Int(view.features.image_height)
              .Int(static_cast<int64_t>(view.features.size()))
              .Bytes(view.image.data(), view.image.size()),
          kOp);
      if (!r.ok()) return r.status();
      view_id = FromSql(r->Int(0, 0));
    }
    if (absl::Status inserted = InsertFeatures(c, view_id, view.feature_hash, view.features, kOp);
        !inserted.ok()) {
      return inserted;
    }
    if (view.model_id != 0) {
      if (absl::Status put = InsertWords(c, view.model_id, {{view_id, view.words}}, kOp);
          !put.ok()) {
        return put;
      }
    }
    if (absl::Status logged = Log(c, "view_added", view_id, view.model_id, kOp); !logged.ok()) {
      return logged;
    }
    result.view = RecordOf(view, view_id, FromSql(object_id), created_at);
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  return result;
}

absl::StatusOr<bool> PostgresStore::DeleteView(uint64_t view_id) {
  static constexpr absl::string_view kOp = "DeleteView";
  bool object_deleted = false;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    object_deleted = false;
    absl::StatusOr<Result> r = c.Exec("DELETE FROM views WHERE id = $1 RETURNING object_id",
                                      Params().Int(ToSql(view_id)), kOp);
    if (!r.ok()) return r.status();
    if (r->rows() == 0) return absl::NotFoundError(absl::StrCat("DeleteView: no view ", view_id));
    const int64_t object_id = r->Int(0, 0);
    absl::StatusOr<Result> gone = c.Exec(
        "DELETE FROM objects o WHERE o.id = $1 AND NOT EXISTS"
        " (SELECT 1 FROM views v WHERE v.object_id = o.id)",
        Params().Int(object_id), kOp);
    if (!gone.ok()) return gone.status();
    object_deleted = gone->Affected() > 0;
    return Log(c, "view_deleted", view_id, 0, kOp);
  });
  if (!status.ok()) return status;
  return object_deleted;
}

absl::StatusOr<std::vector<uint64_t>> PostgresStore::DeleteObject(const std::string& label) {
  static constexpr absl::string_view kOp = "DeleteObject";
  std::vector<uint64_t> view_ids;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<Result> o =
        c.Exec("SELECT id FROM objects WHERE label = $1", Params().Text(label), kOp);
    if (!o.ok()) return o.status();
    if (o->rows() == 0) {
      return absl::NotFoundError(absl::StrCat("DeleteObject: no object '", label, "'"));
    }
    const int64_t object_id = o->Int(0, 0);
    absl::StatusOr<std::vector<uint64_t>> ids = QueryIds(
        c, "SELECT id FROM views WHERE object_id = $1 ORDER BY id", Params().Int(object_id), kOp);
    if (!ids.ok()) return ids.status();
    view_ids = *std::move(ids);
    // Views, their features and words go with the object (ON DELETE CASCADE).
    if (absl::StatusOr<Result> d =
            c.Exec("DELETE FROM objects WHERE id = $1", Params().Int(object_id), kOp);
        !d.ok()) {
      return d.status();
    }
    for (uint64_t id : view_ids) {
      if (absl::Status logged = Log(c, "view_deleted", id, 0, kOp); !logged.ok()) return logged;
    }
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  return view_ids;
}

absl::StatusOr<std::vector<ObjectRecord>> PostgresStore::ListObjects() {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r =
      (*c)->Exec(absl::StrCat(kObjectColumns, " ORDER BY o.label COLLATE \"C\""), "ListObjects");
  if (!r.ok()) return r.status();
  std::vector<ObjectRecord> objects;
  objects.reserve(static_cast<size_t>(r->rows()));
  for (int i = 0; i < r->rows(); ++i) objects.push_back(ReadObject(*r, i));
  return objects;
}

absl::StatusOr<ObjectRecord> PostgresStore::GetObject(const std::string& label) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r = (*c)->Exec(absl::StrCat(kObjectColumns, " WHERE o.label = $1"),
                                        Params().Text(label), "GetObject");
  if (!r.ok()) return r.status();
  if (r->rows() == 0)
    return absl::NotFoundError(absl::StrCat("GetObject: no object '", label, "'"));
  return ReadObject(*r, 0);
}

absl::StatusOr<std::vector<ViewRecord>> PostgresStore::ListViews(uint64_t object_id) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r = (*c)->Exec("SELECT " ODU_PG_VIEW_COLUMNS ODU_PG_VIEW_FROM
                                        " WHERE v.object_id = $1 ORDER BY v.id",
                                        Params().Int(ToSql(object_id)), "ListViews");
  if (!r.ok()) return r.status();
  std::vector<ViewRecord> views;
  views.reserve(static_cast<size_t>(r->rows()));
  for (int i = 0; i < r->rows(); ++i) views.push_back(ReadView(*r, i));
  return views;
}

absl::StatusOr<ViewRecord> PostgresStore::GetView(uint64_t view_id) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r =
      (*c)->Exec("SELECT " ODU_PG_VIEW_COLUMNS ODU_PG_VIEW_FROM " WHERE v.id = $1",
                 Params().Int(ToSql(view_id)), "GetView");
  if (!r.ok()) return r.status();
  if (r->rows() == 0) return absl::NotFoundError(absl::StrCat("GetView: no view ", view_id));
  return ReadView(*r, 0);
}

absl::StatusOr<std::optional<ViewRecord>> PostgresStore::FindRequest(
    const std::string& request_id) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r =
      (*c)->Exec("SELECT " ODU_PG_VIEW_COLUMNS ODU_PG_VIEW_FROM " WHERE v.request_id = $1",
                 Params().Text(request_id), "FindRequest");
  if (!r.ok()) return r.status();
  if (r->rows() == 0) return std::optional<ViewRecord>();
  return std::optional<ViewRecord>(ReadView(*r, 0));
}

absl::StatusOr<std::string> PostgresStore::LoadImage(uint64_t view_id) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r = (*c)->Exec("SELECT image FROM views WHERE id = $1",
                                        Params().Int(ToSql(view_id)), "LoadImage");
  if (!r.ok()) return r.status();
  if (r->rows() == 0) return absl::NotFoundError(absl::StrCat("LoadImage: no view ", view_id));
  return r->String(0, 0);
}

absl::StatusOr<core::Features> PostgresStore::LoadFeatures(uint64_t view_id,
                                                           uint64_t feature_hash) {
  static constexpr absl::string_view kOp = "LoadFeatures";
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r = (*c)->Exec(
      "SELECT width, height, keypoints, descriptors FROM features"
      " WHERE view_id = $1 AND feature_hash = $2",
      Params().Int(ToSql(view_id)).Int(ToSql(feature_hash)), kOp);
  if (!r.ok()) return r.status();
  if (r->rows() > 0) {
    return DecodeFeatures(r->Bytes(0, 2), r->Bytes(0, 3), r->Int(0, 0), r->Int(0, 1), view_id);
  }
  absl::StatusOr<bool> view_exists =
      Exists(**c, "SELECT 1 FROM views WHERE id = $1", ToSql(view_id), kOp);
  if (!view_exists.ok()) return view_exists.status();
  if (!*view_exists) return absl::NotFoundError(absl::StrCat("LoadFeatures: no view ", view_id));
  return absl::NotFoundError(
      absl::StrCat("LoadFeatures: view ", view_id, " has no features under hash ", feature_hash));
}

absl::Status PostgresStore::PutFeatures(uint64_t view_id, uint64_t feature_hash,
                                        const core::Features& features) {
  static constexpr absl::string_view kOp = "PutFeatures";
  if (absl::Status valid = ValidateFeatures(features, kOp); !valid.ok()) return valid;
  return Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<bool> found =
        Exists(c, "SELECT 1 FROM views WHERE id = $1", ToSql(view_id), kOp);
    if (!found.ok()) return found.status();
    if (!*found) return absl::NotFoundError(absl::StrCat("PutFeatures: no view ", view_id));
    return InsertFeatures(c, view_id, feature_hash, features, kOp);
  });
}

absl::Status PostgresStore::ForEachFeatures(
    uint64_t feature_hash,
    const std::function<absl::Status(const ViewRecord&, core::Features&&)>& fn) {
  static constexpr absl::string_view kOp = "ForEachFeatures";
  return Snapshot(kOp, [&](Connection& c) -> absl::Status {
    int64_t after = std::numeric_limits<int64_t>::min();
    while (true) {
      absl::StatusOr<Result> r =
          c.Exec("SELECT " ODU_PG_VIEW_COLUMNS
                 ", f.width, f.height, f.keypoints, f.descriptors FROM features f"
                 " JOIN views v ON v.id = f.view_id JOIN objects o ON o.id = v.object_id"
                 " WHERE f.feature_hash = $1 AND f.view_id > $2 ORDER BY f.view_id LIMIT $3",
                 Params().Int(ToSql(feature_hash)).Int(after).Int(kPageRows), kOp);
      if (!r.ok()) return r.status();
      for (int i = 0; i < r->rows(); ++i) {
        const ViewRecord view = ReadView(*r, i);
        absl::StatusOr<core::Features> features =
            DecodeFeatures(r->Bytes(i, kViewColumns + 2), r->Bytes(i, kViewColumns + 3),
                           r->Int(i, kViewColumns), r->Int(i, kViewColumns + 1), view.id);
        if (!features.ok()) return features.status();
        if (absl::Status s = fn(view, *std::move(features)); !s.ok()) return s;
        after = ToSql(view.id);
      }
      if (r->rows() < kPageRows) return absl::OkStatus();
    }
  });
}

absl::StatusOr<std::vector<uint64_t>> PostgresStore::ViewsWithoutFeatures(uint64_t feature_hash) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  return QueryIds(**c,
                  "SELECT v.id FROM views v WHERE NOT EXISTS (SELECT 1 FROM features f"
                  " WHERE f.view_id = v.id AND f.feature_hash = $1) ORDER BY v.id",
                  Params().Int(ToSql(feature_hash)), "ViewsWithoutFeatures");
}

absl::StatusOr<int64_t> PostgresStore::CreateModel(const ModelRecord& model) {
  static constexpr absl::string_view kOp = "CreateModel";
  if (model.tree.empty()) return absl::InvalidArgumentError("CreateModel: empty tree");
  const std::string digest = Sha256Hex(model.tree);
  if (absl::AsciiStrToLower(model.sha256) != digest) {
    return absl::InvalidArgumentError(
        absl::StrCat("CreateModel: sha256 '", model.sha256, "' is not the tree's, ", digest));
  }
  const int64_t created_at = model.created_at_ms != 0 ? model.created_at_ms : NowMs();
  int64_t id = 0;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<Result> r = c.Exec(
        "INSERT INTO models(parameters_json, feature_hash, sha256, created_at, active,"
        " calibration, tree) VALUES ($1, $2, $3, $4, 0, $5, $6) RETURNING id",
        Params()
            .Text(model.parameters_json)
            .Int(ToSql(model.feature_hash))
            .Text(digest)
            .Int(created_at)
            .Bytes(model.calibration.data(), model.calibration.size())
            .Bytes(model.tree.data(), model.tree.size()),
        kOp);
    if (!r.ok()) return r.status();
    id = r->Int(0, 0);
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  return id;
}

absl::Status PostgresStore::PutWords(int64_t model_id, const std::vector<ViewWords>& words) {
  static constexpr absl::string_view kOp = "PutWords";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status found = RequireModel(c, model_id, kOp); !found.ok()) return found;
    return InsertWords(c, model_id, words, kOp);
  });
}

absl::Status PostgresStore::ActivateModel(int64_t model_id,
                                          const std::vector<ViewWords>& catch_up) {
  static constexpr absl::string_view kOp = "ActivateModel";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status found = RequireModel(c, model_id, kOp); !found.ok()) return found;
    if (absl::Status put = InsertWords(c, model_id, catch_up, kOp); !put.ok()) return put;
    // Two statements: the partial unique index allows one active row at every moment.
    if (absl::StatusOr<Result> off =
            c.Exec("UPDATE models SET active = 0 WHERE active = 1 AND id <> $1",
                   Params().Int(model_id), kOp);
        !off.ok()) {
      return off.status();
    }
    if (absl::StatusOr<Result> on =
            c.Exec("UPDATE models SET active = 1 WHERE id = $1", Params().Int(model_id), kOp);
        !on.ok()) {
      return on.status();
    }
    return Log(c, "model_activated", 0, model_id, kOp);
  });
}

absl::Status PostgresStore::DeleteWordsBefore(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteWordsBefore";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status found = RequireModel(c, model_id, kOp); !found.ok()) return found;
    return c.Exec("DELETE FROM words WHERE model_id < $1", Params().Int(model_id), kOp).status();
  });
}

absl::Status PostgresStore::DeleteModelWords(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteModelWords";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status s = RequireInactiveModel(c, model_id, kOp); !s.ok()) return s;
    return c.Exec("DELETE FROM words WHERE model_id = $1", Params().Int(model_id), kOp).status();
  });
}

absl::Status PostgresStore::DeleteModel(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteModel";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status s = RequireInactiveModel(c, model_id, kOp); !s.ok()) return s;
    // Its words go with it (ON DELETE CASCADE).
    return c.Exec("DELETE FROM models WHERE id = $1", Params().Int(model_id), kOp).status();
  });
}

absl::StatusOr<int> PostgresStore::PruneModels(int keep_retired, bool never_activated) {
  static constexpr absl::string_view kOp = "PruneModels";
  if (keep_retired < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(kOp, ": keep_retired is ", keep_retired, ", must be >= 0"));
  }
  int deleted = 0;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    // The same selection as the SQLite store's: newer never-activated models (every model when
    // none is active), and retired ones past the `keep_retired` newest.
    absl::StatusOr<Result> r = c.Exec(
        "WITH a AS (SELECT COALESCE((SELECT id FROM models WHERE active = 1), 0) AS id)"
        " DELETE FROM models m USING a WHERE m.active = 0 AND ("
        " ($2 AND m.id > a.id) OR"
        " (m.id < a.id AND m.id NOT IN (SELECT id FROM models WHERE active = 0 AND id < a.id"
        "  ORDER BY id DESC LIMIT $1)))",
        Params().Int(keep_retired).Bool(never_activated), kOp);
    if (!r.ok()) return r.status();
    deleted = static_cast<int>(r->Affected());
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  return deleted;
}

absl::Status PostgresStore::SetCalibration(int64_t model_id, const std::string& calibration) {
  static constexpr absl::string_view kOp = "SetCalibration";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<Result> r =
        c.Exec("UPDATE models SET calibration = $2 WHERE id = $1",
               Params().Int(model_id).Bytes(calibration.data(), calibration.size()), kOp);
    if (!r.ok()) return r.status();
    if (r->Affected() == 0) {
      return absl::NotFoundError(absl::StrCat("SetCalibration: no model ", model_id));
    }
    return absl::OkStatus();
  });
}

absl::StatusOr<std::optional<ModelRecord>> PostgresStore::LoadActiveModel() {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r = (*c)->Exec(
      "SELECT id, parameters_json, feature_hash, sha256, created_at, calibration, tree"
      " FROM models WHERE active = 1",
      "LoadActiveModel");
  if (!r.ok()) return r.status();
  if (r->rows() == 0) return std::optional<ModelRecord>();
  ModelRecord m;
  m.id = r->Int(0, 0);
  m.parameters_json = r->String(0, 1);
  m.feature_hash = FromSql(r->Int(0, 2));
  m.sha256 = r->String(0, 3);
  m.created_at_ms = r->Int(0, 4);
  m.calibration = r->String(0, 5);
  m.tree = r->String(0, 6);
  m.active = true;
  if (const std::string digest = Sha256Hex(m.tree); digest != m.sha256) {
    return absl::DataLossError(absl::StrCat("LoadActiveModel: tree of model ", m.id,
                                            " in the PostgreSQL store has sha256 ", digest,
                                            ", its manifest says ", m.sha256));
  }
  return std::optional<ModelRecord>(std::move(m));
}

absl::Status PostgresStore::ForEachWords(
    int64_t model_id,
    const std::function<absl::Status(const ViewRecord&, std::vector<uint32_t>&&)>& fn) {
  static constexpr absl::string_view kOp = "ForEachWords";
  return Snapshot(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status found = RequireModel(c, model_id, kOp); !found.ok()) return found;
    int64_t after = std::numeric_limits<int64_t>::min();
    while (true) {
      absl::StatusOr<Result> r =
          c.Exec("SELECT " ODU_PG_VIEW_COLUMNS
                 ", w.words FROM words w JOIN views v ON v.id = w.view_id"
                 " JOIN objects o ON o.id = v.object_id"
                 " WHERE w.model_id = $1 AND w.view_id > $2 ORDER BY w.view_id LIMIT $3",
                 Params().Int(model_id).Int(after).Int(kPageRows), kOp);
      if (!r.ok()) return r.status();
      for (int i = 0; i < r->rows(); ++i) {
        const ViewRecord view = ReadView(*r, i);
        absl::StatusOr<std::vector<uint32_t>> words =
            DecodeWords(r->Bytes(i, kViewColumns), view.id, model_id);
        if (!words.ok()) return words.status();
        if (absl::Status s = fn(view, *std::move(words)); !s.ok()) return s;
        after = ToSql(view.id);
      }
      if (r->rows() < kPageRows) return absl::OkStatus();
    }
  });
}

absl::StatusOr<std::vector<uint64_t>> PostgresStore::ViewsWithoutWords(int64_t model_id) {
  static constexpr absl::string_view kOp = "ViewsWithoutWords";
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  if (absl::Status found = RequireModel(**c, model_id, kOp); !found.ok()) return found;
  return QueryIds(**c,
                  "SELECT v.id FROM views v WHERE NOT EXISTS (SELECT 1 FROM words w"
                  " WHERE w.view_id = v.id AND w.model_id = $1) ORDER BY v.id",
                  Params().Int(model_id), kOp);
}

absl::StatusOr<std::vector<uint32_t>> PostgresStore::LoadWords(int64_t model_id, uint64_t view_id) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r =
      (*c)->Exec("SELECT words FROM words WHERE model_id = $1 AND view_id = $2",
                 Params().Int(model_id).Int(ToSql(view_id)), "LoadWords");
  if (!r.ok()) return r.status();
  if (r->rows() == 0) {
    return absl::NotFoundError(
        absl::StrCat("LoadWords: view ", view_id, " has no words under model ", model_id));
  }
  return DecodeWords(r->Bytes(0, 0), view_id, model_id);
}

absl::Status PostgresStore::ProbeWrite() {
  static constexpr absl::string_view kOp = "ProbeWrite";
  // Not under the write lock: health must not wait behind a long PutWords.
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  return (*c)
      ->Exec("INSERT INTO probe(id, at) VALUES (1, $1) ON CONFLICT (id) DO UPDATE SET at = $1",
             Params().Int(NowMs()), kOp)
      .status();
}

absl::StatusOr<std::string> PostgresStore::IntegrityCheck() {
  static constexpr absl::string_view kOp = "IntegrityCheck";
  // PostgreSQL enforces the keys and checks its pages itself; what it cannot know is whether
  // the blobs still mean what the store wrote: trees against their digests, descriptor rows
  // against keypoints.
  std::vector<std::string> problems;
  absl::Status status = Snapshot(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<Result> trees = c.Exec(
        "SELECT id FROM models WHERE encode(sha256(tree), 'hex') <> sha256 ORDER BY id", kOp);
    if (!trees.ok()) return trees.status();
    for (int i = 0; i < trees->rows(); ++i) {
      problems.push_back(
          absl::StrCat("model ", trees->Int(i, 0), ": tree does not match its sha256"));
    }
    absl::StatusOr<Result> features = c.Exec(
        "SELECT view_id, feature_hash FROM features WHERE octet_length(keypoints) % 20 <> 0"
        " OR octet_length(descriptors) * 20 <> octet_length(keypoints) * 128 ORDER BY view_id",
        kOp);
    if (!features.ok()) return features.status();
    for (int i = 0; i < features->rows(); ++i) {
      problems.push_back(absl::StrCat("view ", features->Int(i, 0), ": features under hash ",
                                      FromSql(features->Int(i, 1)),
                                      " are not whole keypoints with one descriptor each"));
    }
    absl::StatusOr<Result> words =
        c.Exec("SELECT model_id, view_id FROM words WHERE octet_length(words) % 4 <> 0", kOp);
    if (!words.ok()) return words.status();
    for (int i = 0; i < words->rows(); ++i) {
      problems.push_back(absl::StrCat("view ", words->Int(i, 1), ": words under model ",
                                      words->Int(i, 0), " are not whole uint32"));
    }
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  if (problems.empty()) return std::string("ok");
  return absl::StrJoin(problems, "\n");
}

absl::StatusOr<int64_t> PostgresStore::LastChange() {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r = (*c)->Exec("SELECT COALESCE(MAX(seq), 0) FROM changes", "LastChange");
  if (!r.ok()) return r.status();
  return r->Int(0, 0);
}

absl::StatusOr<std::vector<Change>> PostgresStore::ChangesAfter(int64_t after_seq, int limit) {
  static constexpr absl::string_view kOp = "ChangesAfter";
  if (limit < 1 || limit > 100000) {
    return absl::InvalidArgumentError(
        absl::StrCat(kOp, ": limit is ", limit, ", must be in [1, 100000]"));
  }
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  // One statement, one snapshot: the trim mark and the rows agree.
  absl::StatusOr<Result> r = (*c)->Exec(
      "SELECT t.upto, c.seq, c.kind, c.view_id, c.model_id FROM changes_trimmed t"
      " LEFT JOIN LATERAL (SELECT seq, kind, view_id, model_id FROM changes WHERE seq > $1"
      " ORDER BY seq LIMIT $2) c ON true ORDER BY c.seq",
      Params().Int(after_seq).Int(limit), kOp);
  if (!r.ok()) return r.status();
  std::vector<Change> changes;
  if (r->rows() == 0) return changes;
  if (const int64_t upto = r->Int(0, 0); after_seq < upto) {
    return absl::OutOfRangeError(absl::StrCat(kOp, ": changes up to ", upto,
                                              " were trimmed from the log; the last one seen is ",
                                              after_seq, ": reload"));
  }
  for (int i = 0; i < r->rows(); ++i) {
    if (r->IsNull(i, 1)) continue;  // no change after `after_seq`
    Change ch;
    ch.seq = r->Int(i, 1);
    const absl::string_view kind = r->Bytes(i, 2);
    if (kind == "view_added") {
      ch.kind = Change::Kind::kViewAdded;
    } else if (kind == "view_deleted") {
      ch.kind = Change::Kind::kViewDeleted;
    } else if (kind == "model_activated") {
      ch.kind = Change::Kind::kModelActivated;
    } else {
      return absl::DataLossError(absl::StrCat(kOp, ": change ", ch.seq, " has kind '", kind, "'"));
    }
    ch.view_id = FromSql(r->Int(i, 3));
    ch.model_id = r->Int(i, 4);
    changes.push_back(ch);
  }
  return changes;
}

absl::Status PostgresStore::WaitForChange(int timeout_ms) {
  core::MutexLock lock(&listen_mu_);
  if (listener_ == nullptr || !listener_->healthy()) {
    listener_.reset();
    absl::StatusOr<std::unique_ptr<Connection>> c =
        Connection::Open(conninfo_, options_.connect_timeout_s, options_.lock_timeout_ms);
    if (!c.ok()) return c.status();
    if (absl::Status l = (*c)->ExecScript(absl::StrCat("LISTEN ", kChangesChannel), "LISTEN");
        !l.ok()) {
      return l;
    }
    listener_ = *std::move(c);
    return absl::OkStatus();  // changes before the LISTEN had no one to wake: read the log now
  }
  absl::StatusOr<bool> woken = listener_->WaitForNotification(timeout_ms);
  if (!woken.ok()) {
    listener_.reset();
    return woken.status();
  }
  return absl::OkStatus();
}

// The database's clock in Unix epoch milliseconds: one clock for every replica's lease.
#define ODU_PG_NOW_MS "(extract(epoch from clock_timestamp()) * 1000)::bigint"

absl::Status CheckTtl(int64_t ttl_ms, absl::string_view op) {
  if (ttl_ms < 1 || ttl_ms > 3600000) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": ttl_ms is ", ttl_ms, ", must be in [1, 3600000]"));
  }
  return absl::OkStatus();
}

absl::Status PostgresStore::AcquireRetrainLease(const std::string& owner, int64_t ttl_ms,
                                                std::optional<RetrainLease>* lapsed) {
  static constexpr absl::string_view kOp = "AcquireRetrainLease";
  if (absl::Status t = CheckTtl(ttl_ms, kOp); !t.ok()) return t;
  if (lapsed != nullptr) lapsed->reset();
  return Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<Result> held =
        c.Exec("SELECT owner, started_at, expires_at, expires_at < " ODU_PG_NOW_MS
               " FROM retrain_lease WHERE id = 1",
               kOp);
    if (!held.ok()) return held.status();
    if (held->rows() > 0) {
      RetrainLease holder{held->String(0, 0), held->Int(0, 1), held->Int(0, 2)};
      const bool expired = held->Int(0, 3) != 0;
      if (!expired && holder.owner != owner) {
        return absl::FailedPreconditionError(absl::StrCat(
            "a retrain is running: ", holder.owner, " (started ",
            absl::FormatTime("%Y-%m-%dT%H:%M:%SZ", absl::FromUnixMillis(holder.started_at_ms),
                             absl::UTCTimeZone()),
            ", its lease runs to ",
            absl::FormatTime("%H:%M:%SZ", absl::FromUnixMillis(holder.expires_at_ms),
                             absl::UTCTimeZone()),
            "); wait for it or cancel it there"));
      }
      if (expired && holder.owner != owner && lapsed != nullptr) *lapsed = holder;
    }
    return c
        .Exec(
            "INSERT INTO retrain_lease(id, owner, started_at, expires_at) VALUES (1, "
            "$1, " ODU_PG_NOW_MS ", " ODU_PG_NOW_MS
            " + $2) ON CONFLICT (id) DO UPDATE SET"
            " owner = EXCLUDED.owner, started_at = EXCLUDED.started_at,"
            " expires_at = EXCLUDED.expires_at",
            Params().Text(owner).Int(ttl_ms), kOp)
        .status();
  });
}

absl::Status PostgresStore::RenewRetrainLease(const std::string& owner, int64_t ttl_ms) {
  static constexpr absl::string_view kOp = "RenewRetrainLease";
  if (absl::Status t = CheckTtl(ttl_ms, kOp); !t.ok()) return t;
  // Not under the write lock: a renewal must not wait behind the retrain's own long writes.
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Result> r = (*c)->Exec("UPDATE retrain_lease SET expires_at = " ODU_PG_NOW_MS
                                        " + $2 WHERE id = 1 AND owner = $1",
                                        Params().Text(owner).Int(ttl_ms), kOp);
  if (!r.ok()) return r.status();
  if (r->Affected() == 0) {
    return absl::FailedPreconditionError(
        absl::StrCat(kOp, ": ", owner, " no longer holds the retrain lease (it lapsed)"));
  }
  return absl::OkStatus();
}

absl::Status PostgresStore::ReleaseRetrainLease(const std::string& owner) {
  absl::StatusOr<Pool::Lease> c = pool_.Acquire();
  if (!c.ok()) return c.status();
  return (*c)
      ->Exec("DELETE FROM retrain_lease WHERE id = 1 AND owner = $1", Params().Text(owner),
             "ReleaseRetrainLease")
      .status();
}

std::string FindPgDump(const std::string& configured) {
  if (!configured.empty()) return configured;
  if (const char* path = std::getenv("PATH"); path != nullptr) {
    for (absl::string_view dir : absl::StrSplit(path, ':')) {
      if (dir.empty()) continue;
      std::string candidate = absl::StrCat(dir, "/pg_dump");
      if (::access(candidate.c_str(), X_OK) == 0) return candidate;
    }
  }
  return "/usr/lib/postgresql/15/bin/pg_dump";
}

absl::Status PostgresStore::Backup(const std::string& path) {
  if (path.empty()) return absl::InvalidArgumentError("Backup: empty path");
  // pg_dump's custom format: one consistent snapshot of the database, restored with
  // pg_restore into an empty database (docs/FLEET.md). Written beside the target and renamed
  // over it at the end, as the SQLite store's backup.
  const std::string partial = path + ".partial";
  std::error_code ec;
  std::filesystem::remove(partial, ec);
  const std::string pg_dump = FindPgDump(options_.pg_dump);
  if (::access(pg_dump.c_str(), X_OK) != 0) {
    return absl::FailedPreconditionError(
        absl::StrCat("Backup: pg_dump not found at ", pg_dump,
                     " (Debian: apt-get install postgresql-client-15)"));
  }
  const std::string file_arg = "--file=" + partial;
  const std::string db_arg = "--dbname=" + conninfo_;
  std::vector<char*> argv = {
      const_cast<char*>(pg_dump.c_str()), const_cast<char*>("--format=custom"),
      const_cast<char*>("--no-password"), const_cast<char*>(file_arg.c_str()),
      const_cast<char*>(db_arg.c_str()),  nullptr};
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  // pg_dump's own messages would name the connection; the caller gets its exit code only.
  posix_spawn_file_actions_addopen(&actions, STDOUT_FILENO, "/dev/null", O_WRONLY, 0);
  posix_spawn_file_actions_addopen(&actions, STDERR_FILENO, "/dev/null", O_WRONLY, 0);
  pid_t pid = 0;
  const int rc = posix_spawn(&pid, pg_dump.c_str(), &actions, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&actions);
  if (rc != 0) {
    return absl::InternalError(
        absl::StrCat("Backup: cannot start pg_dump: ", std::generic_category().message(rc)));
  }
  int wstatus = 0;
  while (::waitpid(pid, &wstatus, 0) < 0 && errno == EINTR) {
  }
  if (!WIFEXITED(wstatus) || WEXITSTATUS(wstatus) != 0) {
    std::filesystem::remove(partial, ec);
    return absl::UnavailableError(
        absl::StrCat("Backup: pg_dump failed (", WIFEXITED(wstatus) ? "exit " : "signal ",
                     WIFEXITED(wstatus) ? WEXITSTATUS(wstatus) : WTERMSIG(wstatus), ")"));
  }
  // Owner only, as the SQLite store's backups: the dump holds every stored image.
  const int fd = ::open(partial.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0 || ::fchmod(fd, 0600) != 0 || ::fsync(fd) != 0) {
    const int e = errno;
    if (fd >= 0) ::close(fd);
    return absl::UnavailableError(
        absl::StrCat("Backup: fsync ", partial, ": ", std::generic_category().message(e)));
  }
  ::close(fd);
  std::filesystem::rename(partial, path, ec);
  if (ec) {
    return absl::UnavailableError(
        absl::StrCat("Backup: rename ", partial, " to ", path, ": ", ec.message()));
  }
  return absl::OkStatus();
}

}  // namespace
}  // namespace internal::pg

bool IsPostgresUri(const std::string& db) {
  return absl::StartsWith(db, "postgresql://") || absl::StartsWith(db, "postgres://");
}

absl::StatusOr<std::unique_ptr<Store>> OpenPostgresStore(const std::string& uri,
                                                         const PostgresOptions& options) {
  if (options.connections < 1 || options.connections > 64) {
    return absl::InvalidArgumentError(absl::StrCat("PostgresOptions.connections is ",
                                                   options.connections, ", must be in [1, 64]"));
  }
  if (options.connect_timeout_s < 1 || options.connect_timeout_s > 600) {
    return absl::InvalidArgumentError(absl::StrCat("PostgresOptions.connect_timeout_s is ",
                                                   options.connect_timeout_s,
                                                   ", must be in [1, 600]"));
  }
  if (options.lock_timeout_ms < 1 || options.lock_timeout_ms > 600000) {
    return absl::InvalidArgumentError(absl::StrCat("PostgresOptions.lock_timeout_ms is ",
                                                   options.lock_timeout_ms,
                                                   ", must be in [1, 600000]"));
  }
  if (!IsPostgresUri(uri)) {
    return absl::InvalidArgumentError(
        "PostgreSQL store: the database must be a postgresql://USER@HOST:PORT/DBNAME URI");
  }
  absl::StatusOr<bool> has_password = internal::pg::ConninfoHasPassword(uri);
  if (!has_password.ok()) return has_password.status();
  if (*has_password) {
    return absl::InvalidArgumentError(
        "PostgreSQL URI carries a password: put it in PGPASSFILE (or PGPASSWORD) instead, so "
        "that it never shows in a process list or a log");
  }
  auto store = std::make_unique<internal::pg::PostgresStore>(uri, options);
  if (absl::Status init = store->Init(); !init.ok()) return init;
  return std::unique_ptr<Store>(std::move(store));
}

int PostgresSchemaVersion() { return internal::pg::Migrations().back().version; }

}  // namespace odu::storage
