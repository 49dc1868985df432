#include "odu/storage/sqlite_store.h"

#include <chrono>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/functional/function_ref.h"
#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "blob_codec.h"
#include "odu/core/mutex.h"
#include "odu/storage/sha256.h"
#include "read_pool.h"
#include "sqlite_connection.h"
#include "sqlite_schema.h"
#include "sqlite_sql.h"
#include "sqlite_store_impl.h"
#include "sqlite_store_testing.h"
#include "words_prefetch.h"

namespace odu::storage {
namespace internal {
namespace {

int64_t NowMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

}  // namespace

absl::StatusOr<std::unique_ptr<SqliteStore>> SqliteStore::Open(const std::string& path,
                                                               const SqliteOptions& options) {
  if (options.busy_timeout_ms < 0) {
    return absl::InvalidArgumentError(absl::StrCat("SqliteOptions.busy_timeout_ms is ",
                                                   options.busy_timeout_ms, ", must be >= 0"));
  }
  if (options.read_connections < 1 || options.read_connections > 64) {
    return absl::InvalidArgumentError(absl::StrCat(
        "SqliteOptions.read_connections is ", options.read_connections, ", must be in [1, 64]"));
  }
  if (options.prefetch_threads < 0 || options.prefetch_threads > 16) {
    return absl::InvalidArgumentError(absl::StrCat(
        "SqliteOptions.prefetch_threads is ", options.prefetch_threads, ", must be in [0, 16]"));
  }
  // The pool's connections must reach the same file, and WAL needs one.
  if (path.empty() || path == ":memory:" || path.rfind("file:", 0) == 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("SQLite store path '", path, "' must be a file name (not :memory: or a URI)"));
  }
  absl::StatusOr<std::unique_ptr<Connection>> writer =
      Connection::Open(path, /*read_only=*/false, options.busy_timeout_ms);
  if (!writer.ok()) return writer.status();
  Connection& c = **writer;
  // 16 KiB pages for a new file (an existing one keeps its own): a view's 6 kB of words then fit
  // in its leaf page instead of spilling to an overflow page, so a cold start-up ForEachWords
  // reads 2.5x fewer scattered pages (measured: 0.37 s instead of 0.92 s for 10 k views with
  // 100 kB images, page cache dropped); 64 KiB was slower again and writes 4x more WAL.
  // It has to come before journal_mode: a WAL database cannot change its page size.
  if (absl::Status set = c.Exec("PRAGMA page_size = 16384", "set page_size"); !set.ok()) {
    return set;
  }
  // The first statement to read the header: a file that is not a database fails here
  // (SQLITE_NOTADB -> DATA_LOSS).
  absl::StatusOr<std::string> mode = c.QueryText("PRAGMA journal_mode = WAL", "set journal_mode");
  if (!mode.ok()) return mode.status();
  if (absl::AsciiStrToLower(*mode) != "wal") {
    return absl::FailedPreconditionError(
        absl::StrCat("SQLite: ", path, " stays in journal_mode ", *mode,
                     " instead of WAL (a network or read-only filesystem?)"));
  }
  // journal_size_limit: after a checkpoint the WAL is cut back to 64 MiB; a PutWords of a whole
  // library writes hundreds of MB to it once and would otherwise keep that on disk.
  const std::string pragmas =
      "PRAGMA synchronous = FULL;"
      "PRAGMA foreign_keys = ON;"
      "PRAGMA journal_size_limit = 67108864;";
  if (absl::Status set = c.Exec(pragmas, "set connection pragmas"); !set.ok()) return set;
  absl::StatusOr<std::string> fk = c.QueryText("PRAGMA foreign_keys", "read foreign_keys");
  if (!fk.ok()) return fk.status();
  if (*fk != "1") {
    return absl::FailedPreconditionError(
        "SQLite was built without foreign keys, which the store needs for its cascades");
  }
  if (absl::Status migrated = internal::Migrate(c, internal::SqliteMigrations()); !migrated.ok()) {
    return migrated;
  }
  std::unique_ptr<SqliteStore> store(new SqliteStore(path, options, *std::move(writer)));
  if (absl::Status filled = store->readers_.Fill(); !filled.ok()) return filled;
  return store;
}

absl::Status SqliteStore::Write(absl::string_view op,
                                absl::FunctionRef<absl::Status(Connection&)> body) {
  core::MutexLock lock(&write_mu_);
  Connection& c = *writer_;
  if (absl::Status begun = c.BeginImmediate(op); !begun.ok()) return begun;
  absl::Status status = body(c);
  if (status.ok()) status = c.Commit(op);
  if (!status.ok()) c.Rollback();
  return status;
}

absl::StatusOr<AddViewResult> SqliteStore::AddView(const NewView& view) {
  static constexpr absl::string_view kOp = "AddView";
  if (view.label.empty()) return absl::InvalidArgumentError("AddView: empty label");
  if (view.request_id.empty()) return absl::InvalidArgumentError("AddView: empty request_id");
  AddViewResult result;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    // The duplicate check comes first: a retried request is answered whatever it carries.
    {
      absl::StatusOr<Statement> s = c.Prepare(kSelectViewByRequest, kOp);
      if (!s.ok()) return s.status();
      s->BindText(1, view.request_id);
      absl::StatusOr<bool> row = s->Step();
      if (!row.ok()) return row.status();
      if (*row) {
        result.view = ReadView(*s);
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
      absl::StatusOr<Statement> s = c.Prepare(kObjectIdByLabel, kOp);
      if (!s.ok()) return s.status();
      s->BindText(1, view.label);
      absl::StatusOr<bool> row = s->Step();
      if (!row.ok()) return row.status();
      if (*row) object_id = s->ColumnInt(0);
    }
    if (object_id == 0) {
      absl::StatusOr<Statement> s = c.Prepare(kInsertObject, kOp);
      if (!s.ok()) return s.status();
      s->BindText(1, view.label);
      s->BindInt(2, created_at);
      if (absl::Status inserted = s->Run(); !inserted.ok()) return inserted;
      object_id = c.LastInsertRowid();
    }

    {
      absl::StatusOr<Statement> s = c.Prepare(kInsertView, kOp);
      if (!s.ok()) return s.status();
      s->BindInt(1, object_id);
      s->BindText(2, view.request_id);
      s->BindText(3, view.source);
      s->BindText(4, view.robot_id);
      s->BindInt(5, created_at);
      s->BindInt(6, view.features.image_width);
      s->BindInt(7, view.features.image_height);
      s->BindInt(8, static_cast<int64_t>(view.features.size()));
      s->BindBlob(9, view.image.data(), view.image.size());
      if (absl::Status inserted = s->Run(); !inserted.ok()) return inserted;
    }
    const uint64_t view_id = FromSql(c.LastInsertRowid());
    if (absl::Status inserted = InsertFeatures(c, view_id, view.feature_hash, view.features, kOp);
        !inserted.ok()) {
      return inserted;
    }
    if (view.model_id != 0) {
      const Le32Blob words(view.words.data(), view.words.size());
      absl::StatusOr<Statement> s = c.Prepare(kPutWords, kOp);
      if (!s.ok()) return s.status();
      s->BindInt(1, view.model_id);
      s->BindInt(2, ToSql(view_id));
      s->BindBlob(3, words.data(), words.size());
      if (absl::Status inserted = s->Run(); !inserted.ok()) return inserted;
    }

    result.view = RecordOf(view, view_id, FromSql(object_id), created_at);
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  return result;
}

absl::StatusOr<bool> SqliteStore::DeleteView(uint64_t view_id) {
  static constexpr absl::string_view kOp = "DeleteView";
  bool object_deleted = false;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<int64_t> object_id = QueryInt(c, kObjectOfView, kOp, ToSql(view_id), 0);
    if (!object_id.ok()) return object_id.status();
    if (*object_id == 0) return absl::NotFoundError(absl::StrCat("DeleteView: no view ", view_id));
    // Features and words go with the view (ON DELETE CASCADE).
    if (absl::Status deleted = RunWithId(c, kDeleteView, kOp, ToSql(view_id)); !deleted.ok()) {
      return deleted;
    }
    absl::StatusOr<bool> has_views = Exists(c, kObjectHasViews, kOp, *object_id);
    if (!has_views.ok()) return has_views.status();
    if (!*has_views) {
      if (absl::Status gone = RunWithId(c, kDeleteObject, kOp, *object_id); !gone.ok()) {
        return gone;
      }
      object_deleted = true;
    }
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  return object_deleted;
}

absl::StatusOr<std::vector<uint64_t>> SqliteStore::DeleteObject(const std::string& label) {
  static constexpr absl::string_view kOp = "DeleteObject";
  std::vector<uint64_t> view_ids;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    int64_t object_id = 0;
    {
      absl::StatusOr<Statement> s = c.Prepare(kObjectIdByLabel, kOp);
      if (!s.ok()) return s.status();
      s->BindText(1, label);
      absl::StatusOr<bool> row = s->Step();
      if (!row.ok()) return row.status();
      if (!*row) return absl::NotFoundError(absl::StrCat("DeleteObject: no object '", label, "'"));
      object_id = s->ColumnInt(0);
    }
    absl::StatusOr<std::vector<uint64_t>> ids = QueryIds(c, kViewIdsOfObject, kOp, object_id);
    if (!ids.ok()) return ids.status();
    view_ids = *std::move(ids);
    // Views, their features and words go with the object (ON DELETE CASCADE).
    return RunWithId(c, kDeleteObject, kOp, object_id);
  });
  if (!status.ok()) return status;
  return view_ids;
}

