// Threads for the engine's parallel loops and the server's request workers: one implementation
// for all of them, so that thread start-up failures are handled in one place (no
// std::system_error leaves it) and every loop hands out work the same way.
//
// Thread safety: ParallelFor and every ThreadPool method may be called from any thread, also
// from inside a task of the same pool.
#pragma once

#include <cstddef>
#include <deque>
#include <functional>
#include <memory>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "odu/core/mutex.h"

namespace odu::core {

// Runs fn(i, worker) for every i in [0, n) on up to `threads` threads: the calling thread
// (worker 0) and threads started for this call (workers 1, 2, ...). Work is handed out in
// increasing i, one index at a time; fn must be safe to call concurrently for different i.
// Returns when every call has returned, with the number of threads that took part. When the
// system refuses a thread, the threads already running do the remaining work: the results are
// the same, only later (the return value tells).
int ParallelFor(size_t n, int threads, const std::function<void(size_t i, int worker)>& fn);

// A fixed set of threads for work that comes over a long time (a server's calls, k-means'
// many short passes), where starting threads per loop would cost more than the loop.
class ThreadPool {
 public:
  // A pool of `num_threads` threads (0: none; Submit then runs the task on the caller).
  // RESOURCE_EXHAUSTED, with no thread left running, when the system refuses one of them;
  // INVALID_ARGUMENT for a negative count.
  static absl::StatusOr<std::unique_ptr<ThreadPool>> Create(int num_threads);
  ~ThreadPool();  // runs the tasks already queued, then joins the threads
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  int size() const { return static_cast<int>(threads_.size()); }

  // Queues `task`; one of the pool's threads runs it, in the order submitted.
  void Submit(std::function<void()> task);

  // fn(i, worker) for every i in [0, n) on the calling thread (worker 0) and the pool's threads
  // (workers 1..size()), returning when every call has returned. The caller works through the
  // loop too, so it finishes even when every pool thread is busy (a loop inside a task); pool
  // threads that reach their share after the loop ended do nothing.
  void ParallelFor(size_t n, const std::function<void(size_t i, int worker)>& fn);

 private:
  ThreadPool() = default;
  void Loop();

  Mutex mu_;
  CondVar cv_;
  std::deque<std::function<void()>> tasks_ ABSL_GUARDED_BY(mu_);
  bool stop_ ABSL_GUARDED_BY(mu_) = false;
  std::vector<std::thread> threads_;  // written only by Create, before the pool is shared
};

}  // namespace odu::core
