#include "server_harness.h"

#include <fcntl.h>
#include <signal.h>
#include <stdlib.h>
#include <sys/prctl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <thread>

#ifndef ODU_SERVER_BIN
#error "ODU_SERVER_BIN must name the odufinder-server binary (set by tests/CMakeLists.txt)"
#endif

namespace odu::testing {
namespace fs = std::filesystem;
namespace {

using Clock = std::chrono::steady_clock;

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

std::string Tail(const std::string& text, size_t bytes) {
  return text.size() <= bytes ? text : "...\n" + text.substr(text.size() - bytes);
}

std::string MakeTempDir() {
  std::string pattern = (fs::temp_directory_path() / "odu-server-test-XXXXXX").string();
  if (mkdtemp(pattern.data()) == nullptr) {
    ADD_FAILURE() << "mkdtemp(" << pattern << "): " << std::strerror(errno);
    return {};
  }
  return pattern;
}

}  // namespace

std::unique_ptr<grpc::ClientContext> ContextWithTimeout(std::chrono::milliseconds timeout) {
  auto ctx = std::make_unique<grpc::ClientContext>();
  ctx->set_deadline(std::chrono::system_clock::now() + timeout);
  return ctx;
}

ServerProcess::ServerProcess(ServerOptions options) : options_(std::move(options)) {
  dir_ = MakeTempDir();
  db_path_ = options_.db.empty() ? dir_ + "/library.db" : options_.db;
  port_file_ = dir_ + "/port";
  log_path_ = dir_ + "/server.log";
  if (!options_.seed_db.empty() && options_.db.empty()) {
    std::error_code ec;
    fs::copy_file(options_.seed_db, db_path_, ec);
    if (ec) ADD_FAILURE() << "copying " << options_.seed_db << ": " << ec.message();
    // The WAL holds committed transactions not yet checkpointed; the -shm index is rebuilt.
    if (fs::exists(options_.seed_db + "-wal")) {
      fs::copy_file(options_.seed_db + "-wal", db_path_ + "-wal", ec);
      if (ec) ADD_FAILURE() << "copying " << options_.seed_db << "-wal: " << ec.message();
    }
  }
}

ServerProcess::~ServerProcess() {
  if (running()) Kill();
  if (::testing::Test::HasFailure()) {
    std::cerr << "---- odufinder-server log (" << log_path_ << ", tail) ----\n"
              << Tail(Log(), 6000) << "\n---- end of server log ----\n";
  }
  std::error_code ec;
  if (!dir_.empty()) fs::remove_all(dir_, ec);
}

std::string ServerProcess::Log() const { return ReadFile(log_path_); }

::testing::AssertionResult ServerProcess::Start() {
  if (running()) return ::testing::AssertionFailure() << "the server is already running";
  if (dir_.empty()) return ::testing::AssertionFailure() << "no temporary directory";
  std::error_code ec;
  fs::remove(port_file_, ec);
  if (::testing::AssertionResult r = Spawn(); !r) return r;
  return AwaitServing();
}

::testing::AssertionResult ServerProcess::Spawn() {
  std::vector<std::string> args = {ODU_SERVER_BIN, "--listen", "127.0.0.1:0", "--port-file",
                                   port_file_,     "--db",     db_path_};
  if (options_.fast_settings) {
    static const std::vector<std::pair<std::string, std::string>> kFast = {
        {"--branching", "8"},
        {"--levels", "4"},
        {"--max-keypoints", "600"},
        {"--upsample-first-octave", "false"},
        {"--calibration-queries", "40"}};
    // CLI11 refuses an option given twice: a flag in extra_args replaces the fast value.
    for (const auto& [flag, value] : kFast) {
      if (std::find(options_.extra_args.begin(), options_.extra_args.end(), flag) ==
          options_.extra_args.end()) {
        args.push_back(flag);
        args.push_back(value);
      }
    }
  }
  args.insert(args.end(), options_.extra_args.begin(), options_.extra_args.end());
  // Everything the child needs is built before fork: after it, only async-signal-safe calls.
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  std::vector<std::string> env_strings(options_.env.begin(), options_.env.end());
  std::vector<char*> envp;
  for (char** e = environ; *e != nullptr; ++e) envp.push_back(*e);
  for (std::string& e : env_strings) envp.push_back(e.data());
  envp.push_back(nullptr);
  const int log_fd = open(log_path_.c_str(), O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC, 0644);
  if (log_fd < 0) {
    return ::testing::AssertionFailure() << "open " << log_path_ << ": " << std::strerror(errno);
  }
  const int null_fd = open("/dev/null", O_RDONLY | O_CLOEXEC);
  std::string banner = "==== exec:";
  for (const std::string& a : args) banner += " " + a;
  banner += "\n";
  // Best effort: the banner is for a human reading the log.
  [[maybe_unused]] const ssize_t written = write(log_fd, banner.data(), banner.size());
  const pid_t parent = getpid();
  const pid_t pid = fork();
  if (pid < 0) {
    close(log_fd);
    close(null_fd);
    return ::testing::AssertionFailure() << "fork: " << std::strerror(errno);
  }
  if (pid == 0) {
    // The server must not outlive a test binary that crashed or was killed. (The signal
    // follows the forking thread, hence starts from the test's thread only.)
    prctl(PR_SET_PDEATHSIG, SIGKILL);
    if (getppid() != parent) _exit(126);
    sigset_t none;
    sigemptyset(&none);
    sigprocmask(SIG_SETMASK, &none, nullptr);
    signal(SIGPIPE, SIG_DFL);
    if (null_fd >= 0) dup2(null_fd, STDIN_FILENO);
    dup2(log_fd, STDOUT_FILENO);
    dup2(log_fd, STDERR_FILENO);
    close_range(3, ~0U, 0);
    execve(argv[0], argv.data(), envp.data());
    const char msg[] = "exec of odufinder-server failed\n";
    [[maybe_unused]] const ssize_t n = write(STDERR_FILENO, msg, sizeof(msg) - 1);
    _exit(127);
  }
  close(log_fd);
  if (null_fd >= 0) close(null_fd);
  pid_ = pid;
  port_ = 0;
  return ::testing::AssertionSuccess();
}

::testing::AssertionResult ServerProcess::AwaitServing() {
  const auto deadline = Clock::now() + options_.start_timeout;
  while (Clock::now() < deadline) {
    int wait_status = 0;
    if (waitpid(pid_, &wait_status, WNOHANG) == pid_) {
      const int code = Reap(wait_status);
      return ::testing::AssertionFailure()
             << "odufinder-server exited with " << code << " before serving; its log:\n"
             << Tail(Log(), 6000);
    }
    if (port_ == 0 && fs::exists(port_file_)) {
      int port = 0;
      std::ifstream(port_file_) >> port;
      if (port > 0) {
        port_ = port;
        Connect();
      }
    }
    if (port_ != 0) {
      grpc::health::v1::HealthCheckRequest req;
      grpc::health::v1::HealthCheckResponse resp;
      std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(std::chrono::seconds(1));
      grpc::Status s = health_->Check(ctx.get(), req, &resp);
      if (s.ok() && resp.status() == grpc::health::v1::HealthCheckResponse::SERVING) {
        return ::testing::AssertionSuccess();
      }
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  const std::string log = Log();
  Kill();
  return ::testing::AssertionFailure()
         << "odufinder-server did not report SERVING within " << options_.start_timeout.count()
         << " ms (port " << port_ << "); its log:\n"
         << Tail(log, 6000);
}

std::shared_ptr<grpc::Channel> ServerProcess::NewChannel() const {
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(64 << 20);
  args.SetMaxSendMessageSize(64 << 20);
  // Its own TCP connection, not one shared with the other channels of this process.
  args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
  return grpc::CreateCustomChannel(
      "127.0.0.1:" + std::to_string(port_),
      options_.credentials ? options_.credentials : grpc::InsecureChannelCredentials(), args);
}

void ServerProcess::Connect() {
  channel_ = NewChannel();
  stub_ = odufinder::v1::Odufinder::NewStub(channel_);
  health_ = grpc::health::v1::Health::NewStub(channel_);
}

int ServerProcess::Reap(int wait_status) {
  pid_ = -1;
  if (WIFEXITED(wait_status)) return WEXITSTATUS(wait_status);
  if (WIFSIGNALED(wait_status)) return 128 + WTERMSIG(wait_status);
  return -1;
}

void ServerProcess::SignalTerm() {
  if (running()) kill(pid_, SIGTERM);
}

int ServerProcess::Wait(std::chrono::milliseconds timeout) {
  if (!running()) return -1;
  const auto deadline = Clock::now() + timeout;
  for (;;) {
    int wait_status = 0;
    const pid_t r = waitpid(pid_, &wait_status, WNOHANG);
    if (r == pid_) return Reap(wait_status);
    if (r < 0 && errno != EINTR) {
      pid_ = -1;
      return -1;
    }
    if (Clock::now() >= deadline) return -1;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
}

int ServerProcess::Stop(std::chrono::milliseconds timeout) {
  if (!running()) return -1;
  Disconnect();
  SignalTerm();
  const int code = Wait(timeout);
  if (code == -1 && running()) {
    ADD_FAILURE() << "odufinder-server did not exit within " << timeout.count()
                  << " ms of SIGTERM; killing it";
    Kill();
    return -1;
  }
  return code;
}

void ServerProcess::Disconnect() {
  health_.reset();
  stub_.reset();
  channel_.reset();
}

void ServerProcess::Kill() {
  if (!running()) return;
  Disconnect();
  kill(pid_, SIGKILL);
  int wait_status = 0;
  while (waitpid(pid_, &wait_status, 0) < 0 && errno == EINTR) {
  }
  pid_ = -1;
}

::testing::AssertionResult ServerProcess::Restart() {
  const int code = Stop();
  if (code != 0) {
    return ::testing::AssertionFailure()
           << "odufinder-server exited with " << code << " on SIGTERM; its log:\n"
           << Tail(Log(), 6000);
  }
  return Start();
}

std::optional<int64_t> ServerProcess::ProcStatusKb(const std::string& field) const {
  if (!running()) return std::nullopt;
  std::ifstream in("/proc/" + std::to_string(pid_) + "/status");
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind(field + ":", 0) == 0) {
      std::istringstream s(line.substr(field.size() + 1));
      int64_t kb = 0;
      if (s >> kb) return kb;
    }
  }
  return std::nullopt;
}

}  // namespace odu::testing
