// odufinder-server: the model-library service. See `odufinder-server --help`.
//
// Start-up: open (or create) the database, load the active model and every view, then serve
// health SERVING. SIGTERM / SIGINT: health NOT_SERVING, new calls UNAVAILABLE, in-flight calls
// drained up to --drain-seconds (then health watches end and gRPC stops), WAL checkpointed,
// exit 0. SIGHUP: the tokens file is re-read at once (it is also polled every second; the TLS
// certificates are re-read by gRPC every --tls-reload-seconds).
//
// Transport: plaintext on loopback addresses only, unless --insecure; --tls-cert/--tls-key
// serve TLS, --tls-client-ca requires client certificates signed by that CA (docs/SECURITY.md).
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/security/server_credentials.h>
#include <openssl/pem.h>
#include <openssl/x509.h>
#include <signal.h>
#include <spdlog/sinks/basic_file_sink.h>
#include <spdlog/sinks/stdout_sinks.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <memory>
#include <opencv2/core/utility.hpp>
#include <string>
#include <system_error>
#include <thread>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "auth.h"
#include "backup_dir.h"
#include "health.h"
#include "http_api.h"
#include "log_format.h"
#include "metrics.h"
#include "odu/core/address.h"
#include "odu/core/model_options_flags.h"
#include "odu/library/library.h"
#include "odu/storage/postgres_store.h"
#include "odu/storage/sqlite_store.h"
#include "odu/storage/watched_store.h"
#include "service.h"
#include "tls.h"
#include "transport.h"

namespace {

// Whether glibc puts the heap on transparent huge pages (GLIBC_TUNABLES=glibc.malloc.hugetlb=1,
// set by the shipped deploy files; the kernel's THP mode must not be "never"): start-up of a
// large library is faster with them (docs/BENCHMARKS.md). One line for the start-up log.
std::string HugePagesReport() {
  const char* tunables = std::getenv("GLIBC_TUNABLES");
  const bool asked = tunables != nullptr && std::strstr(tunables, "glibc.malloc.hugetlb=1");
  std::string mode = "unknown";
  std::ifstream sys("/sys/kernel/mm/transparent_hugepage/enabled");
  std::string line;
  if (std::getline(sys, line)) {
    const size_t a = line.find('['), b = line.find(']');
    if (a != std::string::npos && b > a) mode = line.substr(a + 1, b - a - 1);
  }
  if (asked && mode != "never") {
    return "heap on transparent huge pages (glibc.malloc.hugetlb=1, kernel THP mode " + mode + ")";
  }
  return "heap on 4 KiB pages (kernel THP mode " + mode +
         (asked ? ")" : "; GLIBC_TUNABLES=glibc.malloc.hugetlb=1 starts a large library faster)");
}

// Every flag of the server. CLI11 writes into these members while parsing; the values they
// start with are the defaults --help shows.
struct ServerFlags {
  std::string listen = "127.0.0.1:50051";
  std::string db;
  std::string port_file;
  std::string log_format = "text";
  std::string log_level = "info";
  double drain_seconds = 10;
  int64_t max_message_bytes = 16 << 20;
  odu::server::ServiceOptions service;
  odu::library::LibraryOptions library;
  odu::storage::SqliteOptions store_options;
  odu::storage::PostgresOptions postgres_options;
  int retrain_lease_s = 30;
  int opencv_threads = 1;
  // Trust (docs/SECURITY.md).
  std::string tls_cert, tls_key, tls_client_ca;
  int tls_reload_seconds = 1;
  bool insecure = false;
  std::string auth_tokens;
  std::string audit_log;
  std::string metrics_listen;
  bool metrics_public = false;
  std::string http_listen, http_port_file;
  int http_threads = 8;
  // Connections (transport.h), in the flags' units.
  double min_client_ping_s = 5, keepalive_s = 60, keepalive_timeout_s = 20;
  double max_connection_idle_s = 1800, max_connection_age_s = 0, max_connection_age_grace_s = 300;
  int max_streams_per_connection = 16;
  int64_t memory_quota_mb = 512;

