// A libpq connection, its results and its errors, for the PostgreSQL store (postgres_store.h).
// Private to odu_storage.
//
// Every statement goes through PQexecParams with binary parameters and binary results, so that
// blobs (bytea) travel as bytes, never as escaped text, and 64-bit integers bit for bit.
// Errors become a Status where they happen (Error()): SQLSTATE class 08 (connection), 57P
// (server shutting down), 40 (serialization, deadlock) and 55P03 (lock timeout) are
// UNAVAILABLE, having changed nothing, so a caller may retry; 53 (disk full, out of memory,
// too many connections) is RESOURCE_EXHAUSTED; 22 (a value it cannot store: text that is not
// UTF-8 or holds NUL) is INVALID_ARGUMENT; everything else INTERNAL. Messages carry the
// operation and PostgreSQL's primary message, never the connection string.
//
// Thread safety: a Connection belongs to one thread at a time (the pool hands it out).
#pragma once

#include <libpq-fe.h>

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace odu::storage::internal::pg {

// The parameters of one statement, $1 .. $n in the order added. Bytes are borrowed: what is
// passed to Bytes()/Text() must outlive the statement's execution.
class Params {
 public:
  Params& Int(int64_t value);  // int8, network byte order
  Params& Text(absl::string_view value);
  Params& Bytes(const void* data, size_t size);  // bytea
  Params& Bool(bool value);

  int size() const { return static_cast<int>(values_.size()); }
  const char* const* values() const { return values_.data(); }
  const int* lengths() const { return lengths_.data(); }
  const int* formats() const { return formats_.data(); }
  const unsigned int* types() const { return types_.data(); }

 private:
  void Add(const char* data, size_t size, int format, unsigned int type);

  std::vector<std::unique_ptr<char[]>> owned_;  // ints and bools, converted
  std::vector<const char*> values_;
  std::vector<int> lengths_;
  std::vector<int> formats_;
  std::vector<unsigned int> types_;
};

// A statement's result rows, binary format. Column accessors check the column's type and
// return DATA_LOSS for a value of another shape (a schema this build does not know).
class Result {
 public:
  explicit Result(PGresult* result) : result_(result) {}
  Result(Result&& other) noexcept : result_(other.result_) { other.result_ = nullptr; }
  Result& operator=(Result&&) = delete;
  ~Result();

  int rows() const;
  bool IsNull(int row, int column) const;
  // int2 / int4 / int8 / bool columns.
  int64_t Int(int row, int column) const;
  // text, varchar or bytea: the raw bytes.
  absl::string_view Bytes(int row, int column) const;
  std::string String(int row, int column) const { return std::string(Bytes(row, column)); }
  // Rows changed by an INSERT / UPDATE / DELETE.
  int64_t Affected() const;

 private:
  PGresult* result_;
};

class Connection {
 public:
  // Connects with libpq's `conninfo` (a URI or key=value pairs) plus the settings the store
  // needs; UNAVAILABLE when the server cannot be reached, with libpq's message.
  static absl::StatusOr<std::unique_ptr<Connection>> Open(const std::string& conninfo,
                                                          int connect_timeout_s,
                                                          int lock_timeout_ms);
  ~Connection();

  // Runs one statement; a failed one becomes a Status (see above) naming `op`.
  absl::StatusOr<Result> Exec(absl::string_view sql, const Params& params, absl::string_view op);
  absl::StatusOr<Result> Exec(absl::string_view sql, absl::string_view op) {
    return Exec(sql, Params(), op);
  }
  // Several statements in one round trip, no parameters (schema migrations).
  absl::Status ExecScript(absl::string_view sql, absl::string_view op);

  // Waits up to `timeout_ms` for a notification on a channel this connection LISTENs on;
  // true when one (or more) arrived, false on timeout. UNAVAILABLE when the connection broke.
  absl::StatusOr<bool> WaitForNotification(int timeout_ms);

  // For an idle connection: false when the server has closed it meanwhile (a restart sends a
  // termination message, then closes: the socket turns readable), or anything else arrived on
  // it. A poll without waiting, no round trip; a server that vanished without a word is found
  // by the next statement instead.
  bool LooksAlive();

  // False once the connection broke (the pool then drops it instead of reusing it).
  bool healthy() const;
  // The SQLSTATE of the last failed statement ("" when the last one succeeded).
  const std::string& last_sqlstate() const { return last_sqlstate_; }

 private:
  explicit Connection(PGconn* conn) : conn_(conn) {}
  absl::Status Error(PGresult* result, absl::string_view op);

  PGconn* conn_;
  std::string last_sqlstate_;
};

// UNAVAILABLE / RESOURCE_EXHAUSTED / INVALID_ARGUMENT / INTERNAL for a SQLSTATE, as described
// above.
absl::StatusCode CodeForSqlState(absl::string_view sqlstate);

// True when the conninfo names a password (refused: passwords come from PGPASSFILE or
// PGPASSWORD). INVALID_ARGUMENT when libpq cannot parse it.
absl::StatusOr<bool> ConninfoHasPassword(const std::string& conninfo);

}  // namespace odu::storage::internal::pg
