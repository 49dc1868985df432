// The gRPC target of ClientOptions::address. Private to odu_client (tests include it).
#pragma once

#include <string>

#include "absl/status/statusor.h"

namespace odu::client::internal {

// One address is gRPC's own syntax, passed through (HOST:PORT, dns:///NAME:PORT, unix:PATH).
// A comma-separated list of HOST:PORT (replicas) becomes gRPC's static list, "ipv4:A:P,B:P"
// (or "ipv6:[A]:P,..."): IP literals as given, host names resolved now (IPv4), once; a name
// whose records change is better given alone as dns:///NAME:PORT, which gRPC re-resolves.
// INVALID_ARGUMENT for an entry that is not HOST:PORT or a list mixing IPv4 and IPv6;
// UNAVAILABLE for a name that does not resolve.
absl::StatusOr<std::string> ChannelTarget(const std::string& address);

}  // namespace odu::client::internal