absl::StatusOr<std::vector<ObjectRecord>> SqliteStore::ListObjects() {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Statement> s = (*c)->Prepare(kListObjects, "ListObjects");
  if (!s.ok()) return s.status();
  std::vector<ObjectRecord> objects;
  while (true) {
    absl::StatusOr<bool> row = s->Step();
    if (!row.ok()) return row.status();
    if (!*row) return objects;
    objects.push_back(ReadObject(*s));
  }
}

absl::StatusOr<ObjectRecord> SqliteStore::GetObject(const std::string& label) {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Statement> s = (*c)->Prepare(kSelectObjectByLabel, "GetObject");
  if (!s.ok()) return s.status();
  s->BindText(1, label);
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  if (!*row) return absl::NotFoundError(absl::StrCat("GetObject: no object '", label, "'"));
  return ReadObject(*s);
}

absl::StatusOr<std::vector<ViewRecord>> SqliteStore::ListViews(uint64_t object_id) {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Statement> s = (*c)->Prepare(kSelectViewsByObject, "ListViews");
  if (!s.ok()) return s.status();
  s->BindInt(1, ToSql(object_id));
  std::vector<ViewRecord> views;
  while (true) {
    absl::StatusOr<bool> row = s->Step();
    if (!row.ok()) return row.status();
    if (!*row) return views;
    views.push_back(ReadView(*s));
  }
}

