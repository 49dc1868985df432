// libFuzzer: the checks of caller strings (labels, request and robot ids, sources, scopes) and
// the escaping that puts them into log lines: no crash, and an escaped string has no control
// character left (C0, DEL, or C1 as UTF-8 C2 80..9F); printable UTF-8 stays as it is.
#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "input_check.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string_view s(reinterpret_cast<const char*>(data), size);
  (void)odu::server::CheckLabel(s);
  (void)odu::server::CheckRequestId(s);
  (void)odu::server::CheckRobotId(s);
  (void)odu::server::CheckSource(s);
  std::vector<std::string_view> scope;
  for (size_t start = 0; start <= s.size();) {
    const size_t end = s.find('\n', start);
    scope.push_back(s.substr(start, end == std::string_view::npos ? s.npos : end - start));
    if (end == std::string_view::npos) break;
    start = end + 1;
  }
  (void)odu::server::CheckScope(scope);
  const std::string escaped = odu::server::EscapeForLog(s, 64);
  for (size_t i = 0; i < escaped.size(); ++i) {
    const auto c = static_cast<unsigned char>(escaped[i]);
    if (c < 0x20 || c == 0x7f) __builtin_trap();
    if (c == 0xc2 && i + 1 < escaped.size() && static_cast<unsigned char>(escaped[i + 1]) >= 0x80 &&
        static_cast<unsigned char>(escaped[i + 1]) <= 0x9f) {
      __builtin_trap();
    }
  }
  (void)odu::server::QuoteForLog(s);
  return 0;
}
