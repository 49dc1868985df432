#include "pg_connection.h"

#include <endian.h>
#include <poll.h>

#include <cerrno>
#include <cstring>
#include <system_error>
#include <utility>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/strip.h"

namespace odu::storage::internal::pg {
namespace {

// Type OIDs from PostgreSQL's catalog (pg_type.dat); stable across releases.
constexpr Oid kBoolOid = 16;
constexpr Oid kByteaOid = 17;
constexpr Oid kInt8Oid = 20;
constexpr Oid kInt2Oid = 21;
constexpr Oid kInt4Oid = 23;
constexpr Oid kTextOid = 25;

// libpq's messages end in a newline; a Status reads better without it.
std::string Trimmed(const char* message) {
  if (message == nullptr) return "";
  return std::string(absl::StripTrailingAsciiWhitespace(message));
}

}  // namespace

void Params::Add(const char* data, size_t size, int format, unsigned int type) {
  values_.push_back(data);
  lengths_.push_back(static_cast<int>(size));
  formats_.push_back(format);
  types_.push_back(type);
}

Params& Params::Int(int64_t value) {
  auto bytes = std::make_unique<char[]>(8);
  const uint64_t be = htobe64(static_cast<uint64_t>(value));
  std::memcpy(bytes.get(), &be, 8);
  Add(bytes.get(), 8, 1, kInt8Oid);
  owned_.push_back(std::move(bytes));
  return *this;
}

Params& Params::Bool(bool value) {
  auto bytes = std::make_unique<char[]>(1);
  bytes[0] = value ? 1 : 0;
  Add(bytes.get(), 1, 1, kBoolOid);
  owned_.push_back(std::move(bytes));
  return *this;
}

Params& Params::Text(absl::string_view value) {
  // Binary text is the bytes themselves; an empty string still needs a non-null pointer.
  Add(value.empty() ? "" : value.data(), value.size(), 1, kTextOid);
  return *this;
}

Params& Params::Bytes(const void* data, size_t size) {
  Add(size == 0 ? "" : static_cast<const char*>(data), size, 1, kByteaOid);
  return *this;
}

Result::~Result() {
  if (result_ != nullptr) PQclear(result_);
}

int Result::rows() const { return PQntuples(result_); }

bool Result::IsNull(int row, int column) const { return PQgetisnull(result_, row, column) != 0; }

int64_t Result::Int(int row, int column) const {
  if (PQgetisnull(result_, row, column) != 0) return 0;
  const char* v = PQgetvalue(result_, row, column);
  switch (PQftype(result_, column)) {
    case kInt8Oid: {
      uint64_t be = 0;
      std::memcpy(&be, v, 8);
      return static_cast<int64_t>(be64toh(be));
    }
    case kInt4Oid: {
      uint32_t be = 0;
      std::memcpy(&be, v, 4);
      return static_cast<int32_t>(be32toh(be));
    }
    case kInt2Oid: {
      uint16_t be = 0;
      std::memcpy(&be, v, 2);
      return static_cast<int16_t>(be16toh(be));
    }
    case kBoolOid:
      return v[0] != 0 ? 1 : 0;
    default:
      return 0;  // the store's own statements never ask: a programming error shows in tests
  }
}

absl::string_view Result::Bytes(int row, int column) const {
  return absl::string_view(PQgetvalue(result_, row, column),
                           static_cast<size_t>(PQgetlength(result_, row, column)));
}

int64_t Result::Affected() const {
  const char* n = PQcmdTuples(result_);
  return (n == nullptr || *n == '\0') ? 0 : std::strtoll(n, nullptr, 10);
}

absl::StatusCode CodeForSqlState(absl::string_view sqlstate) {
  if (absl::StartsWith(sqlstate, "08") || absl::StartsWith(sqlstate, "57P") ||
      absl::StartsWith(sqlstate, "40") || sqlstate == "55P03") {
    return absl::StatusCode::kUnavailable;
  }
  if (absl::StartsWith(sqlstate, "53")) return absl::StatusCode::kResourceExhausted;
  // Data exceptions: a value PostgreSQL cannot store (text that is not UTF-8 or holds NUL).
  if (absl::StartsWith(sqlstate, "22")) return absl::StatusCode::kInvalidArgument;
  return absl::StatusCode::kInternal;
}

absl::StatusOr<bool> ConninfoHasPassword(const std::string& conninfo) {
  char* error = nullptr;
  PQconninfoOption* options = PQconninfoParse(conninfo.c_str(), &error);
  if (options == nullptr) {
    std::string message = Trimmed(error);
    PQfreemem(error);
    return absl::InvalidArgumentError(
        absl::StrCat("PostgreSQL connection string is not valid: ", message));
  }
  bool has_password = false;
  for (PQconninfoOption* o = options; o->keyword != nullptr; ++o) {
    if (std::strcmp(o->keyword, "password") == 0 && o->val != nullptr && o->val[0] != '\0') {
      has_password = true;
    }
  }
  PQconninfoFree(options);
  return has_password;
}

absl::StatusOr<std::unique_ptr<Connection>> Connection::Open(const std::string& conninfo,
                                                             int connect_timeout_s,
                                                             int lock_timeout_ms) {
  const std::string timeout = std::to_string(connect_timeout_s);
  // Our defaults come first: the expanded conninfo after them overrides what it names.
  // TCP keepalives find a dead server (or a cut link) in ~1 min instead of the kernel's hours.
  const char* keywords[] = {
      "connect_timeout",     "application_name", "keepalives", "keepalives_idle",
      "keepalives_interval", "keepalives_count", "dbname",     nullptr};
  const char* values[] = {timeout.c_str(),  "odufinder", "1", "30", "10", "3",
                          conninfo.c_str(), nullptr};
  PGconn* conn = PQconnectdbParams(keywords, values, /*expand_dbname=*/1);
  if (conn == nullptr) return absl::ResourceExhaustedError("PostgreSQL: out of memory");
  if (PQstatus(conn) != CONNECTION_OK) {
    std::string message = Trimmed(PQerrorMessage(conn));
    PQfinish(conn);
    return absl::UnavailableError(absl::StrCat("PostgreSQL: cannot connect: ", message));
  }
  std::unique_ptr<Connection> c(new Connection(conn));
  // A write waits this long for the store's write lock (another writer, another replica), then
  // fails UNAVAILABLE having changed nothing: SQLite's busy_timeout, here.
  if (absl::Status set = c->ExecScript(absl::StrCat("SET lock_timeout = ", lock_timeout_ms,
                                                    "; SET client_min_messages = warning;"),
                                       "configure connection");
      !set.ok()) {
    return set;
  }
  return c;
}

Connection::~Connection() { PQfinish(conn_); }

absl::StatusOr<bool> Connection::WaitForNotification(int timeout_ms) {
  auto drain = [&]() -> absl::StatusOr<bool> {
    if (PQconsumeInput(conn_) == 0) {
      return absl::UnavailableError(
          absl::StrCat("PostgreSQL: listening connection broke: ", Trimmed(PQerrorMessage(conn_))));
    }
    bool any = false;
    while (PGnotify* n = PQnotifies(conn_)) {
      any = true;
      PQfreemem(n);
    }
    return any;
  };
  absl::StatusOr<bool> already = drain();
  if (!already.ok() || *already) return already;
  pollfd fd{PQsocket(conn_), POLLIN, 0};
  if (fd.fd < 0) return absl::UnavailableError("PostgreSQL: listening connection has no socket");
  const int ready = ::poll(&fd, 1, timeout_ms);
  if (ready < 0 && errno != EINTR) {
    return absl::UnavailableError(
        absl::StrCat("PostgreSQL: poll: ", std::generic_category().message(errno)));
  }
  if (ready <= 0) return false;
  return drain();
}

bool Connection::LooksAlive() {
  if (PQstatus(conn_) != CONNECTION_OK) return false;
  pollfd fd{PQsocket(conn_), POLLIN, 0};
  if (fd.fd < 0) return false;
  // An idle connection that LISTENs on nothing is sent nothing worth keeping it for: what
  // arrives is a termination notice ahead of the close (a restart, an administrator), or the
  // close itself. (libpq reads such a message without marking the connection bad.)
  return ::poll(&fd, 1, 0) == 0;
}

bool Connection::healthy() const { return PQstatus(conn_) == CONNECTION_OK; }

absl::Status Connection::Error(PGresult* result, absl::string_view op) {
  const char* state = result != nullptr ? PQresultErrorField(result, PG_DIAG_SQLSTATE) : nullptr;
  const char* primary =
      result != nullptr ? PQresultErrorField(result, PG_DIAG_MESSAGE_PRIMARY) : nullptr;
  // No SQLSTATE: libpq itself failed (the connection broke): class 08.
  last_sqlstate_ = state != nullptr ? state : "08006";
  std::string message = primary != nullptr ? Trimmed(primary) : Trimmed(PQerrorMessage(conn_));
  if (result != nullptr) PQclear(result);
  return absl::Status(
      CodeForSqlState(last_sqlstate_),
      absl::StrCat(op, ": PostgreSQL: ", message, " (SQLSTATE ", last_sqlstate_, ")"));
}

absl::StatusOr<Result> Connection::Exec(absl::string_view sql, const Params& params,
                                        absl::string_view op) {
  const std::string text(sql);
  PGresult* r = PQexecParams(conn_, text.c_str(), params.size(), params.types(), params.values(),
                             params.lengths(), params.formats(), /*resultFormat=*/1);
  const ExecStatusType status = r != nullptr ? PQresultStatus(r) : PGRES_FATAL_ERROR;
  if (status != PGRES_TUPLES_OK && status != PGRES_COMMAND_OK) return Error(r, op);
  last_sqlstate_.clear();
  return Result(r);
}

absl::Status Connection::ExecScript(absl::string_view sql, absl::string_view op) {
  const std::string text(sql);
  PGresult* r = PQexec(conn_, text.c_str());
  const ExecStatusType status = r != nullptr ? PQresultStatus(r) : PGRES_FATAL_ERROR;
  if (status != PGRES_TUPLES_OK && status != PGRES_COMMAND_OK) return Error(r, op);
  PQclear(r);
  last_sqlstate_.clear();
  return absl::OkStatus();
}

}  // namespace odu::storage::internal::pg
