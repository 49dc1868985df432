// The schema of the SQLite store as a list of forward migrations, and the code that applies
// them on open. Private to odu_storage.
//
// A database's version is the single row of table schema_version; a database without that
// table and without any other table is version 0 (a new, empty file). Step k takes version k-1
// to k; steps are never edited once released, a change of schema is a new step.
#pragma once

#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "sqlite_connection.h"

namespace odu::storage::internal {

struct Migration {
  int version = 0;        // the version this step produces; steps are 1, 2, 3, ... in order
  absl::string_view sql;  // statements taking version - 1 to `version` (no parameters)
};

// This build's steps; the last one's version is SqliteSchemaVersion().
const std::vector<Migration>& SqliteMigrations();

// Brings the database of `connection` (a writable one) to the last version of `steps`, one
// transaction (BEGIN IMMEDIATE) per step, so that a failed step leaves the previous version and
// two processes opening a new file at once do not both create it.
// FAILED_PRECONDITION when the database is newer than `steps` (naming both versions) or holds
// tables but no schema_version (not ours); DATA_LOSS when the file is not a database.
absl::Status Migrate(Connection& connection, const std::vector<Migration>& steps);

// The database's schema version (0 for an empty one), read on `connection`.
absl::StatusOr<int> ReadSchemaVersion(Connection& connection);

}  // namespace odu::storage::internal