  odu::server::TransportOptions Transport() const {
    const auto ms = [](double s) { return static_cast<int64_t>(s * 1000); };
    odu::server::TransportOptions t;
    t.min_client_ping_interval_ms = static_cast<int>(ms(min_client_ping_s));
    t.keepalive_time_ms = static_cast<int>(ms(keepalive_s));
    t.keepalive_timeout_ms = static_cast<int>(ms(keepalive_timeout_s));
    t.max_connection_idle_ms = ms(max_connection_idle_s);
    t.max_connection_age_ms = ms(max_connection_age_s);
    t.max_connection_age_grace_ms = ms(max_connection_age_grace_s);
    t.max_streams_per_connection = max_streams_per_connection;
    t.memory_quota_bytes = memory_quota_mb << 20;
    return t;
  }
};

// Registers every flag of `f` on `app`, in the order --help lists them.
void AddServerFlags(CLI::App* app, ServerFlags* f) {
  f->service.workers = std::max(2u, std::thread::hardware_concurrency());
  app->set_config("--config", "", "TOML or INI file with any of these options (flags win)");
  app->allow_config_extras(false);  // a misspelt key is an error, not a silent default
  app->add_option("--listen", f->listen, "address to serve on, HOST:PORT (port 0 = any free port)")
      ->capture_default_str();
  app->add_option("--db", f->db,
                  "SQLite database file (created with an empty library when absent), or "
                  "postgresql://USER@HOST:PORT/DBNAME (password from PGPASSFILE / PGPASSWORD)")
      ->required();
  app->add_option("--port-file", f->port_file, "write the bound port to this file once serving");
  app->add_option("--tls-cert", f->tls_cert, "PEM certificate chain: serve TLS (with --tls-key)");
  app->add_option("--tls-key", f->tls_key, "PEM private key of --tls-cert");
  app->add_option("--tls-client-ca", f->tls_client_ca,
                  "PEM CA: require client certificates it signed (mTLS)");
  app->add_option("--tls-reload-seconds", f->tls_reload_seconds,
                  "how often the TLS files are re-read (rotation without a restart)")
      ->check(CLI::Range(1, 3600))
      ->capture_default_str();
  app->add_flag("--insecure", f->insecure,
                "allow plaintext on a non-loopback --listen (anyone on the network can call)");
  app->add_option("--auth-tokens", f->auth_tokens,
                  "tokens file (NAME TAB ROLE TAB SHA256 lines): callers need a token or a "
                  "known client certificate; without it every caller is admin");
  app->add_option("--backup-dir", f->service.backup_dir,
                  "folder Backup writes into (by file name); without it Backup is refused");
  app->add_option("--audit-log", f->audit_log,
                  "append the audit lines (one JSON object per call that changes the library) "
                  "here instead of the log");
  app->add_option("--metrics-listen", f->metrics_listen,
                  "serve Prometheus metrics over HTTP at HOST:PORT/metrics (port 0 = any free "
                  "port; off without it)");
  app->add_flag("--metrics-public", f->metrics_public,
                "allow --metrics-listen on a non-loopback address (plain HTTP, no tokens: anyone "
                "who reaches it reads call counts and caller names)");
  app->add_option("--http-listen", f->http_listen,
                  "serve the HTTP/JSON API and the operators' page at HOST:PORT (port 0 = any "
                  "free port; off without it): HTTPS with --tls-cert, the same tokens and roles "
                  "as gRPC (docs/HTTP.md); plaintext beyond loopback needs --insecure");
  app->add_option("--http-port-file", f->http_port_file,
                  "write the HTTP port to this file once serving");
  app->add_option("--http-threads", f->http_threads, "HTTP requests served at once")
      ->check(CLI::Range(1, 256))
      ->capture_default_str();
  app->add_option("--log-format", f->log_format, "text, or json: one JSON object per call")
      ->check(CLI::IsMember({"text", "json"}))
      ->capture_default_str();
  app->add_option("--log-level", f->log_level, "trace, debug, info, warn, error")
      ->check(CLI::IsMember({"trace", "debug", "info", "warn", "error"}))
      ->capture_default_str();
  app->add_option("--workers", f->service.workers, "threads decoding images and recognizing")
      ->check(CLI::Range(1, 256))
      ->capture_default_str();
  app->add_option("--max-concurrent-recognize", f->service.max_concurrent_recognize,
                  "Recognize calls queued or running; more fail with RESOURCE_EXHAUSTED")
      ->check(CLI::Range(1, 10000))
      ->capture_default_str();
  app->add_option("--max-concurrent-add-view", f->service.max_concurrent_add_view,
                  "AddView calls queued or running; more fail with RESOURCE_EXHAUSTED")
      ->check(CLI::Range(1, 10000))
      ->capture_default_str();
  app->add_option("--caller-share", f->service.caller_share,
                  "share of the Recognize and AddView slots one caller (a token's or client "
                  "certificate's name; without --auth-tokens, one connection) may hold")
      ->check(CLI::Range(0.01, 1.0))
      ->capture_default_str();
  app->add_option("--min-client-ping-seconds", f->min_client_ping_s,
                  "shortest interval between a client's pings on a connection without calls "
                  "(more often: GOAWAY too_many_pings; the client library pings every 10 s)")
      ->check(CLI::Range(1.0, 3600.0))
      ->capture_default_str();
  app->add_option("--keepalive-seconds", f->keepalive_s,
                  "the server pings a connection without calls this often")
      ->check(CLI::Range(1.0, 86400.0))
      ->capture_default_str();
  app->add_option("--keepalive-timeout-seconds", f->keepalive_timeout_s,
                  "and closes it when the ping is not answered in time")
      ->check(CLI::Range(1.0, 3600.0))
      ->capture_default_str();
  app->add_option("--max-connection-idle-seconds", f->max_connection_idle_s,
                  "close a connection without calls for this long (0 = never)")
      ->check(CLI::Range(0.0, 2e6))
      ->capture_default_str();
  app->add_option("--max-connection-age-seconds", f->max_connection_age_s,
                  "ask a connection this old to go, so clients spread over replicas (0 = never)")
      ->check(CLI::Range(0.0, 2e6))
      ->capture_default_str();
  app->add_option("--max-connection-age-grace-seconds", f->max_connection_age_grace_s,
                  "how long an aged connection's calls may still run")
      ->check(CLI::Range(0.0, 2e6))
      ->capture_default_str();
  app->add_option("--max-streams-per-connection", f->max_streams_per_connection,
                  "calls one connection may have open at once (HTTP/2 streams)")
      ->check(CLI::Range(1, 10000))
      ->capture_default_str();
  app->add_option("--memory-quota-mb", f->memory_quota_mb,
                  "memory gRPC may hold for all connections' buffers, received requests "
                  "included; above it streams are refused with RESOURCE_EXHAUSTED (0 = unbounded)")
      ->check(CLI::Range(int64_t{0}, int64_t{1} << 20))
      ->capture_default_str();
  app->add_option("--max-message-bytes", f->max_message_bytes,
                  "largest request accepted; larger ones get RESOURCE_EXHAUSTED")
      ->check(CLI::Range(int64_t{1} << 16, int64_t{1} << 30))
      ->capture_default_str();
  app->add_option("--max-image-pixels", f->service.image_limits.max_pixels,
                  "largest image (width x height) accepted, read from its header")
      ->capture_default_str();
  app->add_option("--max-recognize-pixels", f->service.recognize_max_pixels,
                  "largest Recognize image (width x height): robot crops are small")
      ->check(CLI::Range(int64_t{1}, int64_t{1} << 30))
      ->capture_default_str();
  app->add_option("--max-image-side", f->service.image_limits.max_side,
                  "longest image side accepted, pixels")
      ->capture_default_str();
  app->add_option("--drain-seconds", f->drain_seconds,
                  "on SIGTERM/SIGINT, how long in-flight calls may finish")
      ->check(CLI::Range(0.0, 3600.0))
      ->capture_default_str();
  app->add_option("--feature-cache-views", f->library.feature_cache_views,
                  "views whose keypoints and descriptors stay in memory (~200 KB each)")
      ->capture_default_str();
  app->add_option("--calibration-queries", f->library.calibration_queries,
                  "warped stored images a retrain fits the confidence model on (0 = none)")
      ->capture_default_str();
  app->add_option("--keep-models", f->library.keep_models,
                  "replaced models whose rows (tree, parameters) are kept as history; failed and "
                  "cancelled retrains' models are always deleted")
      ->check(CLI::Range(0, 1000))
      ->capture_default_str();
  app->add_option("--replica-name", f->library.replica_name,
                  "PostgreSQL --db (replicas): this server's name in the fleet-wide retrain "
                  "lease and in what other servers answer (default: the host name)");
  app->add_option("--follow-poll-ms", f->library.follow_poll_ms,
                  "PostgreSQL --db (replicas): longest wait between reads of the change log "
                  "(NOTIFY wakes the server sooner)")
      ->check(CLI::Range(10, 60000))
      ->capture_default_str();
  app->add_option("--retrain-lease-seconds", f->retrain_lease_s,
                  "PostgreSQL --db (replicas): the retrain lease, renewed every third of it; a "
                  "server that dies mid-retrain blocks other retrains this long")
      ->check(CLI::Range(1, 3600))
      ->capture_default_str();
  app->add_option("--retrain-threads", f->library.retrain_threads, "threads of the tree build")
      ->check(CLI::Range(1, 256))
      ->capture_default_str();
  app->add_option("--load-threads", f->library.load_threads,
                  "threads indexing the views at start-up and after a retrain's index pass")
      ->check(CLI::Range(1, 256))
      ->capture_default_str();
  app->add_option("--read-ahead-threads", f->store_options.prefetch_threads,
                  "connections reading the library ahead of the start-up's scan, so that several "
                  "disk reads are in flight on a cold start (0 = none)")
      ->check(CLI::Range(0, 16))
      ->capture_default_str();
  app->add_option("--pg-connections", f->postgres_options.connections,
                  "PostgreSQL --db: idle connections kept open (more open when calls need them)")
      ->check(CLI::Range(1, 64))
      ->capture_default_str();
  app->add_option("--pg-lock-timeout-ms", f->postgres_options.lock_timeout_ms,
                  "PostgreSQL --db: how long a write waits for another server's write, then "
                  "fails UNAVAILABLE having changed nothing")
      ->check(CLI::Range(1, 600000))
      ->capture_default_str();
  app->add_option("--opencv-threads", f->opencv_threads,
                  "threads one call's SIFT may use (1 = each call on one core: the most calls/s "
                  "when several robots or ROIs are in flight; 0 = one per core: a lone call is "
                  "answered sooner, but concurrent calls scale poorly)")
      ->check(CLI::Range(0, 256))
      ->capture_default_str();
  app->add_option("--min-confidence", f->library.recognizer.min_confidence,
                  "confidence an object needs to be accepted")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  // The first model's options (a retrain starts from the current model's and changes those its
  // request sets): every model option, from core/model_options.h.
  odu::core::AddModelOptionFlags(
      app->add_option_group("first model", "options of the model the first retrain builds"),
      &f->library.model);
}

// Signals are taken synchronously by the calling thread; every thread started later inherits
// the mask, so no handler runs in the middle of gRPC or SQLite.
sigset_t BlockStopSignals() {
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);
  return signals;
}

