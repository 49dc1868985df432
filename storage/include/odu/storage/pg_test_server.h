// A real PostgreSQL server for tests (library odu_pg_testing): initdb into a fresh temporary
// folder, started with pg_ctl on a free loopback port and a Unix socket in that folder, stopped
// and removed by the destructor. Run as root (CI is), the server runs as the `postgres` user
// (or `nobody`): PostgreSQL refuses to run as root.
//
// Binaries from $ODU_PG_BIN, else /usr/lib/postgresql/15/bin (Debian postgresql-15, installed
// by scripts/install-deps.sh). Trust authentication on loopback only: the server is the test's.
//
// Thread safety: none; one test (or one test binary's environment) owns a server.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace odu::storage {

class PostgresTestServer {
 public:
  // Initializes and starts a server. FAILED_PRECONDITION (with why: binaries missing, initdb
  // or start failed, with the server's log tail) when PostgreSQL cannot start here: tests skip
  // with that message.
  static absl::StatusOr<std::unique_ptr<PostgresTestServer>> Start();
  ~PostgresTestServer();
  PostgresTestServer(const PostgresTestServer&) = delete;
  PostgresTestServer& operator=(const PostgresTestServer&) = delete;

  int port() const { return port_; }
  // postgresql://odu@127.0.0.1:PORT/DBNAME
  std::string Uri(const std::string& dbname) const;
  // Creates a fresh, empty database and returns its URI.
  absl::StatusOr<std::string> CreateDatabase();
  // Runs SQL in `dbname` as the superuser (tests that inspect or forge rows); the first column
  // of the first row as text ("" for none).
  absl::StatusOr<std::string> Query(const std::string& dbname, const std::string& sql);

  // Stops the server (fast shutdown: connections are cut) and starts it again on the same port
  // and data: a database restart as a fleet sees one.
  absl::Status Stop();
  absl::Status StartAgain();

 private:
  PostgresTestServer() = default;
  absl::Status RunAsOwner(const std::vector<std::string>& argv, const std::string& what);

  std::string dir_;
  std::string bin_;
  int port_ = 0;
  int owner_uid_ = -1;  // -1: run as ourselves
  int owner_gid_ = -1;
  int next_db_ = 0;
  bool running_ = false;
};

}  // namespace odu::storage
