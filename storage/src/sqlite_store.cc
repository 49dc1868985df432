#include "odu/storage/sqlite_store.h"

#include <fcntl.h>
#include <sqlite3.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstring>
#include <filesystem>
#include <memory>
#include <optional>
#include <system_error>
#include <utility>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/functional/function_ref.h"
#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "blob_codec.h"
#include "odu/core/mutex.h"
#include "odu/storage/sha256.h"
#include "read_pool.h"
#include "sqlite_connection.h"
#include "sqlite_schema.h"
#include "sqlite_store_testing.h"
#include "words_prefetch.h"

namespace odu::storage {
namespace {

using internal::Connection;
using internal::DecodeFeatures;
using internal::DecodeWords;
using internal::DescriptorBlob;
using internal::Le32Blob;
using internal::ReadAheadGeometry;
using internal::ReadPool;
using internal::Statement;
using internal::ValidateFeatures;
using internal::WordsPrefetch;

int64_t NowMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

// SQLite integers are signed 64-bit; ids and hashes are stored bit for bit.
int64_t ToSql(uint64_t v) { return static_cast<int64_t>(v); }
uint64_t FromSql(int64_t v) { return static_cast<uint64_t>(v); }

// ---------------------------------------------------------------------------------------------
// Statements. Every one is a literal, prepared once per connection (Connection::Prepare).

// The columns of a ViewRecord, read by ReadView at column 0 onwards.
#define ODU_VIEW_COLUMNS                                                                \
  "v.id, v.object_id, o.label, v.request_id, v.source, v.robot_id, v.width, v.height, " \
  "v.num_keypoints, v.created_at"
constexpr int kViewColumnCount = 10;

constexpr absl::string_view kSelectViewByRequest =
    "SELECT " ODU_VIEW_COLUMNS
    " FROM views v JOIN objects o ON o.id = v.object_id WHERE v.request_id = ?1";
constexpr absl::string_view kSelectViewById =
    "SELECT " ODU_VIEW_COLUMNS " FROM views v JOIN objects o ON o.id = v.object_id WHERE v.id = ?1";
constexpr absl::string_view kSelectViewsByObject =
    "SELECT " ODU_VIEW_COLUMNS
    " FROM views v JOIN objects o ON o.id = v.object_id WHERE v.object_id = ?1 ORDER BY v.id";
constexpr absl::string_view kForEachFeatures =
    "SELECT " ODU_VIEW_COLUMNS
    ", f.width, f.height, f.keypoints, f.descriptors FROM features f"
    " JOIN views v ON v.id = f.view_id JOIN objects o ON o.id = v.object_id"
    " WHERE f.feature_hash = ?1 ORDER BY f.view_id";
constexpr absl::string_view kForEachWords =
    "SELECT " ODU_VIEW_COLUMNS
    ", w.words FROM words w JOIN views v ON v.id = w.view_id JOIN objects o ON o.id = v.object_id"
    " WHERE w.model_id = ?1 ORDER BY w.view_id";
// ForEachWords's read-ahead (words_prefetch.h): the same rows, a range of view ids at a time;
// beside kForEachWords so that the two stay alike and read the same pages.
constexpr absl::string_view kPrefetchWords =
    "SELECT " ODU_VIEW_COLUMNS
    ", w.words FROM words w JOIN views v ON v.id = w.view_id JOIN objects o ON o.id = v.object_id"
    " WHERE w.model_id = ?1 AND w.view_id BETWEEN ?2 AND ?3";
#undef ODU_VIEW_COLUMNS

constexpr absl::string_view kSelectObjectByLabel =
    "SELECT o.id, o.label, o.created_at,"
    " (SELECT COUNT(*) FROM views v WHERE v.object_id = o.id) FROM objects o WHERE o.label = ?1";
constexpr absl::string_view kListObjects =
    "SELECT o.id, o.label, o.created_at,"
    " (SELECT COUNT(*) FROM views v WHERE v.object_id = o.id) FROM objects o ORDER BY o.label";

constexpr absl::string_view kModelExists = "SELECT 1 FROM models WHERE id = ?1";
constexpr absl::string_view kViewExists = "SELECT 1 FROM views WHERE id = ?1";
constexpr absl::string_view kObjectIdByLabel = "SELECT id FROM objects WHERE label = ?1";
constexpr absl::string_view kInsertObject =
    "INSERT INTO objects(label, created_at) VALUES (?1, ?2)";
constexpr absl::string_view kInsertView =
    "INSERT INTO views(object_id, request_id, source, robot_id, created_at, width, height,"
    " num_keypoints, image) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)";
constexpr absl::string_view kPutFeatures =
    "INSERT OR REPLACE INTO features(view_id, feature_hash, width, height, keypoints,"
    " descriptors) VALUES (?1, ?2, ?3, ?4, ?5, ?6)";
constexpr absl::string_view kPutWords =
    "INSERT OR REPLACE INTO words(model_id, view_id, words) VALUES (?1, ?2, ?3)";
constexpr absl::string_view kObjectOfView = "SELECT object_id FROM views WHERE id = ?1";
constexpr absl::string_view kDeleteView = "DELETE FROM views WHERE id = ?1";
constexpr absl::string_view kObjectHasViews =
    "SELECT EXISTS(SELECT 1 FROM views WHERE object_id = ?1)";
constexpr absl::string_view kDeleteObject = "DELETE FROM objects WHERE id = ?1";
constexpr absl::string_view kViewIdsOfObject =
    "SELECT id FROM views WHERE object_id = ?1 ORDER BY id";
constexpr absl::string_view kCountViews = "SELECT COUNT(*) FROM views";
constexpr absl::string_view kCountObjects = "SELECT COUNT(*) FROM objects";
constexpr absl::string_view kLoadImage = "SELECT image FROM views WHERE id = ?1";
constexpr absl::string_view kLoadWords =
    "SELECT words FROM words WHERE model_id = ?1 AND view_id = ?2";
constexpr absl::string_view kLoadFeatures =
    "SELECT width, height, keypoints, descriptors FROM features"
    " WHERE view_id = ?1 AND feature_hash = ?2";
// The view ids come from the small views_by_object index, not from the views table, whose
// leaf pages also hold the start of each image: at start-up that is 8 ms instead of 200 ms for
// 10 k views with 100 kB images (page cache dropped). The sort of the ids costs nothing.
constexpr absl::string_view kViewsWithoutFeatures =
    "SELECT v.id FROM views v INDEXED BY views_by_object"
    " WHERE v.id NOT IN (SELECT view_id FROM features WHERE feature_hash = ?1) ORDER BY v.id";
constexpr absl::string_view kViewsWithoutWords =
    "SELECT v.id FROM views v INDEXED BY views_by_object"
    " WHERE v.id NOT IN (SELECT view_id FROM words WHERE model_id = ?1) ORDER BY v.id";
constexpr absl::string_view kInsertModel =
    "INSERT INTO models(parameters_json, feature_hash, sha256, created_at, active, calibration,"
    " tree) VALUES (?1, ?2, ?3, ?4, 0, ?5, ?6)";
constexpr absl::string_view kSetActiveModel =
    "UPDATE models SET active = (id = ?1) WHERE active != (id = ?1)";
constexpr absl::string_view kDeleteOlderWords = "DELETE FROM words WHERE model_id < ?1";
constexpr absl::string_view kDeleteModelWords = "DELETE FROM words WHERE model_id = ?1";
constexpr absl::string_view kModelIsActive = "SELECT 1 FROM models WHERE id = ?1 AND active = 1";
constexpr absl::string_view kSetCalibration = "UPDATE models SET calibration = ?2 WHERE id = ?1";
constexpr absl::string_view kLoadActiveModel =
    "SELECT id, parameters_json, feature_hash, sha256, created_at, calibration, tree"
    " FROM models WHERE active = 1";
constexpr absl::string_view kCheckpoint = "PRAGMA wal_checkpoint(TRUNCATE)";
constexpr absl::string_view kIntegrityCheck = "PRAGMA integrity_check";
constexpr absl::string_view kForeignKeyCheck = "PRAGMA foreign_key_check";

ViewRecord ReadView(const Statement& s) {
  ViewRecord v;
  v.id = FromSql(s.ColumnInt(0));
  v.object_id = FromSql(s.ColumnInt(1));
  v.label = s.ColumnText(2);
  v.request_id = s.ColumnText(3);
  v.source = s.ColumnText(4);
  v.robot_id = s.ColumnText(5);
  v.image_width = static_cast<int>(s.ColumnInt(6));
  v.image_height = static_cast<int>(s.ColumnInt(7));
  v.num_keypoints = static_cast<int>(s.ColumnInt(8));
  v.created_at_ms = s.ColumnInt(9);
  return v;
}

ObjectRecord ReadObject(const Statement& s) {
  ObjectRecord o;
  o.id = FromSql(s.ColumnInt(0));
  o.label = s.ColumnText(1);
  o.created_at_ms = s.ColumnInt(2);
  o.num_views = FromSql(s.ColumnInt(3));
  return o;
}

// Runs a one-row, one-column integer query; `fallback` when it returns no row.
absl::StatusOr<int64_t> QueryInt(Connection& c, absl::string_view sql, absl::string_view op,
                                 std::optional<int64_t> bind1, int64_t fallback) {
  absl::StatusOr<Statement> s = c.Prepare(sql, op);
  if (!s.ok()) return s.status();
  if (bind1.has_value()) s->BindInt(1, *bind1);
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  return *row ? s->ColumnInt(0) : fallback;
}

// Runs a statement without result rows whose only parameter is `id`.
absl::Status RunWithId(Connection& c, absl::string_view sql, absl::string_view op, int64_t id) {
  absl::StatusOr<Statement> s = c.Prepare(sql, op);
  if (!s.ok()) return s.status();
  s->BindInt(1, id);
  return s->Run();
}

absl::StatusOr<bool> Exists(Connection& c, absl::string_view sql, absl::string_view op,
                            int64_t id) {
  absl::StatusOr<int64_t> found = QueryInt(c, sql, op, id, 0);
  if (!found.ok()) return found.status();
  return *found != 0;
}

absl::Status RequireModel(Connection& c, int64_t model_id, absl::string_view op) {
  absl::StatusOr<bool> found = Exists(c, kModelExists, op, model_id);
  if (!found.ok()) return found.status();
  if (!*found) return absl::NotFoundError(absl::StrCat(op, ": no model ", model_id));
  return absl::OkStatus();
}

absl::StatusOr<std::vector<uint64_t>> QueryIds(Connection& c, absl::string_view sql,
                                               absl::string_view op, int64_t bind1) {
  absl::StatusOr<Statement> s = c.Prepare(sql, op);
  if (!s.ok()) return s.status();
  s->BindInt(1, bind1);
  std::vector<uint64_t> ids;
  while (true) {
    absl::StatusOr<bool> row = s->Step();
    if (!row.ok()) return row.status();
    if (!*row) return ids;
    ids.push_back(FromSql(s->ColumnInt(0)));
  }
}

absl::Status InsertFeatures(Connection& c, uint64_t view_id, uint64_t feature_hash,
                            const core::Features& features, absl::string_view op) {
  absl::StatusOr<Statement> s = c.Prepare(kPutFeatures, op);
  if (!s.ok()) return s.status();
  const Le32Blob keypoints(features.keypoints.data(), 5 * features.keypoints.size());
  const DescriptorBlob descriptors(features.descriptors);
  s->BindInt(1, ToSql(view_id));
  s->BindInt(2, ToSql(feature_hash));
  s->BindInt(3, features.image_width);
  s->BindInt(4, features.image_height);
  s->BindBlob(5, keypoints.data(), keypoints.size());
  s->BindBlob(6, descriptors.data(), descriptors.size());
  return s->Run();
}

// Writes (replaces) words rows; NOT_FOUND naming the view when one is unknown (the foreign key
// refuses the row, which costs no extra lookup).
absl::Status InsertWords(Connection& c, int64_t model_id, const std::vector<Store::ViewWords>& rows,
                         absl::string_view op) {
  for (const Store::ViewWords& row : rows) {
    absl::StatusOr<Statement> s = c.Prepare(kPutWords, op);
    if (!s.ok()) return s.status();
    const Le32Blob words(row.words.data(), row.words.size());
    s->BindInt(1, model_id);
    s->BindInt(2, ToSql(row.view_id));
    s->BindBlob(3, words.data(), words.size());
    if (absl::Status status = s->Run(); !status.ok()) {
      if (c.LastErrorCode() == SQLITE_CONSTRAINT_FOREIGNKEY) {
        return absl::NotFoundError(absl::StrCat(op, ": no view ", row.view_id));
      }
      return status;
    }
  }
  return absl::OkStatus();
}

class SqliteStore final : public Store {
 public:
  static absl::StatusOr<std::unique_ptr<SqliteStore>> Open(const std::string& path,
                                                           const SqliteOptions& options);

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
  absl::StatusOr<std::vector<uint32_t>> LoadWords(int64_t model_id, uint64_t view_id) override;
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
  absl::Status SetCalibration(int64_t model_id, const std::string& calibration) override;
  absl::StatusOr<std::optional<ModelRecord>> LoadActiveModel() override;
  absl::Status ForEachWords(
      int64_t model_id,
      const std::function<absl::Status(const ViewRecord&, std::vector<uint32_t>&&)>& fn) override;
  absl::StatusOr<std::vector<uint64_t>> ViewsWithoutWords(int64_t model_id) override;
  absl::Status Backup(const std::string& path) override;
  absl::Status Checkpoint() override;
  absl::StatusOr<std::string> IntegrityCheck() override;