// The process's logger (the service writes its call lines to it too) and the free-text lines
// of start-up and shutdown, in the format --log-format chose (log_format.h).
struct ServerLog {
  std::shared_ptr<spdlog::logger> logger;
  bool json = false;

  void Info(const std::string& m) const { logger->info("{}", odu::server::MessageBody(json, m)); }
  void Warn(const std::string& m) const { logger->warn("{}", odu::server::MessageBody(json, m)); }
  void Error(const std::string& m) const { logger->error("{}", odu::server::MessageBody(json, m)); }
};

ServerLog StartLogging(const ServerFlags& f) {
  ServerLog log{spdlog::stderr_logger_mt("odufinder"), f.log_format == "json"};
  log.logger->set_pattern(log.json ? odu::server::kJsonLogPattern : odu::server::kTextLogPattern);
  log.logger->set_level(spdlog::level::from_str(f.log_level));
  log.logger->flush_on(spdlog::level::info);
  return log;
}

// OpenCV's thread pool is the process's: the setting holds for every call (docs/BENCHMARKS.md,
// throughput).
void SetOpenCvThreads(int opencv_threads, const ServerLog& log) {
  if (opencv_threads > 0) cv::setNumThreads(opencv_threads);
  log.Info("OpenCV: " + std::to_string(cv::getNumThreads()) + " thread" +
           (cv::getNumThreads() == 1 ? "" : "s") + " per call (--opencv-threads " +
           std::to_string(opencv_threads) + (opencv_threads == 0 ? ": one per core)" : ")"));
}

