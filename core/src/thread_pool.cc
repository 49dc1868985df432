#include "odu/core/thread_pool.h"

#include <algorithm>
#include <atomic>
#include <system_error>
#include <utility>

#include "absl/strings/str_cat.h"

namespace odu::core {
namespace {

// One ParallelFor's shared state: its workers claim indices from `next`; the caller waits for
// the workers that joined (`running`) once it found no index left.
struct ForLoop {
  ForLoop(size_t n, const std::function<void(size_t, int)>* fn) : n(n), fn(fn) {}
  void Drain(int worker) {
    for (size_t i = next.fetch_add(1, std::memory_order_relaxed); i < n;
         i = next.fetch_add(1, std::memory_order_relaxed)) {
      (*fn)(i, worker);
    }
  }
  // A helper thread's whole share: join unless the loop is over, drain, leave.
  void Help() {
    int worker;
    {
      MutexLock l(&mu);
      if (closed) return;  // `fn` may be gone: the caller has returned
      ++running;
      worker = next_worker++;
    }
    Drain(worker);
    MutexLock l(&mu);
    if (--running == 0) cv.SignalAll();
  }
  // The caller, after its own Drain: no helper joins from now on; wait for those inside.
  void Close() {
    MutexLock l(&mu);
    closed = true;
    while (running > 0) cv.Wait(&mu);
  }

  const size_t n;
  const std::function<void(size_t, int)>* const fn;
  std::atomic<size_t> next{0};
  Mutex mu;
  CondVar cv;
  int running ABSL_GUARDED_BY(mu) = 0;
  int next_worker ABSL_GUARDED_BY(mu) = 1;
  bool closed ABSL_GUARDED_BY(mu) = false;
};

}  // namespace

int ParallelFor(size_t n, int threads, const std::function<void(size_t i, int worker)>& fn) {
  const size_t wanted = std::min<size_t>(n, static_cast<size_t>(std::max(1, threads)));
  if (wanted <= 1) {
    for (size_t i = 0; i < n; ++i) fn(i, 0);
    return 1;
  }
  auto loop = std::make_shared<ForLoop>(n, &fn);
  std::vector<std::thread> helpers;
  helpers.reserve(wanted - 1);
  for (size_t t = 1; t < wanted; ++t) {
    try {
      helpers.emplace_back([loop] { loop->Help(); });
    } catch (const std::system_error&) {
      break;  // the threads started so far (and the caller) do the rest
    }
  }
  loop->Drain(0);
  loop->Close();
  for (std::thread& t : helpers) t.join();
  return static_cast<int>(helpers.size()) + 1;
}

absl::StatusOr<std::unique_ptr<ThreadPool>> ThreadPool::Create(int num_threads) {
  if (num_threads < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("a thread pool of ", num_threads, " threads; must be >= 0"));
  }
  std::unique_ptr<ThreadPool> pool(new ThreadPool());
  pool->threads_.reserve(static_cast<size_t>(num_threads));
  for (int t = 0; t < num_threads; ++t) {
    try {
      pool->threads_.emplace_back([p = pool.get()] { p->Loop(); });
    } catch (const std::system_error& e) {
      // The destructor stops and joins the threads already started.
      return absl::ResourceExhaustedError(
          absl::StrCat("cannot start thread ", t + 1, " of ", num_threads, ": ", e.what()));
    }
  }
  return pool;
}

ThreadPool::~ThreadPool() {
  {
    MutexLock l(&mu_);
    stop_ = true;
  }
  cv_.SignalAll();
  for (std::thread& t : threads_) t.join();
}

void ThreadPool::Loop() {
  for (;;) {
    std::function<void()> task;
    {
      MutexLock l(&mu_);
      while (!stop_ && tasks_.empty()) cv_.Wait(&mu_);
      if (tasks_.empty()) return;  // stopping, and nothing left to run
      task = std::move(tasks_.front());
      tasks_.pop_front();
    }
    task();
  }
}

void ThreadPool::Submit(std::function<void()> task) {
  if (threads_.empty()) {
    task();
    return;
  }
  {
    MutexLock l(&mu_);
    tasks_.push_back(std::move(task));
  }
  cv_.Signal();
}

void ThreadPool::ParallelFor(size_t n, const std::function<void(size_t i, int worker)>& fn) {
  const size_t helpers = std::min<size_t>(threads_.size(), n > 0 ? n - 1 : 0);
  if (helpers == 0) {
    for (size_t i = 0; i < n; ++i) fn(i, 0);
    return;
  }
  auto loop = std::make_shared<ForLoop>(n, &fn);
  for (size_t h = 0; h < helpers; ++h) Submit([loop] { loop->Help(); });
  loop->Drain(0);
  loop->Close();
}

}  // namespace odu::core