absl::StatusOr<ViewRecord> SqliteStore::GetView(uint64_t view_id) {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Statement> s = (*c)->Prepare(kSelectViewById, "GetView");
  if (!s.ok()) return s.status();
  s->BindInt(1, ToSql(view_id));
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  if (!*row) return absl::NotFoundError(absl::StrCat("GetView: no view ", view_id));
  return ReadView(*s);
}

absl::StatusOr<std::optional<ViewRecord>> SqliteStore::FindRequest(const std::string& request_id) {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Statement> s = (*c)->Prepare(kSelectViewByRequest, "FindRequest");
  if (!s.ok()) return s.status();
  s->BindText(1, request_id);
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  if (!*row) return std::optional<ViewRecord>();
  return std::optional<ViewRecord>(ReadView(*s));
}

absl::StatusOr<uint64_t> SqliteStore::CountViews() {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<int64_t> n = QueryInt(**c, kCountViews, "CountViews", std::nullopt, 0);
  if (!n.ok()) return n.status();
  return FromSql(*n);
}

absl::StatusOr<uint64_t> SqliteStore::CountObjects() {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<int64_t> n = QueryInt(**c, kCountObjects, "CountObjects", std::nullopt, 0);
  if (!n.ok()) return n.status();
  return FromSql(*n);
}

