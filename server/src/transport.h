// The server's connection-level limits: the keepalive ping policy, connection idle and age
// limits, HTTP/2 streams per connection, and gRPC's memory quota (docs/FLEET.md, "Load and
// connections"). Shared by odufinder-server and the tests and benchmarks that build a server
// in process, so that they run with what the server ships.
#pragma once

#include <grpcpp/server_builder.h>

#include <cstdint>

#include "absl/status/status.h"

namespace odu::server {

struct TransportOptions {
  // The shortest interval between a client's pings on a connection without calls that the
  // server tolerates; pings more often are "strikes", and two strikes close the connection
  // (GOAWAY too_many_pings). The client library pings every 10 s (ClientOptions): this must
  // stay below that.
  int min_client_ping_interval_ms = 5000;
  // The server's own pings on an idle connection (to find robots that vanished without a FIN),
  // and how long it waits for the answer before it closes the connection.
  int keepalive_time_ms = 60000;
  int keepalive_timeout_ms = 20000;
  // A connection without calls for this long is closed (GOAWAY; the client reconnects on its
  // next call). 0 = never. An idle robot's keepalive pings do not count as calls.
  int64_t max_connection_idle_ms = 30 * 60 * 1000;
  // A connection older than this is asked to go (GOAWAY) so that clients spread over new
  // replicas; its calls get `max_connection_age_grace_ms` to finish. 0 = never.
  int64_t max_connection_age_ms = 0;
  int64_t max_connection_age_grace_ms = 5 * 60 * 1000;
  // Calls one connection may have open at once (HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS); more
  // wait in the client until one ends.
  int max_streams_per_connection = 16;
  // The bytes gRPC may hold for every connection's buffers together (received messages not yet
  // handed to a handler among them). Above it gRPC shrinks flow-control windows and, when that
  // is not enough, cancels streams with RESOURCE_EXHAUSTED. 0 = gRPC's default (unbounded).
  int64_t memory_quota_bytes = int64_t{512} << 20;

  absl::Status Validate() const;  // INVALID_ARGUMENT naming the value
};

// Sets `options` on `builder` (channel arguments and a resource quota).
void ApplyTransport(const TransportOptions& options, grpc::ServerBuilder* builder);

}  // namespace odu::server
