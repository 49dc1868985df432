#include "sqlite_schema.h"

#include "absl/strings/str_cat.h"

namespace odu::storage::internal {
namespace {

// Version 1, as described in sqlite_store.h. Big blobs come last in their rows: SQLite reads a
// row's columns in order, so reading the small ones never touches the blob's overflow pages.
// AUTOINCREMENT: ids are never reused after a delete, so an id held by a client or an
// in-memory index never comes to name another row.
constexpr absl::string_view kSchemaV1 = R"sql(
CREATE TABLE objects(
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  label TEXT NOT NULL UNIQUE,
  created_at INTEGER NOT NULL
);
CREATE TABLE views(
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  object_id INTEGER NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
  request_id TEXT NOT NULL UNIQUE,
  source TEXT NOT NULL,
  robot_id TEXT NOT NULL,
  created_at INTEGER NOT NULL,
  width INTEGER NOT NULL,
  height INTEGER NOT NULL,
  num_keypoints INTEGER NOT NULL,
  image BLOB NOT NULL
);
CREATE INDEX views_by_object ON views(object_id);
CREATE TABLE features(
  view_id INTEGER NOT NULL REFERENCES views(id) ON DELETE CASCADE,
  feature_hash INTEGER NOT NULL,
  width INTEGER NOT NULL,
  height INTEGER NOT NULL,
  keypoints BLOB NOT NULL,
  descriptors BLOB NOT NULL,
  PRIMARY KEY(view_id, feature_hash)
);
CREATE INDEX features_by_hash ON features(feature_hash, view_id);
CREATE TABLE models(
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  parameters_json TEXT NOT NULL,
  feature_hash INTEGER NOT NULL,
  sha256 TEXT NOT NULL,
  created_at INTEGER NOT NULL,
  active INTEGER NOT NULL DEFAULT 0 CHECK(active IN (0, 1)),
  calibration BLOB NOT NULL,
  tree BLOB NOT NULL
);
CREATE UNIQUE INDEX models_one_active ON models(active) WHERE active = 1;
CREATE TABLE words(
  model_id INTEGER NOT NULL REFERENCES models(id) ON DELETE CASCADE,
  view_id INTEGER NOT NULL REFERENCES views(id) ON DELETE CASCADE,
  words BLOB NOT NULL,
  PRIMARY KEY(model_id, view_id)
);
-- Deleting a view cascades to its words; without this each delete would scan the table.
CREATE INDEX words_by_view ON words(view_id);
)sql";

absl::StatusOr<int64_t> QueryInt(Connection& connection, absl::string_view sql,
                                 absl::string_view op) {
  absl::StatusOr<Statement> stmt = connection.Prepare(sql, op);
  if (!stmt.ok()) return stmt.status();
  absl::StatusOr<bool> row = stmt->Step();
  if (!row.ok()) return row.status();
  if (!*row) return absl::InternalError(absl::StrCat(op, ": no row"));
  return stmt->ColumnInt(0);
}

}  // namespace

const std::vector<Migration>& SqliteMigrations() {
  static const std::vector<Migration>* const kSteps = new std::vector<Migration>{
      {1, kSchemaV1},
  };
  return *kSteps;
}

absl::StatusOr<int> ReadSchemaVersion(Connection& connection) {
  absl::StatusOr<int64_t> has_version_table = QueryInt(
      connection,
      "SELECT COUNT(*) FROM sqlite_schema WHERE type = 'table' AND name = 'schema_version'",
      "read schema version");
  if (!has_version_table.ok()) return has_version_table.status();
  if (*has_version_table == 0) {
    absl::StatusOr<int64_t> tables = QueryInt(
        connection,
        "SELECT COUNT(*) FROM sqlite_schema WHERE type = 'table' AND name NOT LIKE 'sqlite_%'",
        "read schema version");
    if (!tables.ok()) return tables.status();
    if (*tables != 0) {
      return absl::FailedPreconditionError(
          absl::StrCat("database ", connection.path(), " has ", *tables,
                       " tables but no schema_version: it is not an odufinder store"));
    }
    return 0;
  }
  absl::StatusOr<Statement> stmt =
      connection.Prepare("SELECT version FROM schema_version", "read schema version");
  if (!stmt.ok()) return stmt.status();
  int rows = 0;
  int64_t version = 0;
  while (true) {
    absl::StatusOr<bool> row = stmt->Step();
    if (!row.ok()) return row.status();
    if (!*row) break;
    version = stmt->ColumnInt(0);
    ++rows;
  }
  if (rows > 1) {
    return absl::DataLossError(absl::StrCat("database ", connection.path(), ": schema_version has ",
                                            rows, " rows, expected one"));
  }
  if (version < 0 || version > 1'000'000) {
    return absl::DataLossError(
        absl::StrCat("database ", connection.path(), ": schema version ", version, " is invalid"));
  }
  return static_cast<int>(version);
}

absl::Status Migrate(Connection& connection, const std::vector<Migration>& steps) {
  for (size_t i = 0; i < steps.size(); ++i) {
    if (steps[i].version != static_cast<int>(i) + 1) {
      return absl::InternalError(absl::StrCat("migration step ", i, " produces version ",
                                              steps[i].version, ", expected ", i + 1));
    }
  }
  const int latest = static_cast<int>(steps.size());
  while (true) {
    // The version is read inside the write transaction: another process may have migrated
    // between our open and now.
    if (absl::Status begun = connection.BeginImmediate("migrate schema"); !begun.ok()) {
      return begun;
    }
    // True when this transaction ends at the latest version.
    absl::StatusOr<bool> done = [&]() -> absl::StatusOr<bool> {
      absl::StatusOr<int> version = ReadSchemaVersion(connection);
      if (!version.ok()) return version.status();
      if (*version > latest) {
        return absl::FailedPreconditionError(absl::StrCat(
            "database ", connection.path(), " has schema version ", *version,
            ", newer than this build's version ", latest, "; open it with a newer odufinder"));
      }
      if (*version == latest) return true;
      const Migration& step = steps[static_cast<size_t>(*version)];
      const std::string op = absl::StrCat("migrate schema to version ", step.version);
      if (absl::Status applied = connection.Exec(std::string(step.sql), op); !applied.ok()) {
        return applied;
      }
      // The version table belongs to this mechanism, not to any step.
      if (absl::Status cleared =
              connection.Exec("CREATE TABLE IF NOT EXISTS schema_version(version INTEGER NOT NULL);"
                              "DELETE FROM schema_version;",
                              op);
          !cleared.ok()) {
        return cleared;
      }
      absl::StatusOr<Statement> set =
          connection.Prepare("INSERT INTO schema_version(version) VALUES (?1)", "migrate schema");
      if (!set.ok()) return set.status();
      set->BindInt(1, step.version);
      if (absl::Status written = set->Run(); !written.ok()) return written;
      return step.version == latest;
    }();
    if (!done.ok()) {
      connection.Rollback();
      return done.status();
    }
    if (absl::Status committed = connection.Commit("migrate schema"); !committed.ok()) {
      connection.Rollback();
      return committed;
    }
    if (*done) return absl::OkStatus();
  }
}

}  // namespace odu::storage::internal