// Opens (or creates) the database and loads the active model and every view.
// `*watched` is set to the store's health watcher (owned by the library).
absl::StatusOr<std::unique_ptr<odu::library::Library>> OpenLibrary(
    const ServerFlags& f, const ServerLog& log, odu::storage::WatchedStore** watched) {
  const auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<std::unique_ptr<odu::storage::Store>> store =
      odu::storage::IsPostgresUri(f.db) ? odu::storage::OpenPostgresStore(f.db, f.postgres_options)
                                        : odu::storage::OpenSqliteStore(f.db, f.store_options);
  if (!store.ok()) {
    return absl::Status(store.status().code(), "cannot open database " + f.db + ": " +
                                                   std::string(store.status().message()));
  }
  auto watching = std::make_unique<odu::storage::WatchedStore>(*std::move(store));
  *watched = watching.get();
  odu::library::LibraryOptions options = f.library;
  options.retrain_lease_ms = f.retrain_lease_s * 1000;
  if (options.replica_name.empty()) {
    char host[256] = {};
    if (::gethostname(host, sizeof(host) - 1) == 0) options.replica_name = host;
  }
  absl::StatusOr<std::unique_ptr<odu::library::Library>> lib = odu::library::Library::Open(
      std::move(watching), options, [&log](const std::string& m) { log.Info(m); });
  if (!lib.ok()) {
    return absl::Status(lib.status().code(), "cannot load the library from " + f.db + ": " +
                                                 std::string(lib.status().message()));
  }
  if ((*lib)->replicated()) {
    log.Info("shared store: replica \"" + options.replica_name +
             "\" follows the other servers' changes (one retrain at a time fleet-wide)");
  }
  log.Info(
      "library loaded in " +
      std::to_string(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count()) +
      " s");
  return lib;
}

