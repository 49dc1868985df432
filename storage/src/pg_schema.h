// The PostgreSQL store's schema and its migrations (postgres_store.h). Private to odu_storage.
#pragma once

#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/string_view.h"
#include "pg_connection.h"

namespace odu::storage::internal::pg {

struct Migration {
  int version;            // the version the database has after this step
  absl::string_view sql;  // the step's DDL, run in the migration's transaction
};

const std::vector<Migration>& Migrations();

// Brings the database to the last step of `steps` in one transaction per step, under an
// advisory lock (several servers may open the database at once). FAILED_PRECONDITION for a
// version newer than `steps` knows or for a database with tables but no schema_version.
absl::Status Migrate(Connection& c, const std::vector<Migration>& steps);

// The advisory lock keys (pg_advisory_xact_lock): the store's one writer and the migration.
inline constexpr int64_t kWriteLockKey = 0x6f64750001;      // "odu" 1
inline constexpr int64_t kMigrationLockKey = 0x6f64750002;  // "odu" 2

}  // namespace odu::storage::internal::pg
