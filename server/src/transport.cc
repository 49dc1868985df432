#include "transport.h"

#include <grpcpp/resource_quota.h>

#include <limits>

#include "absl/strings/str_cat.h"

namespace odu::server {
namespace {

constexpr int64_t kMaxMs = std::numeric_limits<int>::max();

absl::Status CheckMs(const char* name, int64_t value, int64_t min, int64_t max) {
  if (value < min || value > max) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, " is ", value, " ms, must be ", min, "..", max));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status TransportOptions::Validate() const {
  for (const absl::Status& s :
       {CheckMs("min_client_ping_interval", min_client_ping_interval_ms, 1000, 3600 * 1000),
        CheckMs("keepalive_time", keepalive_time_ms, 1000, 24 * 3600 * 1000),
        CheckMs("keepalive_timeout", keepalive_timeout_ms, 1000, 3600 * 1000),
        CheckMs("max_connection_idle", max_connection_idle_ms, 0, kMaxMs),
        CheckMs("max_connection_age", max_connection_age_ms, 0, kMaxMs),
        CheckMs("max_connection_age_grace", max_connection_age_grace_ms, 0, kMaxMs)}) {
    if (!s.ok()) return s;
  }
  if (max_connection_idle_ms > 0 && max_connection_idle_ms < 1000) {
    return absl::InvalidArgumentError(absl::StrCat(
        "max_connection_idle is ", max_connection_idle_ms, " ms, must be 0 (never) or >= 1000"));
  }
  if (max_connection_age_ms > 0 && max_connection_age_ms < 1000) {
    return absl::InvalidArgumentError(absl::StrCat("max_connection_age is ", max_connection_age_ms,
                                                   " ms, must be 0 (never) or >= 1000"));
  }
  if (max_streams_per_connection < 1 || max_streams_per_connection > 10000) {
    return absl::InvalidArgumentError(absl::StrCat(
        "max_streams_per_connection is ", max_streams_per_connection, ", must be 1..10000"));
  }
  if (memory_quota_bytes != 0 && memory_quota_bytes < (int64_t{16} << 20)) {
    return absl::InvalidArgumentError(absl::StrCat("memory_quota is ", memory_quota_bytes,
                                                   " bytes, must be 0 (unbounded) or >= 16 MiB"));
  }
  return absl::OkStatus();
}

void ApplyTransport(const TransportOptions& o, grpc::ServerBuilder* builder) {
  builder->AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS,
                              o.min_client_ping_interval_ms);
  // Clients may ping a connection without calls (the client library does: it keeps the
  // robot's NAT and access-point state alive and finds dead links).
  builder->AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  builder->AddChannelArgument(GRPC_ARG_HTTP2_MAX_PING_STRIKES, 2);
  builder->AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, o.keepalive_time_ms);
  builder->AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, o.keepalive_timeout_ms);
  // The server's pings go on without calls too: a vanished robot's connection is found.
  builder->AddChannelArgument(GRPC_ARG_HTTP2_MAX_PINGS_WITHOUT_DATA, 0);
  if (o.max_connection_idle_ms > 0) {
    builder->AddChannelArgument(GRPC_ARG_MAX_CONNECTION_IDLE_MS,
                                static_cast<int>(o.max_connection_idle_ms));
  }
  if (o.max_connection_age_ms > 0) {
    builder->AddChannelArgument(GRPC_ARG_MAX_CONNECTION_AGE_MS,
                                static_cast<int>(o.max_connection_age_ms));
    builder->AddChannelArgument(GRPC_ARG_MAX_CONNECTION_AGE_GRACE_MS,
                                static_cast<int>(o.max_connection_age_grace_ms));
  }
  builder->AddChannelArgument(GRPC_ARG_MAX_CONCURRENT_STREAMS, o.max_streams_per_connection);
  if (o.memory_quota_bytes > 0) {
    grpc::ResourceQuota quota("odufinder-server");
    quota.Resize(static_cast<size_t>(o.memory_quota_bytes));
    builder->SetResourceQuota(quota);
  }
}

}  // namespace odu::server
