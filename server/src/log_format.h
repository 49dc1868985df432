// The body of one log line. With --log-format json the logger's pattern is
//   {"time":"...","level":"...",%v}
// so that every line is one JSON object: a call's line carries "call": {method, peer, status,
// latency_ms, model_version[, message, detail]}, every other line "message": "<text>" (escaped).
// With the text format the body is the plain text.
#pragma once

#include <nlohmann/json.hpp>
#include <string>

namespace odu::server {

inline constexpr char kJsonLogPattern[] = R"({"time":"%Y-%m-%dT%H:%M:%S.%e","level":"%l",%v})";
inline constexpr char kTextLogPattern[] = "%Y-%m-%d %H:%M:%S.%e %l %v";

inline std::string JsonDump(const nlohmann::json& j) {
  return j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
}

// A free-text line (start-up, shutdown, retrain started, errors).
inline std::string MessageBody(bool json, const std::string& text) {
  return json ? "\"message\":" + JsonDump(text) : text;
}

// A call's line; `call` is the JSON object, `text` the plain-text rendering of the same.
inline std::string CallBody(bool json, const nlohmann::json& call, const std::string& text) {
  return json ? "\"call\":" + JsonDump(call) : text;
}

}  // namespace odu::server