absl::StatusOr<std::string> SqliteStore::LoadImage(uint64_t view_id) {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Statement> s = (*c)->Prepare(kLoadImage, "LoadImage");
  if (!s.ok()) return s.status();
  s->BindInt(1, ToSql(view_id));
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  if (!*row) return absl::NotFoundError(absl::StrCat("LoadImage: no view ", view_id));
  return std::string(s->ColumnBlob(0));
}

absl::StatusOr<core::Features> SqliteStore::LoadFeatures(uint64_t view_id, uint64_t feature_hash) {
  static constexpr absl::string_view kOp = "LoadFeatures";
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  {
    absl::StatusOr<Statement> s = (*c)->Prepare(kLoadFeatures, kOp);
    if (!s.ok()) return s.status();
    s->BindInt(1, ToSql(view_id));
    s->BindInt(2, ToSql(feature_hash));
    absl::StatusOr<bool> row = s->Step();
    if (!row.ok()) return row.status();
    if (*row) {
      return DecodeFeatures(s->ColumnBlob(2), s->ColumnBlob(3), s->ColumnInt(0), s->ColumnInt(1),
                            view_id);
    }
  }
  // Only to say which of the two is missing.
  absl::StatusOr<bool> view_exists = Exists(**c, kViewExists, kOp, ToSql(view_id));
  if (!view_exists.ok()) return view_exists.status();
  if (!*view_exists) return absl::NotFoundError(absl::StrCat("LoadFeatures: no view ", view_id));
  return absl::NotFoundError(
      absl::StrCat("LoadFeatures: view ", view_id, " has no features under hash ", feature_hash));
}

absl::Status SqliteStore::PutFeatures(uint64_t view_id, uint64_t feature_hash,
                                      const core::Features& features) {
  static constexpr absl::string_view kOp = "PutFeatures";
  if (absl::Status valid = ValidateFeatures(features, kOp); !valid.ok()) return valid;
  return Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<bool> found = Exists(c, kViewExists, kOp, ToSql(view_id));
    if (!found.ok()) return found.status();
    if (!*found) return absl::NotFoundError(absl::StrCat("PutFeatures: no view ", view_id));
    return InsertFeatures(c, view_id, feature_hash, features, kOp);
  });
}

absl::Status SqliteStore::ForEachFeatures(
    uint64_t feature_hash,
    const std::function<absl::Status(const ViewRecord&, core::Features&&)>& fn) {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  // One statement, one read transaction: the callback sees a consistent snapshot while writes
  // go on (they cannot be checkpointed past it until it ends).
  absl::StatusOr<Statement> s = (*c)->Prepare(kForEachFeatures, "ForEachFeatures");
  if (!s.ok()) return s.status();
  s->BindInt(1, ToSql(feature_hash));
  while (true) {
    absl::StatusOr<bool> row = s->Step();
    if (!row.ok()) return row.status();
    if (!*row) return absl::OkStatus();
    const ViewRecord view = ReadView(*s);
    absl::StatusOr<core::Features> features =
        DecodeFeatures(s->ColumnBlob(kViewColumnCount + 2), s->ColumnBlob(kViewColumnCount + 3),
                       s->ColumnInt(kViewColumnCount), s->ColumnInt(kViewColumnCount + 1), view.id);
    if (!features.ok()) return features.status();
    if (absl::Status status = fn(view, *std::move(features)); !status.ok()) return status;
  }
}