  absl::StatusOr<std::string> WriterPragma(absl::string_view name);
  void SetReadAhead(const ReadAheadGeometry& geometry) { read_ahead_ = geometry; }

 private:
  SqliteStore(std::string path, const SqliteOptions& options, std::unique_ptr<Connection> writer)
      : path_(std::move(path)),
        options_(options),
        writer_(std::move(writer)),
        readers_(path_, static_cast<size_t>(options.read_connections), options.busy_timeout_ms) {}

  // Runs `body` on the write connection in one BEGIN IMMEDIATE transaction, committed when it
  // returns OK and rolled back otherwise.
  absl::Status Write(absl::string_view op, absl::FunctionRef<absl::Status(Connection&)> body);

  const std::string path_;
  const SqliteOptions options_;
  core::Mutex write_mu_;
  // Declared before readers_ so that it closes last: the last connection to close checkpoints
  // and removes the WAL, which read-only connections cannot.
  std::unique_ptr<Connection> writer_ ABSL_GUARDED_BY(write_mu_);
  ReadPool readers_;
  ReadAheadGeometry read_ahead_;  // fixed but for tests
};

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
    if (absl::Status valid = ValidateFeatures(view.features, kOp); !valid.ok()) return valid;
    if (view.model_id == 0 && !view.words.empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat("AddView: ", view.words.size(), " words but no model_id"));
    }
    if (view.model_id != 0) {
      if (view.words.size() != view.features.keypoints.size()) {
        return absl::InvalidArgumentError(absl::StrCat(
            "AddView: ", view.words.size(), " words for ", view.features.size(), " keypoints"));
      }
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

    ViewRecord& v = result.view;
    v.id = view_id;
    v.object_id = FromSql(object_id);
    v.label = view.label;
    v.request_id = view.request_id;
    v.source = view.source;
    v.robot_id = view.robot_id;
    v.image_width = view.features.image_width;
    v.image_height = view.features.image_height;
    v.num_keypoints = static_cast<int>(view.features.size());
    v.created_at_ms = created_at;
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

absl::Status SqliteStore::DeleteModelWords(int64_t model_id) {
  static constexpr absl::string_view kOp = "DeleteModelWords";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    if (absl::Status found = RequireModel(c, model_id, kOp); !found.ok()) return found;
    absl::StatusOr<bool> active = Exists(c, kModelIsActive, kOp, model_id);
    if (!active.ok()) return active.status();
    if (*active) {
      return absl::FailedPreconditionError(
          absl::StrCat(kOp, ": model ", model_id, " is the active model; its words stay"));
    }
    return RunWithId(c, kDeleteModelWords, kOp, model_id);
  });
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

// Makes a rename in `dir` durable.
absl::Status SyncDirectory(const std::filesystem::path& dir) {
  const int fd = ::open(dir.empty() ? "." : dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd < 0) {
    return absl::UnavailableError(
        absl::StrCat("Backup: open directory ", dir.string(), ": ", std::strerror(errno)));
  }
  const int rc = ::fsync(fd);
  const int fsync_errno = errno;
  ::close(fd);
  if (rc != 0) {
    return absl::UnavailableError(
        absl::StrCat("Backup: fsync directory ", dir.string(), ": ", std::strerror(fsync_errno)));
  }
  return absl::OkStatus();
}

absl::Status SqliteStore::Backup(const std::string& path) {
  if (path.empty()) return absl::InvalidArgumentError("Backup: empty path");
  std::error_code ec;
  if (std::filesystem::equivalent(path, path_, ec)) {
    return absl::InvalidArgumentError(absl::StrCat("Backup: ", path, " is the database itself"));
  }
  // Written beside the target and renamed over it at the end: `path` is either the previous
  // backup or a complete new one, never half of one.
  const std::string partial = path + ".partial";
  for (const char* suffix : {"", "-journal", "-wal", "-shm"}) {
    std::filesystem::remove(partial + suffix, ec);  // leftovers of a crashed backup
  }
  absl::Status status = [&]() -> absl::Status {
    // A connection of its own: the copy holds one read transaction from start to end, which in
    // WAL mode pins a snapshot while writers carry on.
    absl::StatusOr<std::unique_ptr<Connection>> source =
        Connection::Open(path_, /*read_only=*/true, options_.busy_timeout_ms);
    if (!source.ok()) return source.status();
    absl::StatusOr<std::unique_ptr<Connection>> dest =
        Connection::Open(partial, /*read_only=*/false, options_.busy_timeout_ms);
    if (!dest.ok()) return dest.status();
    if (absl::Status set = (*dest)->Exec("PRAGMA synchronous = FULL", "Backup: set synchronous");
        !set.ok()) {
      return set;
    }
    sqlite3_backup* backup = sqlite3_backup_init((*dest)->db(), "main", (*source)->db(), "main");
    if (backup == nullptr) {
      return (*dest)->Error(sqlite3_extended_errcode((*dest)->db()), "Backup: start");
    }
    // -1: every page in one step, hence one snapshot; stepping in chunks would restart
    // whenever another connection writes in between.
    const int step_rc = sqlite3_backup_step(backup, -1);
    const int finish_rc = sqlite3_backup_finish(backup);
    if (step_rc != SQLITE_DONE) return (*dest)->Error(step_rc, "Backup: copy");
    if (finish_rc != SQLITE_OK) return (*dest)->Error(finish_rc, "Backup: finish");
    return absl::OkStatus();
  }();
  if (!status.ok()) {
    std::filesystem::remove(partial, ec);
    return status;
  }
  std::filesystem::rename(partial, path, ec);
  if (ec) {
    std::filesystem::remove(partial, ec);
    return absl::UnavailableError(
        absl::StrCat("Backup: rename ", partial, " to ", path, ": ", ec.message()));
  }
  return SyncDirectory(std::filesystem::path(path).parent_path());
}

absl::Status SqliteStore::Checkpoint() {
  core::MutexLock lock(&write_mu_);
  absl::StatusOr<Statement> s = writer_->Prepare(kCheckpoint, "Checkpoint");
  if (!s.ok()) return s.status();
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  // Columns: busy, WAL frames, frames checkpointed. Busy means a reader still needed older
  // frames when busy_timeout ran out.
  if (*row && s->ColumnInt(0) != 0) {
    return absl::UnavailableError(absl::StrCat("Checkpoint: readers of ", path_,
                                               " kept the WAL busy; ", s->ColumnInt(2), " of ",
                                               s->ColumnInt(1), " frames moved"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::string> SqliteStore::IntegrityCheck() {
  static constexpr absl::string_view kOp = "IntegrityCheck";
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  std::vector<std::string> problems;
  {
    absl::StatusOr<Statement> s = (*c)->Prepare(kIntegrityCheck, kOp);
    if (!s.ok()) return s.status();
    while (true) {
      absl::StatusOr<bool> row = s->Step();
      if (!row.ok()) return row.status();
      if (!*row) break;
      std::string line = s->ColumnText(0);
      if (line != "ok") problems.push_back(std::move(line));
    }
  }
  // integrity_check leaves foreign keys out; the cascades rely on them.
  {
    absl::StatusOr<Statement> s = (*c)->Prepare(kForeignKeyCheck, kOp);
    if (!s.ok()) return s.status();
    while (true) {
      absl::StatusOr<bool> row = s->Step();
      if (!row.ok()) return row.status();
      if (!*row) break;
      problems.push_back(absl::StrCat("foreign key: row ", s->ColumnInt(1), " of ",
                                      s->ColumnText(0), " refers to a missing row of ",
                                      s->ColumnText(2)));
    }
  }
  if (problems.empty()) return std::string("ok");
  return absl::StrJoin(problems, "\n");
}

absl::StatusOr<std::string> SqliteStore::WriterPragma(absl::string_view name) {
  core::MutexLock lock(&write_mu_);
  return writer_->QueryText(absl::StrCat("PRAGMA ", name), "WriterPragma");
}

}  // namespace

absl::StatusOr<std::unique_ptr<Store>> OpenSqliteStore(const std::string& path,
                                                       const SqliteOptions& options) {
  absl::StatusOr<std::unique_ptr<SqliteStore>> store = SqliteStore::Open(path, options);
  if (!store.ok()) return store.status();
  return std::unique_ptr<Store>(*std::move(store));
}

int SqliteSchemaVersion() { return internal::SqliteMigrations().back().version; }

namespace internal {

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
}  // namespace odu::storage
