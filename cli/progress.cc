#include "progress.h"

#include <unistd.h>

#include <algorithm>
#include <cstdio>

namespace odu::cli {

Progress::Progress(double interval_s) : interval_s_(interval_s), tty_(isatty(STDERR_FILENO) != 0) {}

Progress::~Progress() { Done(); }

void Progress::operator()(const std::string& phase, uint64_t done, uint64_t total) {
  const bool new_phase = phase != phase_;
  if (new_phase) {
    Done();
    phase_ = phase;
    completed_ = false;
  }
  if (tty_) {
    const int width = 30;
    const int filled = total > 0 ? static_cast<int>(width * std::min(done, total) / total) : 0;
    std::fprintf(stderr, "\r%-22s [%s%s] %llu/%llu", phase.c_str(),
                 std::string(filled, '#').c_str(), std::string(width - filled, ' ').c_str(),
                 static_cast<unsigned long long>(done), static_cast<unsigned long long>(total));
    active_ = true;
    return;
  }
  const Clock::time_point now = Clock::now();
  const bool complete = total > 0 && done >= total;
  const bool due = std::chrono::duration<double>(now - last_line_).count() >= interval_s_;
  if (new_phase || (complete && !completed_) || (due && !completed_)) {
    last_line_ = now;
    completed_ = complete;
    Line(done, total);
  }
}

void Progress::Line(uint64_t done, uint64_t total) {
  std::fprintf(stderr, "%s %llu/%llu\n", phase_.c_str(), static_cast<unsigned long long>(done),
               static_cast<unsigned long long>(total));
  std::fflush(stderr);
}

void Progress::Done() {
  if (active_) std::fprintf(stderr, "\n");
  active_ = false;
}

}  // namespace odu::cli