absl::StatusOr<std::vector<uint64_t>> SqliteStore::ViewsWithoutFeatures(uint64_t feature_hash) {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  return QueryIds(**c, kViewsWithoutFeatures, "ViewsWithoutFeatures", ToSql(feature_hash));
}

absl::StatusOr<int64_t> SqliteStore::CreateModel(const ModelRecord& model) {
  static constexpr absl::string_view kOp = "CreateModel";
  if (model.tree.empty()) return absl::InvalidArgumentError("CreateModel: empty tree");
  // Hashing a tree of tens of MB takes tens of ms: done before taking the write lock.
  const std::string digest = Sha256Hex(model.tree);
  if (absl::AsciiStrToLower(model.sha256) != digest) {
    return absl::InvalidArgumentError(
        absl::StrCat("CreateModel: sha256 '", model.sha256, "' is not the tree's, ", digest));
  }
  const int64_t created_at = model.created_at_ms != 0 ? model.created_at_ms : NowMs();
  int64_t id = 0;
  absl::Status status = Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<Statement> s = c.Prepare(kInsertModel, kOp);
    if (!s.ok()) return s.status();
    s->BindText(1, model.parameters_json);
    s->BindInt(2, ToSql(model.feature_hash));
    s->BindText(3, digest);
    s->BindInt(4, created_at);
    s->BindBlob(5, model.calibration.data(), model.calibration.size());
    s->BindBlob(6, model.tree.data(), model.tree.size());
    if (absl::Status inserted = s->Run(); !inserted.ok()) return inserted;
    id = c.LastInsertRowid();
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  return id;
}

absl::Status SqliteStore::PutWords(int64_t model_id, const std::vector<ViewWords>& words) {
  static constexpr absl::string_view kOp = "PutWords";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status found = RequireModel(c, model_id, kOp); !found.ok()) return found;
    return InsertWords(c, model_id, words, kOp);
  });
}

absl::Status SqliteStore::ActivateModel(int64_t model_id, const std::vector<ViewWords>& catch_up) {
  static constexpr absl::string_view kOp = "ActivateModel";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status found = RequireModel(c, model_id, kOp); !found.ok()) return found;
    if (absl::Status put = InsertWords(c, model_id, catch_up, kOp); !put.ok()) return put;
    return RunWithId(c, kSetActiveModel, kOp, model_id);
  });
}

absl::Status SqliteStore::DeleteWordsBefore(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteWordsBefore";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status found = RequireModel(c, model_id, kOp); !found.ok()) return found;
    return RunWithId(c, kDeleteOlderWords, kOp, model_id);
  });
}

namespace {

// NOT_FOUND for an unknown model, FAILED_PRECONDITION for the active one.
absl::Status RequireInactiveModel(Connection& c, int64_t model_id, absl::string_view op) {
  if (absl::Status found = RequireModel(c, model_id, op); !found.ok()) return found;
  absl::StatusOr<bool> active = Exists(c, kModelIsActive, op, model_id);
  if (!active.ok()) return active.status();
  if (*active) {
    return absl::FailedPreconditionError(
        absl::StrCat(op, ": model ", model_id, " is the active model; it stays"));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status SqliteStore::DeleteModelWords(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteModelWords";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status s = RequireInactiveModel(c, model_id, kOp); !s.ok()) return s;
    return RunWithId(c, kDeleteModelWords, kOp, model_id);
  });
}

absl::Status SqliteStore::DeleteModel(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteModel";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status s = RequireInactiveModel(c, model_id, kOp); !s.ok()) return s;
    if (absl::Status w = RunWithId(c, kDeleteModelWords, kOp, model_id); !w.ok()) return w;
    return RunWithId(c, kDeleteModel, kOp, model_id);
  });
}

