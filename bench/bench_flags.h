// Command lines shared by the benchmarks: CLI11, with one exit code for every command line it
// rejects, and the checks the benchmarks' counts need.
#pragma once

#include <CLI/CLI.hpp>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <optional>
#include <string>

namespace odu::bench {

// Runs a benchmark's whole body: an exception (OpenCV and CLI11 throw; nothing of ours does)
// ends it with a message naming it and exit status 1 rather than std::terminate.
//
//   int main(int argc, char** argv) {
//     return odu::bench::GuardedMain("bench_x", [&] { return Main(argc, argv); });
//   }
template <typename Body>
int GuardedMain(const char* name, Body&& body) noexcept {
  try {
    return body();
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: %s\n", name, e.what());
  } catch (...) {
    std::fprintf(stderr, "%s: an unknown exception\n", name);
  }
  return 1;
}

// A benchmark's exit code when CLI11 rejects its command line (CLI11's own codes are 100-127).
inline constexpr int kExitBadFlags = 2;

// Parses argv into `app`. nullopt: go on. Otherwise the exit code for main to return, after
// CLI11 printed what it had to: 0 after --help, kExitBadFlags after its message (which names
// the flag) on a bad command line.
//
//   if (const std::optional<int> exit_code = odu::bench::ParseFlags(app, argc, argv)) {
//     return *exit_code;
//   }
inline std::optional<int> ParseFlags(CLI::App& app, int argc, char** argv) {
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e) == 0 ? 0 : kExitBadFlags;
  }
  return std::nullopt;
}

// A check for a count: an integer flag that must be at least 1 ("--reps: 0 is not positive").
// A value that is not an integer passes here and fails CLI11's conversion, which says so.
inline CLI::Validator Positive() {
  return CLI::Validator(
      [](std::string& value) -> std::string {
        errno = 0;
        char* end = nullptr;
        const long long v = std::strtoll(value.c_str(), &end, 0);
        if (value.empty() || *end != '\0' || errno != 0 || v >= 1) return "";
        return value + " is not positive";
      },
      "POSITIVE");
}

}  // namespace odu::bench
