#include "pg_schema.h"

#include "absl/strings/str_cat.h"

namespace odu::storage::internal::pg {
namespace {

// Version 1: the SQLite store's tables (sqlite_schema.cc) in PostgreSQL's types, and the change
// log. STORAGE EXTERNAL: big bytea values are moved out of line but not compressed (pglz spends
// CPU on descriptors, words and JPEGs for nothing).
constexpr absl::string_view kSchemaV1 = R"sql(
CREATE TABLE objects(
  id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  label TEXT NOT NULL UNIQUE,
  created_at BIGINT NOT NULL
);
CREATE TABLE views(
  id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  object_id BIGINT NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
  request_id TEXT NOT NULL UNIQUE,
  source TEXT NOT NULL,
  robot_id TEXT NOT NULL,
  created_at BIGINT NOT NULL,
  width BIGINT NOT NULL,
  height BIGINT NOT NULL,
  num_keypoints BIGINT NOT NULL,
  image BYTEA NOT NULL
);
ALTER TABLE views ALTER COLUMN image SET STORAGE EXTERNAL;
CREATE INDEX views_by_object ON views(object_id);
CREATE TABLE features(
  view_id BIGINT NOT NULL REFERENCES views(id) ON DELETE CASCADE,
  feature_hash BIGINT NOT NULL,
  width BIGINT NOT NULL,
  height BIGINT NOT NULL,
  keypoints BYTEA NOT NULL,
  descriptors BYTEA NOT NULL,
  PRIMARY KEY(view_id, feature_hash)
);
ALTER TABLE features ALTER COLUMN keypoints SET STORAGE EXTERNAL;
ALTER TABLE features ALTER COLUMN descriptors SET STORAGE EXTERNAL;
CREATE INDEX features_by_hash ON features(feature_hash, view_id);
CREATE TABLE models(
  id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  parameters_json TEXT NOT NULL,
  feature_hash BIGINT NOT NULL,
  sha256 TEXT NOT NULL,
  created_at BIGINT NOT NULL,
  active SMALLINT NOT NULL DEFAULT 0 CHECK(active IN (0, 1)),
  calibration BYTEA NOT NULL,
  tree BYTEA NOT NULL
);
ALTER TABLE models ALTER COLUMN tree SET STORAGE EXTERNAL;
CREATE UNIQUE INDEX models_one_active ON models(active) WHERE active = 1;
CREATE TABLE words(
  model_id BIGINT NOT NULL REFERENCES models(id) ON DELETE CASCADE,
  view_id BIGINT NOT NULL REFERENCES views(id) ON DELETE CASCADE,
  words BYTEA NOT NULL,
  PRIMARY KEY(model_id, view_id)
);
ALTER TABLE words ALTER COLUMN words SET STORAGE EXTERNAL;
CREATE INDEX words_by_view ON words(view_id);
CREATE TABLE changes(
  seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  kind TEXT NOT NULL CHECK(kind IN ('view_added', 'view_deleted', 'model_activated')),
  view_id BIGINT,
  model_id BIGINT,
  at BIGINT NOT NULL
);
-- The highest seq trimmed from the log (changes older than a week): a replica that has not
-- seen it must reload instead of replaying.
CREATE TABLE changes_trimmed(
  upto BIGINT NOT NULL
);
INSERT INTO changes_trimmed(upto) VALUES (0);
-- The fleet-wide retrain lease (one row while a retrain runs).
CREATE TABLE retrain_lease(
  id INTEGER PRIMARY KEY CHECK(id = 1),
  owner TEXT NOT NULL,
  started_at BIGINT NOT NULL,
  expires_at BIGINT NOT NULL
);
CREATE TABLE probe(
  id INTEGER PRIMARY KEY,
  at BIGINT NOT NULL
);
)sql";

absl::StatusOr<int> ReadVersion(Connection& c) {
  absl::StatusOr<Result> has_table =
      c.Exec("SELECT to_regclass('schema_version') IS NOT NULL", "read schema version");
  if (!has_table.ok()) return has_table.status();
  if (has_table->Int(0, 0) == 0) {
    absl::StatusOr<Result> tables =
        c.Exec("SELECT COUNT(*) FROM pg_tables WHERE schemaname = current_schema()",
               "read schema version");
    if (!tables.ok()) return tables.status();
    if (tables->Int(0, 0) != 0) {
      return absl::FailedPreconditionError(
          absl::StrCat("PostgreSQL database has ", tables->Int(0, 0),
                       " tables but no schema_version: it is not an odufinder store"));
    }
    return 0;
  }
  absl::StatusOr<Result> rows = c.Exec("SELECT version FROM schema_version", "read schema version");
  if (!rows.ok()) return rows.status();
  if (rows->rows() != 1) {
    return absl::DataLossError(
        absl::StrCat("PostgreSQL: schema_version has ", rows->rows(), " rows, expected one"));
  }
  const int64_t version = rows->Int(0, 0);
  if (version < 0 || version > 1'000'000) {
    return absl::DataLossError(absl::StrCat("PostgreSQL: schema version ", version, " is invalid"));
  }
  return static_cast<int>(version);
}

}  // namespace

const std::vector<Migration>& Migrations() {
  static const std::vector<Migration>* const kSteps = new std::vector<Migration>{
      {1, kSchemaV1},
  };
  return *kSteps;
}

absl::Status Migrate(Connection& c, const std::vector<Migration>& steps) {
  for (size_t i = 0; i < steps.size(); ++i) {
    if (steps[i].version != static_cast<int>(i) + 1) {
      return absl::InternalError(absl::StrCat("migration step ", i, " produces version ",
                                              steps[i].version, ", expected ", i + 1));
    }
  }
  const int latest = static_cast<int>(steps.size());
  while (true) {
    if (absl::Status begun = c.ExecScript("BEGIN", "migrate schema"); !begun.ok()) return begun;
    absl::StatusOr<bool> done = [&]() -> absl::StatusOr<bool> {
      // Held to the end of the transaction; the version is read under it, as another server
      // may have migrated since we connected.
      if (absl::StatusOr<Result> locked = c.Exec("SELECT pg_advisory_xact_lock($1)",
                                                 Params().Int(kMigrationLockKey), "migrate schema");
          !locked.ok()) {
        return locked.status();
      }
      absl::StatusOr<int> version = ReadVersion(c);
      if (!version.ok()) return version.status();
      if (*version > latest) {
        return absl::FailedPreconditionError(
            absl::StrCat("PostgreSQL database has schema version ", *version,
                         ", newer than this build's ", latest, "; open it with a newer odufinder"));
      }
      if (*version == latest) return true;
      const Migration& step = steps[static_cast<size_t>(*version)];
      const std::string op = absl::StrCat("migrate schema to version ", step.version);
      if (absl::Status applied = c.ExecScript(step.sql, op); !applied.ok()) return applied;
      if (absl::Status set = c.ExecScript(
              absl::StrCat("CREATE TABLE IF NOT EXISTS schema_version(version INTEGER NOT NULL);"
                           "DELETE FROM schema_version;"
                           "INSERT INTO schema_version(version) VALUES (",
                           step.version, ");"),
              op);
          !set.ok()) {
        return set;
      }
      return step.version == latest;
    }();
    if (!done.ok()) {
      (void)c.ExecScript("ROLLBACK", "migrate schema");
      return done.status();
    }
    if (absl::Status committed = c.ExecScript("COMMIT", "migrate schema"); !committed.ok()) {
      return committed;
    }
    if (*done) return absl::OkStatus();
  }
}

}  // namespace odu::storage::internal::pg
