#include "sqlite_connection.h"

#include <sqlite3.h>

#include <utility>

#include "absl/strings/str_cat.h"

namespace odu::storage::internal {

absl::StatusCode StatusCodeForSqlite(int rc) {
  if (rc == SQLITE_IOERR_NOMEM) return absl::StatusCode::kResourceExhausted;
  switch (rc & 0xff) {  // the primary code; extended codes refine it
    // Transient: another connection holds the lock; a retry may succeed.
    case SQLITE_BUSY:
    case SQLITE_LOCKED:
    case SQLITE_PROTOCOL:
      return absl::StatusCode::kUnavailable;
    // The server's storage itself failed (a disk error, a file it cannot open, a read-only
    // file system): retrying the call does not help, the operator must act (health reports
    // the storage NOT_SERVING). Not UNAVAILABLE, which clients retry.
    case SQLITE_IOERR:
    case SQLITE_CANTOPEN:
    case SQLITE_READONLY:
      return absl::StatusCode::kInternal;
    case SQLITE_CORRUPT:
    case SQLITE_NOTADB:
      return absl::StatusCode::kDataLoss;
    case SQLITE_FULL:
    case SQLITE_NOMEM:
      return absl::StatusCode::kResourceExhausted;
    case SQLITE_TOOBIG:
      return absl::StatusCode::kInvalidArgument;
    case SQLITE_PERM:
    case SQLITE_AUTH:
      return absl::StatusCode::kPermissionDenied;
    default:
      return absl::StatusCode::kInternal;
  }
}

namespace {

absl::Status MakeError(sqlite3* db, int rc, absl::string_view op) {
  // sqlite3_errmsg describes the last call on `db`; it can be generic ("not an error") when
  // the failing call was on a statement reset since, so the code's own text is added.
  const char* message = db != nullptr ? sqlite3_errmsg(db) : sqlite3_errstr(rc);
  // No path: these messages reach callers (the server logs its database's path at start-up;
  // a failed open is reported with its path by whoever opened it).
  return absl::Status(
      StatusCodeForSqlite(rc),
      absl::StrCat("storage: ", op, ": ", message, " (", sqlite3_errstr(rc), ", code ", rc, ")"));
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Statement

Statement::Statement(Connection* connection, sqlite3_stmt* stmt, bool* in_use, absl::string_view op)
    : connection_(connection), stmt_(stmt), in_use_(in_use), op_(op) {}

Statement::Statement(Statement&& other) noexcept
    : connection_(other.connection_),
      stmt_(std::exchange(other.stmt_, nullptr)),
      in_use_(std::exchange(other.in_use_, nullptr)),
      op_(other.op_),
      bind_error_(other.bind_error_) {}

Statement::~Statement() {
  if (stmt_ == nullptr) return;
  if (in_use_ != nullptr) {
    sqlite3_reset(stmt_);
    sqlite3_clear_bindings(stmt_);
    *in_use_ = false;
  } else {
    sqlite3_finalize(stmt_);
  }
}

void Statement::BindInt(int index, int64_t value) {
  const int rc = sqlite3_bind_int64(stmt_, index, value);
  if (rc != SQLITE_OK && bind_error_ == 0) bind_error_ = rc;
}

void Statement::BindText(int index, absl::string_view value) {
  const int rc =
      sqlite3_bind_text64(stmt_, index, value.data(), value.size(), SQLITE_TRANSIENT, SQLITE_UTF8);
  if (rc != SQLITE_OK && bind_error_ == 0) bind_error_ = rc;
}

void Statement::BindBlob(int index, const void* data, size_t size) {
  // A null pointer would bind NULL, which our NOT NULL columns refuse.
  const int rc = size == 0 ? sqlite3_bind_zeroblob(stmt_, index, 0)
                           : sqlite3_bind_blob64(stmt_, index, data, size, SQLITE_STATIC);
  if (rc != SQLITE_OK && bind_error_ == 0) bind_error_ = rc;
}

absl::StatusOr<bool> Statement::Step() {
  if (bind_error_ != 0) return connection_->Error(bind_error_, op_);
  const int rc = sqlite3_step(stmt_);
  if (rc == SQLITE_ROW) return true;
  if (rc == SQLITE_DONE) return false;
  return connection_->Error(rc, op_);
}

absl::Status Statement::Run() {
  while (true) {
    absl::StatusOr<bool> row = Step();
    if (!row.ok()) return row.status();
    if (!*row) return absl::OkStatus();
  }
}

bool Statement::ColumnNull(int column) const {
  return sqlite3_column_type(stmt_, column) == SQLITE_NULL;
}

int64_t Statement::ColumnInt(int column) const { return sqlite3_column_int64(stmt_, column); }

std::string Statement::ColumnText(int column) const {
  const unsigned char* text = sqlite3_column_text(stmt_, column);
  const int size = sqlite3_column_bytes(stmt_, column);  // after _text, as SQLite asks
  if (text == nullptr) return std::string();
  return std::string(reinterpret_cast<const char*>(text), static_cast<size_t>(size));
}

absl::string_view Statement::ColumnBlob(int column) const {
  const void* data = sqlite3_column_blob(stmt_, column);
  const int size = sqlite3_column_bytes(stmt_, column);
  if (data == nullptr) return absl::string_view();  // a zero-length blob
  return absl::string_view(static_cast<const char*>(data), static_cast<size_t>(size));
}

// ---------------------------------------------------------------------------------------------
// Connection

absl::StatusOr<std::unique_ptr<Connection>> Connection::Open(const std::string& path,
                                                             bool read_only, int busy_timeout_ms) {
  // Each connection is used by one thread at a time, so SQLite's own mutexes are dead weight;
  // the library must still be built thread-safe for that to be allowed.
  if (sqlite3_threadsafe() == 0) {
    return absl::FailedPreconditionError(
        "SQLite was built without thread support (SQLITE_THREADSAFE=0)");
  }
  const int flags =
      (read_only ? SQLITE_OPEN_READONLY : SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE) |
      SQLITE_OPEN_NOMUTEX | SQLITE_OPEN_EXRESCODE;
  sqlite3* db = nullptr;
  const int rc = sqlite3_open_v2(path.c_str(), &db, flags, nullptr);
  if (rc != SQLITE_OK) {
    absl::Status status = MakeError(db, rc, read_only ? "open (read-only)" : "open");
    sqlite3_close_v2(db);  // a handle is returned even on failure (unless out of memory)
    return status;
  }
  std::unique_ptr<Connection> connection(new Connection(db, path));
  sqlite3_extended_result_codes(db, 1);
  const int busy_rc = sqlite3_busy_timeout(db, busy_timeout_ms);
  if (busy_rc != SQLITE_OK) return connection->Error(busy_rc, "set busy_timeout");
  return connection;
}

Connection::~Connection() {
  for (auto& [sql, cached] : cache_) sqlite3_finalize(cached->stmt);
  // The last connection to close checkpoints the WAL and removes it.
  sqlite3_close_v2(db_);
}

absl::StatusOr<Statement> Connection::Prepare(absl::string_view sql, absl::string_view op) {
  const std::string_view key(sql.data(), sql.size());
  auto it = cache_.find(key);
  if (it != cache_.end() && !it->second->in_use) {
    it->second->in_use = true;
    return Statement(this, it->second->stmt, &it->second->in_use, op);
  }
  const bool cache = it == cache_.end();
  sqlite3_stmt* stmt = nullptr;
  const int rc = sqlite3_prepare_v3(db_, sql.data(), static_cast<int>(sql.size()),
                                    cache ? SQLITE_PREPARE_PERSISTENT : 0, &stmt, nullptr);
  if (rc != SQLITE_OK) return Error(rc, op);
  if (!cache) return Statement(this, stmt, nullptr, op);
  auto slot = std::make_unique<CachedStatement>();
  slot->stmt = stmt;
  slot->in_use = true;
  bool* in_use = &slot->in_use;
  cache_.emplace(key, std::move(slot));
  return Statement(this, stmt, in_use, op);
}

absl::Status Connection::Exec(const std::string& sql, absl::string_view op) {
  const int rc = sqlite3_exec(db_, sql.c_str(), nullptr, nullptr, nullptr);
  if (rc != SQLITE_OK) return Error(rc, op);
  return absl::OkStatus();
}

absl::StatusOr<std::string> Connection::QueryText(const std::string& sql, absl::string_view op) {
  sqlite3_stmt* raw = nullptr;
  const int rc = sqlite3_prepare_v2(db_, sql.c_str(), -1, &raw, nullptr);
  if (rc != SQLITE_OK) return Error(rc, op);
  Statement stmt(this, raw, nullptr, op);
  absl::StatusOr<bool> row = stmt.Step();
  if (!row.ok()) return row.status();
  if (!*row) return std::string();
  std::string value = stmt.ColumnText(0);
  if (absl::Status done = stmt.Run(); !done.ok()) return done;
  return value;
}

absl::Status Connection::BeginImmediate(absl::string_view op) {
  absl::StatusOr<Statement> stmt = Prepare("BEGIN IMMEDIATE", op);
  if (!stmt.ok()) return stmt.status();
  return stmt->Run();
}

absl::Status Connection::Commit(absl::string_view op) {
  absl::StatusOr<Statement> stmt = Prepare("COMMIT", op);
  if (!stmt.ok()) return stmt.status();
  return stmt->Run();
}

void Connection::Rollback() {
  // After SQLITE_FULL, IOERR, NOMEM or BUSY SQLite may already have rolled back.
  if (sqlite3_get_autocommit(db_) != 0) return;
  absl::StatusOr<Statement> stmt = Prepare("ROLLBACK", "rollback");
  // A failed ROLLBACK leaves nothing better to do than to report the first error, which the
  // caller does; SQLite rolls back itself when the connection closes.
  if (stmt.ok()) stmt->Run().IgnoreError();
}

absl::Status Connection::Error(int rc, absl::string_view op) const {
  return MakeError(db_, rc, op);
}

int64_t Connection::LastInsertRowid() const { return sqlite3_last_insert_rowid(db_); }

int64_t Connection::Changes() const { return sqlite3_changes64(db_); }

int Connection::LastErrorCode() const { return sqlite3_extended_errcode(db_); }

}  // namespace odu::storage::internal
