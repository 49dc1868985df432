// The HTTP/JSON API and the operators' page (--http-listen; docs/HTTP.md). Every request is
// served by calling the gRPC service through the server's in-process channel, with the
// request's bearer token, so that HTTP callers pass the same token and role checks, admission
// limits, call logs and metrics as gRPC callers; the JSON is the CLI's (client_json.h).
//
// Browsers: a request whose Origin header names another site is refused (403), POST bodies
// must carry their real content type (image/... or application/octet-stream for images,
// application/json for the rest: a cross-site form cannot send those without a CORS preflight,
// which this server never grants), and on a loopback --http-listen the Host header must be a
// loopback name or address (no DNS rebinding onto 127.0.0.1).
#pragma once

#include <grpcpp/channel.h>

#include <memory>
#include <string>
#include <thread>

#include "absl/status/statusor.h"

namespace httplib {
class Server;
}
namespace spdlog {
class logger;
}

namespace odu::server {

struct HttpOptions {
  std::string listen;  // HOST:PORT; port 0 = any free port
  // TLS (the gRPC listener's --tls-cert / --tls-key / --tls-client-ca): HTTPS when cert is set;
  // with client_ca, a client certificate signed by it is required.
  std::string tls_cert, tls_key, tls_client_ca;
  // The TLS files are re-read when they change (size, time or inode), checked on a handshake
  // at most this often: rotation without a restart, as for gRPC (--tls-reload-seconds).
  int tls_reload_seconds = 1;
  size_t max_body_bytes = 32 << 20;  // larger bodies: 413
  int threads = 8;                   // requests served at once
  double deadline_s = 30;            // of each gRPC call made for a request
  bool json_logs = false;            // one line per request, as the service's log lines
  // ServiceOptions::in_process_secret: a verified client certificate's name goes to the service
  // with it, as the caller's identity. Empty: client certificates are checked, not identities.
  std::string in_process_secret;
};

class HttpApi {
 public:
  // Binds and starts serving on a thread of its own. INVALID_ARGUMENT for a bad listen
  // address or unreadable TLS files, UNAVAILABLE when the address cannot be bound.
  static absl::StatusOr<std::unique_ptr<HttpApi>> Start(
      const HttpOptions& options, const std::shared_ptr<grpc::Channel>& channel,
      const std::shared_ptr<spdlog::logger>& log);
  ~HttpApi();  // Stop()
  int port() const { return port_; }
  bool tls() const { return tls_; }
  // Stops accepting connections and returns once the requests being served are answered (they
  // still reach the gRPC service, which must be serving until then).
  void Stop();

 private:
  class TlsFiles;
  HttpApi();
  std::unique_ptr<TlsFiles> tls_files_;  // outlives http_ (its SSL_CTX calls into it)
  std::unique_ptr<httplib::Server> http_;
  std::thread thread_;
  int port_ = 0;
  bool tls_ = false;
};

}  // namespace odu::server
