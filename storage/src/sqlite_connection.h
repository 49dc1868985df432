// A thin layer over one sqlite3 connection: opening with our settings, a per-connection cache of
// prepared statements, and SQLite result codes turned into absl::Status with the operation, the
// database path and SQLite's own message. Private to odu_storage.
//
// Thread safety: a Connection and its statements belong to one thread at a time (the store
// hands them out behind a mutex or from a pool); connections are opened SQLITE_OPEN_NOMUTEX.
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <unordered_map>
#include <utility>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

struct sqlite3;
struct sqlite3_stmt;

namespace odu::storage::internal {

// The absl code for an SQLite (extended) result code: BUSY/LOCKED/IOERR/CANTOPEN -> UNAVAILABLE
// (worth a retry), CORRUPT/NOTADB -> DATA_LOSS, FULL/NOMEM -> RESOURCE_EXHAUSTED,
// TOOBIG -> INVALID_ARGUMENT, the rest INTERNAL.
absl::StatusCode StatusCodeForSqlite(int rc);

class Connection;

// A prepared statement borrowed from a Connection's cache for one use. Destroying it resets the
// statement and clears its bindings, which also ends the implicit read transaction of a
// SELECT; so keep it no longer than the rows are needed.
class Statement {
 public:
  Statement(Statement&& other) noexcept;
  Statement& operator=(Statement&&) = delete;
  Statement(const Statement&) = delete;
  Statement& operator=(const Statement&) = delete;
  ~Statement();

  // Parameters are 1-based, as in SQLite. A failed bind is reported by the next Step / Run.
  void BindInt(int index, int64_t value);
  // Copied by SQLite.
  void BindText(int index, absl::string_view value);
  // Not copied: `data` must stay valid until the statement is stepped to completion (our
  // blobs are up to a few hundred kB per row, and copying each costs measurable time).
  // An empty blob is stored as a zero-length blob, not NULL.
  void BindBlob(int index, const void* data, size_t size);

  // Advances to the next row: true when a row is ready, false when the statement is done.
  absl::StatusOr<bool> Step();
  // Steps to completion, ignoring rows (INSERT, UPDATE, DELETE, PRAGMA with a result).
  absl::Status Run();

  int64_t ColumnInt(int column) const;  // 0-based
  bool ColumnNull(int column) const;
  std::string ColumnText(int column) const;
  // Valid until the next Step or the statement's destruction.
  absl::string_view ColumnBlob(int column) const;

 private:
  friend class Connection;
  Statement(Connection* connection, sqlite3_stmt* stmt, bool* in_use, absl::string_view op);

  Connection* connection_;
  sqlite3_stmt* stmt_;
  // The cache slot's flag; nullptr for a statement prepared outside the cache (then owned).
  bool* in_use_;
  absl::string_view op_;
  int bind_error_ = 0;  // the first failed bind's result code
};

class Connection {
 public:
  // Opens `path` with our settings: extended result codes, busy_timeout, NOMUTEX. Writable
  // connections create the file when absent; read-only ones need it to exist. Does not touch
  // the file's content yet (SQLite reads the header at the first statement).
  static absl::StatusOr<std::unique_ptr<Connection>> Open(const std::string& path, bool read_only,
                                                          int busy_timeout_ms);
  ~Connection();
  Connection(const Connection&) = delete;
  Connection& operator=(const Connection&) = delete;

  // The cached statement for `sql` (prepared on first use, SQLITE_PREPARE_PERSISTENT). `sql`
  // must outlive the connection: pass string literals. `op` names the operation in errors and
  // must outlive the statement. Should the cached statement be in use already (nested use), a
  // fresh uncached one is prepared instead.
  absl::StatusOr<Statement> Prepare(absl::string_view sql, absl::string_view op);

  // Runs one or more constant statements without parameters (schema scripts, PRAGMAs that are
  // set once); uncached, so only for what runs once per connection.
  absl::Status Exec(const std::string& sql, absl::string_view op);
  // The first column of the first row of a constant statement, as text ("" for no row);
  // uncached. For PRAGMA queries.
  absl::StatusOr<std::string> QueryText(const std::string& sql, absl::string_view op);

  // BEGIN IMMEDIATE (takes the write lock now, waiting up to busy_timeout), COMMIT, ROLLBACK.
  // Rollback is a no-op when SQLite already rolled the transaction back after an error.
  absl::Status BeginImmediate(absl::string_view op);
  absl::Status Commit(absl::string_view op);
  void Rollback();

  // The status for result code `rc` of the last call on this connection, with SQLite's message.
  absl::Status Error(int rc, absl::string_view op) const;

  int64_t LastInsertRowid() const;
  int64_t Changes() const;    // rows changed by the last INSERT, UPDATE or DELETE
  int LastErrorCode() const;  // the extended result code of the last failed call
  sqlite3* db() const { return db_; }
  const std::string& path() const { return path_; }

 private:
  struct CachedStatement {
    sqlite3_stmt* stmt = nullptr;
    bool in_use = false;
  };

  Connection(sqlite3* db, std::string path) : db_(db), path_(std::move(path)) {}

  sqlite3* db_;
  std::string path_;
  // Keyed by the SQL text; the keys view the callers' literals.
  std::unordered_map<std::string_view, std::unique_ptr<CachedStatement>> cache_;
};

}  // namespace odu::storage::internal
