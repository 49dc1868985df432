// The real `odufinder-server` binary as a child process, for integration tests over gRPC.
//
// A ServerProcess owns a temporary directory (removed by the destructor) that holds the
// SQLite database, the port file and the server's stderr/stdout log. Start() forks and execs
// the binary with `--listen 127.0.0.1:0 --port-file <dir>/port --db <dir>/library.db`, the
// fast test settings of ServerOptions, then waits until the port file appears and the standard
// health service reports SERVING; on timeout or early exit it fails with the server's log.
// Restart() stops (SIGTERM) and starts again on the same database; the port changes, so
// channel() and the stubs are replaced: fetch them again after a restart.
//
// Stop() and Kill() first drop this harness's own channel. A synchronous gRPC client notices
// the server's GOAWAY on an idle connection only at its backup poll (every 5 s), and the
// server's Shutdown waits for every connection to close, up to --drain-seconds: with the
// channel kept, an idle server would take up to 5 s to stop.
//
// Not thread-safe: start, stop and restart from the test's thread. The stubs may be used from
// any thread while the process runs (gRPC stubs are thread-safe).
#pragma once

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <sys/types.h>

#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "grpc/health/v1/health.grpc.pb.h"
#include "odufinder/v1/odufinder.grpc.pb.h"

namespace odu::testing {

struct ServerOptions {
  // Small, fast settings (K=8, L=4, 600 keypoints, no upsampling, 40 calibration queries);
  // false starts the server with its shipped defaults.
  bool fast_settings = true;
  // More flags, appended after the fast settings; a fast-settings flag named here is not
  // passed (CLI11 refuses repeated options), so {"--calibration-queries", "400"} overrides it.
  std::vector<std::string> extra_args;
  // The --db to serve instead of the directory's SQLite file: a postgresql:// URI (replicas
  // share one). seed_db is then ignored.
  std::string db;
  // A database to start from: the file (and its -wal / -shm companions, if any) is copied
  // into the temporary directory before the first start. Empty = a new, empty library.
  std::string seed_db;
  // The harness's channels' credentials (a TLS server needs SslCredentials with its CA, an
  // mTLS one a client certificate too); null = plaintext.
  std::shared_ptr<grpc::ChannelCredentials> credentials;
  // NAME=VALUE entries added to the server's environment (e.g. LD_PRELOAD of the fault
  // injector, fault_inject.c).
  std::vector<std::string> env;
  // How long Start() waits for the port file and health SERVING.
  std::chrono::milliseconds start_timeout{60000};
};

class ServerProcess {
 public:
  explicit ServerProcess(ServerOptions options = {});
  ~ServerProcess();  // SIGKILLs a running child, reaps it, removes the directory
  ServerProcess(const ServerProcess&) = delete;
  ServerProcess& operator=(const ServerProcess&) = delete;

  // Forks and execs the server, waits until it serves. Fails (with the log) when it exits or
  // does not become SERVING within options.start_timeout.
  ::testing::AssertionResult Start();
  // Drops the harness's channel (stub() and health() are invalid until the next Start()),
  // sends SIGTERM, then waits up to `timeout` for the exit. Returns the exit code, 128 + signal
  // when it died of a signal, or -1 when it did not exit in time (it is then SIGKILLed).
  int Stop(std::chrono::milliseconds timeout = std::chrono::milliseconds(30000));
  // Sends SIGTERM and returns at once (the channel stays); Wait() collects the exit.
  void SignalTerm();
  // Waits for the exit (code as Stop()), or -1 after `timeout` (the child keeps running).
  int Wait(std::chrono::milliseconds timeout);
  // Drops the harness's channel as Stop() does, then SIGKILL and reap: a crash, as far as the
  // database can tell.
  void Kill();
  // Stop() (expecting exit 0) then Start() on the same database.
  ::testing::AssertionResult Restart();

  bool running() const { return pid_ > 0; }
  pid_t pid() const { return pid_; }
  int port() const { return port_; }
  const std::string& dir() const { return dir_; }
  const std::string& db_path() const { return db_path_; }
  // Everything the server wrote to stderr and stdout, over all its starts.
  std::string Log() const;

  // `kB` of a /proc/<pid>/status field (e.g. "VmRSS", "VmHWM"); nullopt when not running.
  std::optional<int64_t> ProcStatusKb(const std::string& field) const;

  std::shared_ptr<grpc::Channel> channel() const { return channel_; }
  odufinder::v1::Odufinder::Stub& stub() { return *stub_; }
  grpc::health::v1::Health::Stub& health() { return *health_; }
  // A new channel (its own connection) to the running server, e.g. one per client thread.
  std::shared_ptr<grpc::Channel> NewChannel() const;

 private:
  ::testing::AssertionResult Spawn();
  ::testing::AssertionResult AwaitServing();
  void Connect();
  void Disconnect();
  int Reap(int wait_status);

  const ServerOptions options_;
  std::string dir_;
  std::string db_path_;
  std::string port_file_;
  std::string log_path_;
  pid_t pid_ = -1;
  int port_ = 0;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<odufinder::v1::Odufinder::Stub> stub_;
  std::unique_ptr<grpc::health::v1::Health::Stub> health_;
};

// A context with a deadline `timeout` from now.
std::unique_ptr<grpc::ClientContext> ContextWithTimeout(std::chrono::milliseconds timeout);

}  // namespace odu::testing