// A start-up check of a PEM file: it parses as what it should be. gRPC would only log each
// failed handshake.
absl::Status CheckPem(const std::string& path, const char* flag, bool key) {
  FILE* fp = std::fopen(path.c_str(), "r");
  if (fp == nullptr) {
    return absl::InvalidArgumentError(
        absl::StrCat(flag, " ", path, ": cannot open: ", std::generic_category().message(errno)));
  }
  bool ok = false;
  if (key) {
    EVP_PKEY* k = PEM_read_PrivateKey(fp, nullptr, nullptr, nullptr);
    ok = k != nullptr;
    EVP_PKEY_free(k);
  } else {
    X509* c = PEM_read_X509(fp, nullptr, nullptr, nullptr);
    ok = c != nullptr;
    X509_free(c);
  }
  std::fclose(fp);
  if (!ok) {
    return absl::InvalidArgumentError(
        absl::StrCat(flag, " ", path, " is not a PEM ", key ? "private key" : "certificate"));
  }
  return absl::OkStatus();
}

// The transport flags, checked: TLS files that parse, and plaintext beyond loopback only with
// --insecure.
absl::Status CheckTransport(const ServerFlags& f) {
  if (f.tls_cert.empty() != f.tls_key.empty()) {
    return absl::InvalidArgumentError("--tls-cert and --tls-key go together");
  }
  if (!f.tls_client_ca.empty() && f.tls_cert.empty()) {
    return absl::InvalidArgumentError("--tls-client-ca (mTLS) needs --tls-cert and --tls-key");
  }
  if (!f.tls_cert.empty()) {
    if (absl::Status s = CheckPem(f.tls_cert, "--tls-cert", false); !s.ok()) return s;
    if (absl::Status s = CheckPem(f.tls_key, "--tls-key", true); !s.ok()) return s;
    if (!f.tls_client_ca.empty()) {
      if (absl::Status s = CheckPem(f.tls_client_ca, "--tls-client-ca", false); !s.ok()) return s;
    }
  }
  if (!f.http_listen.empty() && f.tls_cert.empty() &&
      !odu::core::IsLoopbackAddress(f.http_listen) && !f.insecure) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--http-listen ", f.http_listen,
        " is not a loopback address and there is no TLS: anyone on the network could read "
        "tokens and call it in plaintext. Give --tls-cert and --tls-key (the HTTP API serves "
        "HTTPS with them), listen on 127.0.0.1, or pass --insecure on a network you trust"));
  }
  if (f.tls_cert.empty() && !odu::core::IsLoopbackAddress(f.listen) && !f.insecure) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--listen ", f.listen,
        " is not a loopback address and the server has no TLS: anyone who reaches it could "
        "call it in plaintext. Give --tls-cert and --tls-key (docs/SECURITY.md), listen on "
        "127.0.0.1, or pass --insecure on a network you trust"));
  }
  return absl::OkStatus();
}

std::shared_ptr<grpc::ServerCredentials> ServerCredentials(const ServerFlags& f) {
  if (f.tls_cert.empty()) return grpc::InsecureServerCredentials();
  return odu::server::TlsServerCredentials(f.tls_cert, f.tls_key, f.tls_client_ca,
                                           static_cast<unsigned>(f.tls_reload_seconds));
}

// The gRPC server with our services, listening; null (or *port 0) when it cannot listen.
std::unique_ptr<grpc::Server> StartServer(const ServerFlags& f, grpc::Service* service,
                                          odu::server::HealthService* health, int* port) {
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  builder.AddListeningPort(f.listen, ServerCredentials(f), port);
  odu::server::ApplyTransport(f.Transport(), &builder);
  builder.SetMaxReceiveMessageSize(static_cast<int>(f.max_message_bytes));
  builder.SetMaxSendMessageSize(static_cast<int>(f.max_message_bytes));
  builder.RegisterService(service);
  builder.RegisterService(health);
  return builder.BuildAndStart();
}