absl::StatusOr<int> SqliteStore::PruneModels(int keep_retired, bool never_activated) {
  static constexpr absl::string_view kOp = "PruneModels";
  if (keep_retired < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(kOp, ": keep_retired is ", keep_retired, ", must be >= 0"));
  }
  int deleted = 0;
  absl::Status s = Write(kOp, [&](Connection& c) -> absl::Status {
    deleted = 0;
    std::vector<int64_t> ids;
    {
      absl::StatusOr<Statement> q = c.Prepare(kModelsToPrune, kOp);
      if (!q.ok()) return q.status();
      q->BindInt(1, keep_retired);
      q->BindInt(2, never_activated ? 1 : 0);
      for (;;) {
        absl::StatusOr<bool> row = q->Step();
        if (!row.ok()) return row.status();
        if (!*row) break;
        ids.push_back(q->ColumnInt(0));
      }
    }
    for (int64_t id : ids) {
      if (absl::Status w = RunWithId(c, kDeleteModelWords, kOp, id); !w.ok()) return w;
      if (absl::Status m = RunWithId(c, kDeleteModel, kOp, id); !m.ok()) return m;
    }
    deleted = static_cast<int>(ids.size());
    return absl::OkStatus();
  });
  if (!s.ok()) return s;
  return deleted;
}

absl::Status SqliteStore::SetCalibration(int64_t model_id, const std::string& calibration) {
  static constexpr absl::string_view kOp = "SetCalibration";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    absl::StatusOr<Statement> s = c.Prepare(kSetCalibration, kOp);
    if (!s.ok()) return s.status();
    s->BindInt(1, model_id);
    s->BindBlob(2, calibration.data(), calibration.size());
    if (absl::Status updated = s->Run(); !updated.ok()) return updated;
    if (c.Changes() == 0)
      return absl::NotFoundError(absl::StrCat("SetCalibration: no model ", model_id));
    return absl::OkStatus();
  });
}

absl::StatusOr<std::optional<ModelRecord>> SqliteStore::LoadActiveModel() {
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Statement> s = (*c)->Prepare(kLoadActiveModel, "LoadActiveModel");
  if (!s.ok()) return s.status();
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  if (!*row) return std::optional<ModelRecord>();
  ModelRecord m;
  m.id = s->ColumnInt(0);
  m.parameters_json = s->ColumnText(1);
  m.feature_hash = FromSql(s->ColumnInt(2));
  m.sha256 = s->ColumnText(3);
  m.created_at_ms = s->ColumnInt(4);
  m.calibration = std::string(s->ColumnBlob(5));
  m.tree = std::string(s->ColumnBlob(6));
  m.active = true;
  // The tree is the largest blob and the one a bad sector would silently change.
  if (const std::string digest = Sha256Hex(m.tree); digest != m.sha256) {
    return absl::DataLossError(absl::StrCat("LoadActiveModel: tree of model ", m.id, " in ", path_,
                                            " has sha256 ", digest, ", its manifest says ",
                                            m.sha256));
  }
  return std::optional<ModelRecord>(std::move(m));
}

