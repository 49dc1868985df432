#include "odu/storage/pg_test_server.h"

#include <fcntl.h>
#include <grp.h>
#include <libpq-fe.h>
#include <netinet/in.h>
#include <pwd.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>
#include <sstream>

#include "absl/strings/str_cat.h"
#include "absl/strings/strip.h"

namespace odu::storage {
namespace {

namespace fs = std::filesystem;

// A port free now on 127.0.0.1 (PostgreSQL cannot listen on port 0); a race with another
// process taking it is retried by Start.
int FreePort() {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  if (fd < 0) return 0;
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = 0;
  socklen_t len = sizeof(addr);
  int port = 0;
  if (::bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) == 0 &&
      ::getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len) == 0) {
    port = ntohs(addr.sin_port);
  }
  ::close(fd);
  return port;
}

std::string Tail(const std::string& path, size_t bytes) {
  std::ifstream in(path);
  std::stringstream ss;
  ss << in.rdbuf();
  std::string s = ss.str();
  return s.size() > bytes ? s.substr(s.size() - bytes) : s;
}

}  // namespace

absl::Status PostgresTestServer::RunAsOwner(const std::vector<std::string>& argv,
                                            const std::string& what) {
  std::vector<char*> args;
  args.reserve(argv.size() + 1);
  for (const std::string& a : argv) args.push_back(const_cast<char*>(a.c_str()));
  args.push_back(nullptr);
  const std::string log = dir_ + "/" + what + ".out";
  const pid_t pid = ::fork();
  if (pid < 0) return absl::InternalError(absl::StrCat(what, ": fork failed"));
  if (pid == 0) {
    // Only async-signal-safe calls from here to exec.
    if (owner_uid_ >= 0) {
      if (::setgroups(0, nullptr) != 0 || ::setgid(owner_gid_) != 0 || ::setuid(owner_uid_) != 0) {
        ::_exit(126);
      }
    }
    const int out = ::open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (out >= 0) {
      ::dup2(out, STDOUT_FILENO);
      ::dup2(out, STDERR_FILENO);
    }
    ::execv(args[0], args.data());
    ::_exit(127);
  }
  int status = 0;
  while (::waitpid(pid, &status, 0) < 0 && errno == EINTR) {
  }
  if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) {
    return absl::FailedPreconditionError(
        absl::StrCat("PostgreSQL test server: ", what, " failed (status ", status,
                     "): ", Tail(log, 1500), "\nserver log: ", Tail(dir_ + "/server.log", 1500)));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<PostgresTestServer>> PostgresTestServer::Start() {
  std::unique_ptr<PostgresTestServer> s(new PostgresTestServer());
  const char* bin = std::getenv("ODU_PG_BIN");
  s->bin_ = bin != nullptr && *bin != '\0' ? bin : "/usr/lib/postgresql/15/bin";
  for (const char* tool : {"initdb", "pg_ctl", "postgres"}) {
    const std::string path = s->bin_ + "/" + tool;
    if (::access(path.c_str(), X_OK) != 0) {
      return absl::FailedPreconditionError(
          absl::StrCat("PostgreSQL test server: ", path,
                       " not found (Debian postgresql-15; scripts/install-deps.sh installs it)"));
    }
  }
  std::random_device rd;
  s->dir_ = (fs::temp_directory_path() / absl::StrCat("odu_pg_", ::getpid(), "_", rd())).string();
  std::error_code ec;
  fs::create_directories(s->dir_, ec);
  if (ec)
    return absl::FailedPreconditionError(absl::StrCat("create ", s->dir_, ": ", ec.message()));
  if (::geteuid() == 0) {
    passwd entry{};
    passwd* pw = nullptr;
    std::vector<char> buf(16384);
    for (const char* name : {"postgres", "nobody"}) {
      if (::getpwnam_r(name, &entry, buf.data(), buf.size(), &pw) == 0 && pw != nullptr) break;
    }
    if (pw == nullptr) {
      return absl::FailedPreconditionError(
          "PostgreSQL test server: running as root and neither user postgres nor nobody exists");
    }
    s->owner_uid_ = static_cast<int>(pw->pw_uid);
    s->owner_gid_ = static_cast<int>(pw->pw_gid);
    if (::chown(s->dir_.c_str(), pw->pw_uid, pw->pw_gid) != 0) {
      return absl::FailedPreconditionError(absl::StrCat("chown ", s->dir_, " failed"));
    }
  }
  if (absl::Status init =
          s->RunAsOwner({s->bin_ + "/initdb", "-D", s->dir_ + "/data", "-U", "odu", "--auth=trust",
                         "--encoding=UTF8", "--locale=C.UTF-8", "--no-sync"},
                        "initdb");
      !init.ok()) {
    return init;
  }
  absl::Status started;
  for (int attempt = 0; attempt < 5; ++attempt) {
    s->port_ = FreePort();
    if (s->port_ == 0) continue;
    started = s->StartAgain();
    if (started.ok()) return s;
  }
  return started;
}

absl::Status PostgresTestServer::StartAgain() {
  // Small shared buffers and few connections: several servers may run on one CI machine.
  const std::string options =
      absl::StrCat("-p ", port_, " -k ", dir_,
                   " -c listen_addresses=127.0.0.1 -c shared_buffers=32MB -c max_connections=100"
                   " -c fsync=on -c synchronous_commit=on");
  absl::Status status = RunAsOwner({bin_ + "/pg_ctl", "-D", dir_ + "/data", "-l",
                                    dir_ + "/server.log", "-o", options, "-w", "-t", "60", "start"},
                                   "pg_ctl start");
  running_ = status.ok();
  return status;
}

absl::Status PostgresTestServer::Stop() {
  if (!running_) return absl::OkStatus();
  absl::Status status =
      RunAsOwner({bin_ + "/pg_ctl", "-D", dir_ + "/data", "-m", "fast", "-w", "-t", "60", "stop"},
                 "pg_ctl stop");
  if (status.ok()) running_ = false;
  return status;
}

PostgresTestServer::~PostgresTestServer() {
  (void)Stop();
  std::error_code ec;
  if (!dir_.empty()) fs::remove_all(dir_, ec);
}

std::string PostgresTestServer::Uri(const std::string& dbname) const {
  return absl::StrCat("postgresql://odu@127.0.0.1:", port_, "/", dbname);
}

absl::StatusOr<std::string> PostgresTestServer::Query(const std::string& dbname,
                                                      const std::string& sql) {
  PGconn* conn = PQconnectdb(Uri(dbname).c_str());
  if (PQstatus(conn) != CONNECTION_OK) {
    std::string message = PQerrorMessage(conn);
    PQfinish(conn);
    return absl::UnavailableError(absl::StrCat("connect to ", dbname, ": ", message));
  }
  PGresult* r = PQexec(conn, sql.c_str());
  const ExecStatusType st = PQresultStatus(r);
  absl::StatusOr<std::string> out;
  if (st != PGRES_TUPLES_OK && st != PGRES_COMMAND_OK) {
    out = absl::InternalError(absl::StrCat(sql, ": ", PQresultErrorMessage(r)));
  } else if (st == PGRES_TUPLES_OK && PQntuples(r) > 0 && PQnfields(r) > 0) {
    out = std::string(PQgetvalue(r, 0, 0));
  } else {
    out = std::string();
  }
  PQclear(r);
  PQfinish(conn);
  return out;
}

absl::StatusOr<std::string> PostgresTestServer::CreateDatabase() {
  const std::string name = absl::StrCat("t", next_db_++);
  absl::StatusOr<std::string> created = Query("postgres", "CREATE DATABASE " + name);
  if (!created.ok()) return created.status();
  return Uri(name);
}

}  // namespace odu::storage
