// A reader-writer lock that lets a waiting writer in before new readers (no writer starvation
// under a steady stream of Recognize calls), on std::mutex + std::condition_variable, so that
// ThreadSanitizer sees every synchronization (Debian's absl::Mutex is not instrumented).
// Meets the SharedMutex requirements: use with std::unique_lock / std::shared_lock.
#pragma once

#include <condition_variable>
#include <mutex>

namespace odu::server {

class FairSharedMutex {
 public:
  void lock() {
    std::unique_lock<std::mutex> l(mu_);
    ++waiting_writers_;
    cv_.wait(l, [this] { return !writer_ && readers_ == 0; });
    --waiting_writers_;
    writer_ = true;
  }
  void unlock() {
    {
      std::lock_guard<std::mutex> l(mu_);
      writer_ = false;
    }
    cv_.notify_all();
  }
  void lock_shared() {
    std::unique_lock<std::mutex> l(mu_);
    cv_.wait(l, [this] { return !writer_ && waiting_writers_ == 0; });
    ++readers_;
  }
  void unlock_shared() {
    bool last;
    {
      std::lock_guard<std::mutex> l(mu_);
      last = --readers_ == 0;
    }
    if (last) cv_.notify_all();
  }

 private:
  std::mutex mu_;
  std::condition_variable cv_;
  int readers_ = 0;
  int waiting_writers_ = 0;
  bool writer_ = false;
};

}  // namespace odu::server
