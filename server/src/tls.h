// The server's TLS credentials for --tls-cert/--tls-key[/--tls-client-ca]: gRPC's
// file-watching provider, so that rotated files are picked up (docs/SECURITY.md). Shared by
// odufinder-server and bench_tls, so that the benchmark measures what the server ships.
#pragma once

#include <grpcpp/security/server_credentials.h>

#include <memory>
#include <string>

namespace odu::server {

// Re-reads the files every `reload_seconds` and uses what it read for new handshakes; the
// connections already up keep theirs. An empty `client_ca` asks for no client certificate;
// otherwise one signed by it is required (mTLS).
std::shared_ptr<grpc::ServerCredentials> TlsServerCredentials(const std::string& cert,
                                                              const std::string& key,
                                                              const std::string& client_ca,
                                                              unsigned reload_seconds);

}  // namespace odu::server
