// Progress of a long command (build, calibrate, import, retrain --wait) on stderr.
#pragma once

#include <chrono>
#include <cstdint>
#include <string>

namespace odu::cli {

// On a terminal: a bar redrawn in place. Elsewhere (CI, a pipe, a log file): one line
// "PHASE DONE/TOTAL" when a phase starts, then at most one every `interval_s` seconds, and one
// when it completes, so that a job's log shows it is moving. Not thread-safe: callers from
// several threads serialize their calls.
class Progress {
 public:
  explicit Progress(double interval_s = 5);
  ~Progress();
  Progress(const Progress&) = delete;
  Progress& operator=(const Progress&) = delete;

  void operator()(const std::string& phase, uint64_t done, uint64_t total);
  // Ends the current line (terminal) or phase.
  void Done();

 private:
  using Clock = std::chrono::steady_clock;
  void Line(uint64_t done, uint64_t total);

  double interval_s_;
  bool tty_;
  bool active_ = false;
  bool completed_ = false;  // the current phase's last line is out
  std::string phase_;
  Clock::time_point last_line_{};
};

}  // namespace odu::cli
