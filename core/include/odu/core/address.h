// Whether a gRPC address names this machine only. Header only: the server (which refuses to
// serve plaintext beyond loopback) and the client library (which refuses to send a token in
// plaintext beyond it) share it without linking each other.
#pragma once

#include <string_view>

namespace odu::core {

// The host part of HOST:PORT, [IPV6]:PORT or dns:///HOST:PORT; the whole text when it has no
// port.
inline std::string_view AddressHost(std::string_view address) {
  if (address.substr(0, 7) == "dns:///") address.remove_prefix(7);
  if (address.substr(0, 5) == "ipv4:") address.remove_prefix(5);
  if (address.substr(0, 5) == "ipv6:") address.remove_prefix(5);
  if (!address.empty() && address.front() == '[') {
    const size_t end = address.find(']');
    return end == std::string_view::npos ? address : address.substr(1, end - 1);
  }
  const size_t colon = address.rfind(':');
  // More than one colon without brackets: an IPv6 literal without a port.
  if (colon != std::string_view::npos && address.find(':') == colon) {
    return address.substr(0, colon);
  }
  return address;
}

// True for localhost, 127.0.0.0/8, ::1 and unix: sockets; false for every other address,
// wildcards (0.0.0.0, [::]) and names included.
inline bool IsLoopbackAddress(std::string_view address) {
  if (address.substr(0, 5) == "unix:" || address.substr(0, 14) == "unix-abstract:") return true;
  const std::string_view host = AddressHost(address);
  if (host == "localhost" || host == "::1" || host == "0:0:0:0:0:0:0:1") return true;
  if (host.substr(0, 4) != "127.") return false;
  // 127.a.b.c with decimal octets only (not a name such as 127.example.com).
  int dots = 0, digits = 0;
  for (char c : host) {
    if (c == '.') {
      if (digits == 0) return false;
      ++dots;
      digits = 0;
    } else if (c >= '0' && c <= '9') {
      if (++digits > 3) return false;
    } else {
      return false;
    }
  }
  return dots == 3 && digits > 0;
}

}  // namespace odu::core