// Health "odufinder.storage" from the store's write faults, polled once a second by the main
// loop: NOT_SERVING from a fault, and while faulty a probe write every 5 s, so that health
// comes back once the disk has room again even if no caller writes.
class StorageWatch {
 public:
  StorageWatch(odu::storage::WatchedStore& store, odu::server::HealthService& health,
               const ServerLog& log)
      : store_(store), health_(health), log_(log) {}

  void Poll() {
    const auto now = std::chrono::steady_clock::now();
    if (!store_.writable() && now - last_probe_ >= std::chrono::seconds(5)) {
      last_probe_ = now;
      (void)store_.ProbeWrite();
    }
    const bool writable = store_.writable();
    if (writable == reported_) return;
    reported_ = writable;
    health_.SetStorageWritable(writable);
    if (writable) {
      log_.Info("storage writes again: health odufinder.storage SERVING");
    } else {
      log_.Error(absl::StrCat("storage cannot write (", store_.write_faults(),
                              " faults so far; last: ", store_.last_fault(),
                              "): health odufinder.storage NOT_SERVING; Recognize still served"));
    }
  }

 private:
  odu::storage::WatchedStore& store_;
  odu::server::HealthService& health_;
  const ServerLog& log_;
  bool reported_ = true;
  std::chrono::steady_clock::time_point last_probe_{};
};

// Health NOT_SERVING, in-flight calls drained up to drain_seconds, then gRPC stopped.
void DrainAndStop(double drain_seconds, odu::server::Service& service,
                  odu::server::HealthService& health, grpc::Server& server, const ServerLog& log) {
  const auto drain = std::chrono::milliseconds(static_cast<int64_t>(drain_seconds * 1000));
  const auto drain_start = std::chrono::steady_clock::now();
  health.SetServing(false);
  // Calls still arriving get UNAVAILABLE from our handlers while gRPC serves on, a running
  // retrain is abandoned; only once the calls are done and a quiet spell passed (or at the
  // deadline) does gRPC stop (service.h, Drain).
  const int running = service.Drain(drain_start + drain, std::chrono::milliseconds(500));
  const double drained_s =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - drain_start).count();
  if (running > 0) {
    log.Warn(
        absl::StrFormat("%d call%s still running at the drain deadline (%.1f s); "
                        "gRPC cancels them",
                        running, running == 1 ? "" : "s", drain_seconds));
  } else {
    log.Info(absl::StrFormat("drained in %.2f s", drained_s));
  }
  health.Shutdown();  // watch streams end now
  // No call of ours is running now (or the deadline came): what is left are idle connections
  // and calls refused in microseconds. gRPC 1.51's Shutdown waits for every client connection
  // to close, which idle robots never do, so each exit took the full --drain-seconds; give it
  // half a second to flush the last answers, then it closes them.
  const auto left = std::clamp<std::chrono::steady_clock::duration>(
      drain_start + drain - std::chrono::steady_clock::now(),
      std::chrono::steady_clock::duration::zero(), std::chrono::milliseconds(500));
  server.Shutdown(std::chrono::system_clock::now() + left);
  server.Wait();
}

// A start-up failure: one line on stderr, and the exit status.
int Fail(const absl::Status& s, int exit_status) {
  std::cerr << "odufinder-server: " << s.message() << "\n";
  return exit_status;
}