absl::Status SqliteStore::ForEachWords(
    int64_t model_id,
    const std::function<absl::Status(const ViewRecord&, std::vector<uint32_t>&&)>& fn) {
  static constexpr absl::string_view kOp = "ForEachWords";
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  if (absl::Status found = RequireModel(**c, model_id, kOp); !found.ok()) return found;
  std::unique_ptr<WordsPrefetch> prefetch;
  if (options_.prefetch_threads > 0) {
    absl::StatusOr<std::unique_ptr<WordsPrefetch>> started =
        WordsPrefetch::Start(**c, kPrefetchWords, model_id, options_.prefetch_threads,
                             options_.busy_timeout_ms, read_ahead_);
    // Without it the scan is slower, never different: its error is dropped (should the file be
    // at fault, the scan's own statement reports that).
    if (started.ok()) prefetch = *std::move(started);
  }
  // One statement, one read transaction (see ForEachFeatures). Rows come in view order from
  // the primary key (model_id, view_id) without a sort.
  absl::StatusOr<Statement> s = (*c)->Prepare(kForEachWords, kOp);
  if (!s.ok()) return s.status();
  s->BindInt(1, model_id);
  while (true) {
    absl::StatusOr<bool> row = s->Step();
    if (!row.ok()) return row.status();
    if (!*row) return absl::OkStatus();
    const ViewRecord view = ReadView(*s);
    if (prefetch) prefetch->Scanned(static_cast<int64_t>(view.id));
    absl::StatusOr<std::vector<uint32_t>> words =
        DecodeWords(s->ColumnBlob(kViewColumnCount), view.id, model_id);
    if (!words.ok()) return words.status();
    if (absl::Status status = fn(view, *std::move(words)); !status.ok()) return status;
  }
}

absl::StatusOr<std::vector<uint32_t>> SqliteStore::LoadWords(int64_t model_id, uint64_t view_id) {
  static constexpr absl::string_view kOp = "LoadWords";
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  absl::StatusOr<Statement> s = (*c)->Prepare(kLoadWords, kOp);
  if (!s.ok()) return s.status();
  s->BindInt(1, model_id);
  s->BindInt(2, ToSql(view_id));
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  if (!*row) {
    return absl::NotFoundError(
        absl::StrCat("LoadWords: view ", view_id, " has no words under model ", model_id));
  }
  return DecodeWords(s->ColumnBlob(0), view_id, model_id);
}

absl::StatusOr<std::vector<uint64_t>> SqliteStore::ViewsWithoutWords(int64_t model_id) {
  static constexpr absl::string_view kOp = "ViewsWithoutWords";
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  if (absl::Status found = RequireModel(**c, model_id, kOp); !found.ok()) return found;
  return QueryIds(**c, kViewsWithoutWords, kOp, model_id);
}

absl::StatusOr<std::string> WriterPragmaForTesting(Store& store, absl::string_view name) {
  auto* sqlite = dynamic_cast<SqliteStore*>(&store);
  if (sqlite == nullptr) return absl::InvalidArgumentError("not a SQLite store");
  if (name.empty() || name.find_first_not_of("abcdefghijklmnopqrstuvwxyz_") != name.npos) {
    return absl::InvalidArgumentError(absl::StrCat("pragma name '", name, "'"));
  }
  return sqlite->WriterPragma(name);
}

absl::Status SetReadAheadForTesting(Store& store, int64_t chunk_views, int64_t window_views,
                                    ReadAheadCounters* counters) {
  auto* sqlite = dynamic_cast<SqliteStore*>(&store);
  if (sqlite == nullptr) return absl::InvalidArgumentError("not a SQLite store");
  if (chunk_views < 1 || chunk_views > (int64_t{1} << 40) || window_views < 0 ||
      window_views > (int64_t{1} << 40)) {
    return absl::InvalidArgumentError(absl::StrCat("read-ahead chunk ", chunk_views, ", window ",
                                                   window_views,
                                                   ": must be in [1, 2^40] and [0, 2^40]"));
  }
  sqlite->SetReadAhead({chunk_views, window_views, counters});
  return absl::OkStatus();
}

}  // namespace internal

absl::StatusOr<std::unique_ptr<Store>> OpenSqliteStore(const std::string& path,
                                                       const SqliteOptions& options) {
  absl::StatusOr<std::unique_ptr<internal::SqliteStore>> store =
      internal::SqliteStore::Open(path, options);
  if (!store.ok()) return store.status();
  return std::unique_ptr<Store>(*std::move(store));
}

int SqliteSchemaVersion() { return internal::SqliteMigrations().back().version; }

}  // namespace odu::storage