int Main(int argc, char** argv) {
  CLI::App app{"odufinder-server: the ODUfinder model-library service (gRPC)"};
  ServerFlags flags;
  AddServerFlags(&app, &flags);
  app.set_version_flag("--version", "odufinder-server " ODU_VERSION);
  CLI11_PARSE(app, argc, argv);

  const sigset_t signals = BlockStopSignals();
  const ServerLog log = StartLogging(flags);
  flags.service.json_logs = log.json;
  if (absl::Status s = flags.Transport().Validate(); !s.ok()) return Fail(s, 2);
  if (absl::Status s = flags.service.image_limits.Validate(); !s.ok()) return Fail(s, 2);
  if (absl::Status s = flags.library.model.Validate(); !s.ok()) return Fail(s, 2);
  if (absl::Status s = odu::library::CheckRetrainBounds(flags.library.model); !s.ok()) {
    return Fail(s, 2);
  }
  if (absl::Status s = CheckTransport(flags); !s.ok()) return Fail(s, 2);
  if (!flags.metrics_listen.empty() && !odu::core::IsLoopbackAddress(flags.metrics_listen) &&
      !flags.metrics_public) {
    return Fail(absl::InvalidArgumentError(absl::StrCat(
                    "--metrics-listen ", flags.metrics_listen,
                    " is not a loopback address: metrics are plain HTTP without tokens; "
                    "pass --metrics-public to serve them there anyway")),
                2);
  }
  if (!flags.metrics_listen.empty()) {
    flags.service.metrics = std::make_shared<odu::server::Metrics>();
  }
  if (!flags.auth_tokens.empty()) {
    absl::StatusOr<std::unique_ptr<odu::server::TokenFile>> tokens =
        odu::server::TokenFile::Open(flags.auth_tokens);
    if (!tokens.ok()) return Fail(tokens.status(), 2);
    flags.service.tokens = *std::move(tokens);
  }
  if (!flags.service.backup_dir.empty()) {
    if (absl::Status s = odu::server::CheckBackupDir(flags.service.backup_dir); !s.ok()) {
      return Fail(s, 2);
    }
  }
  if (!flags.audit_log.empty()) {
    try {
      flags.service.audit = spdlog::basic_logger_mt("audit", flags.audit_log);
    } catch (const spdlog::spdlog_ex& e) {
      return Fail(absl::InvalidArgumentError("--audit-log " + flags.audit_log + ": " + e.what()),
                  2);
    }
    flags.service.audit->set_pattern("%v");
    flags.service.audit->flush_on(spdlog::level::info);
  }
  if (flags.tls_cert.empty() && !odu::core::IsLoopbackAddress(flags.listen)) {
    log.Warn("--insecure: serving PLAINTEXT on " + flags.listen +
             ": anyone who reaches it can read the traffic and call it");
  }
  log.Info(absl::StrCat(
      "transport: ",
      flags.tls_cert.empty() ? "plaintext"
                             : (flags.tls_client_ca.empty() ? "TLS"
                                                            : "mTLS (client certificates "
                                                              "signed by " +
                                                                  flags.tls_client_ca + ")"),
      "; callers: ",
      flags.service.tokens == nullptr
          ? "every caller is admin (no --auth-tokens)"
          : absl::StrCat(flags.service.tokens->table()->tokens(), " tokens, ",
                         flags.service.tokens->table()->certificates(), " certificate names from ",
                         flags.auth_tokens),
      "; backups: ",
      flags.service.backup_dir.empty() ? "refused (no --backup-dir)" : flags.service.backup_dir));

  log.Info(HugePagesReport());
  SetOpenCvThreads(flags.opencv_threads, log);
  odu::storage::WatchedStore* storage = nullptr;
  absl::StatusOr<std::unique_ptr<odu::library::Library>> lib = OpenLibrary(flags, log, &storage);
  if (!lib.ok()) return Fail(lib.status(), 1);
  if (!flags.http_listen.empty()) {
    // What lets the HTTP gateway vouch for the client certificates it verified (service.h).
    absl::StatusOr<std::string> secret = odu::server::NewToken();
    if (!secret.ok()) return Fail(secret.status(), 1);
    flags.service.in_process_secret = *std::move(secret);
  }
  absl::StatusOr<std::unique_ptr<odu::server::Service>> svc =
      odu::server::Service::Create(**lib, flags.service, log.logger);
  if (!svc.ok()) return Fail(svc.status(), 1);
  std::unique_ptr<odu::server::MetricsServer> metrics_server;
  if (flags.service.metrics) {
    odu::library::Library* library = lib->get();
    absl::StatusOr<std::unique_ptr<odu::server::MetricsServer>> m =
        odu::server::MetricsServer::Start(
            flags.metrics_listen, *flags.service.metrics, [library, storage] {
              const odu::library::LibraryStats st = library->Stats();
              odu::server::ScrapeValues v;
              v.model_version = static_cast<double>(st.model_version);
              v.views = static_cast<double>(st.views);
              v.objects = static_cast<double>(st.objects);
              v.words = static_cast<double>(st.words);
              v.index_bytes = static_cast<double>(st.memory_bytes);
              if (st.retrain) {
                v.retrain_phase = st.retrain->phase;
                v.retrain_done = static_cast<double>(st.retrain->done);
                v.retrain_total = static_cast<double>(st.retrain->total);
              }
              v.storage_writable = storage->writable() ? 1 : 0;
              v.storage_write_faults = static_cast<double>(storage->write_faults());
              return v;
            });
    if (!m.ok()) return Fail(m.status(), 2);
    metrics_server = *std::move(m);
    log.Info(absl::StrCat("metrics on http://",
                          flags.metrics_listen.substr(0, flags.metrics_listen.rfind(':')), ":",
                          metrics_server->port(), "/metrics"));
  }
  odu::server::HealthService health;  // ours, not gRPC's default (health.h says why)
  int port = 0;
  std::unique_ptr<grpc::Server> server = StartServer(flags, svc->get(), &health, &port);
  if (!server || port == 0) {
    return Fail(absl::UnavailableError("cannot listen on " + flags.listen), 1);
  }
  health.SetServing(true);
  log.Info("serving on port " + std::to_string(port) + " (" + flags.listen + "), database " +
           flags.db);
  if (!flags.port_file.empty()) {
    // Written through a rename so a reader never sees half a number.
    std::ofstream(flags.port_file + ".tmp") << port << "\n";
    std::rename((flags.port_file + ".tmp").c_str(), flags.port_file.c_str());
  }

  std::unique_ptr<odu::server::HttpApi> http;
  if (!flags.http_listen.empty()) {
    odu::server::HttpOptions h;
    h.listen = flags.http_listen;
    h.tls_cert = flags.tls_cert;
    h.tls_key = flags.tls_key;
    h.tls_client_ca = flags.tls_client_ca;
    h.tls_reload_seconds = flags.tls_reload_seconds;
    h.max_body_bytes = std::min<size_t>(flags.service.image_limits.max_bytes,
                                        static_cast<size_t>(flags.max_message_bytes));
    h.threads = flags.http_threads;
    h.json_logs = log.json;
    h.in_process_secret = flags.service.in_process_secret;
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(static_cast<int>(flags.max_message_bytes));
    args.SetMaxSendMessageSize(static_cast<int>(flags.max_message_bytes));
    absl::StatusOr<std::unique_ptr<odu::server::HttpApi>> started =
        odu::server::HttpApi::Start(h, server->InProcessChannel(args), log.logger);
    if (!started.ok()) {
      DrainAndStop(0, **svc, health, *server, log);
      return Fail(started.status(), 2);
    }
    http = *std::move(started);
    std::string host = flags.http_listen.substr(0, flags.http_listen.rfind(':'));
    log.Info(absl::StrCat("HTTP API and page on ", http->tls() ? "https://" : "http://", host, ":",
                          http->port(), "/"));
    if (!flags.http_port_file.empty()) {
      std::ofstream(flags.http_port_file + ".tmp") << http->port() << "\n";
      std::rename((flags.http_port_file + ".tmp").c_str(), flags.http_port_file.c_str());
    }
  }

  int sig = 0;
  StorageWatch storage_watch(*storage, health, log);
  for (;;) {
    const timespec poll{1, 0};
    sig = sigtimedwait(&signals, nullptr, &poll);
    if (sig == SIGTERM || sig == SIGINT) break;
    storage_watch.Poll();
    if (sig == SIGHUP) {
      log.Info(absl::StrCat(
          "SIGHUP: re-reading ",
          flags.auth_tokens.empty() ? "nothing (no --auth-tokens)" : flags.auth_tokens,
          flags.tls_cert.empty()
              ? ""
              : absl::StrCat("; TLS files are re-read every ", flags.tls_reload_seconds, " s")));
    }
    if (flags.service.tokens != nullptr) {
      bool changed = false;
      absl::Status s = flags.service.tokens->Reload(sig == SIGHUP, &changed);
      if (!s.ok()) {
        log.Error("tokens file not reloaded, the previous one stays in use: " +
                  std::string(s.message()));
      } else if (changed) {
        log.Info(absl::StrCat("tokens file ", flags.auth_tokens,
                              " reloaded: ", flags.service.tokens->table()->tokens(), " tokens, ",
                              flags.service.tokens->table()->certificates(), " certificate names"));
      }
    }
  }
  log.Info(std::string("signal ") + (sig == SIGTERM ? "SIGTERM" : "SIGINT") + ": draining");
  // HTTP first: its requests in flight are answered while the gRPC service still serves them.
  if (http) http->Stop();
  DrainAndStop(flags.drain_seconds, **svc, health, *server, log);
  if (absl::Status s = (*lib)->store().Checkpoint(); !s.ok()) {
    log.Error("WAL checkpoint failed: " + std::string(s.message()));
    return 1;
  }
  log.Info("stopped");
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  // Nothing of ours throws; gRPC, OpenCV and CLI11 can. A message and exit 1, not terminate.
  try {
    return Main(argc, argv);
  } catch (const std::exception& e) {
    std::cerr << "odufinder-server: " << e.what() << "\n";
  } catch (...) {
    std::cerr << "odufinder-server: an unknown exception\n";
  }
  return 1;
}
