#include "odu/core/thread_pool.h"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <set>
#include <vector>

#include "test_support.h"

namespace odu::core {
namespace {

using std::chrono::milliseconds;
using std::chrono::steady_clock;

using testing::AwaitCount;

TEST(ParallelForTest, RunsEveryIndexOnceOnWorkersInRange) {
  for (int threads : {1, 2, 4}) {
    std::vector<std::atomic<int>> seen(1000);
    std::atomic<int> bad_worker{0};
    const int used = ParallelFor(seen.size(), threads, [&](size_t i, int worker) {
      ++seen[i];
      if (worker < 0 || worker >= threads) ++bad_worker;
    });
    EXPECT_EQ(used, threads);
    EXPECT_EQ(bad_worker.load(), 0);
    for (size_t i = 0; i < seen.size(); ++i) ASSERT_EQ(seen[i].load(), 1) << "index " << i;
  }
}

TEST(ParallelForTest, NeverMoreThreadsThanIndicesAndNothingForZero) {
  int calls = 0;
  EXPECT_EQ(ParallelFor(0, 4, [&](size_t, int) { ++calls; }), 1);
  EXPECT_EQ(calls, 0);
  std::atomic<int> n{0};
  EXPECT_EQ(ParallelFor(2, 8, [&](size_t, int) { ++n; }), 2);
  EXPECT_EQ(n.load(), 2);
}

// Two indices that each wait for the other to start: only finishes when they run at once.
TEST(ParallelForTest, ThreadsRunAtTheSameTime) {
  std::atomic<int> started{0};
  std::atomic<int> met{0};
  ParallelFor(2, 2, [&](size_t, int) {
    ++started;
    if (AwaitCount(started, 2)) ++met;
  });
  EXPECT_EQ(met.load(), 2);
}

TEST(ThreadPoolTest, RefusesANegativeSize) {
  absl::StatusOr<std::unique_ptr<ThreadPool>> p = ThreadPool::Create(-1);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(p.status().message().find("-1"), absl::string_view::npos) << p.status();
}

TEST(ThreadPoolTest, OneThreadRunsTasksInOrderAndTheDestructorRunsWhatIsQueued) {
  std::vector<int> order;
  {
    absl::StatusOr<std::unique_ptr<ThreadPool>> p = ThreadPool::Create(1);
    ASSERT_TRUE(p.ok()) << p.status();
    for (int i = 0; i < 100; ++i) (*p)->Submit([&order, i] { order.push_back(i); });
  }  // joined here: every task ran
  ASSERT_EQ(order.size(), 100u);
  for (int i = 0; i < 100; ++i) EXPECT_EQ(order[i], i);
}

TEST(ThreadPoolTest, ZeroThreadsRunsSubmittedTasksOnTheCaller) {
  absl::StatusOr<std::unique_ptr<ThreadPool>> p = ThreadPool::Create(0);
  ASSERT_TRUE(p.ok()) << p.status();
  const std::thread::id caller = std::this_thread::get_id();
  std::thread::id ran;
  (*p)->Submit([&] { ran = std::this_thread::get_id(); });
  EXPECT_EQ(ran, caller);
  int sum = 0;
  (*p)->ParallelFor(10, [&](size_t i, int worker) {
    EXPECT_EQ(worker, 0);
    sum += static_cast<int>(i);
  });
  EXPECT_EQ(sum, 45);
}

TEST(ThreadPoolTest, ParallelForUsesThePoolAndTheCaller) {
  absl::StatusOr<std::unique_ptr<ThreadPool>> p = ThreadPool::Create(2);
  ASSERT_TRUE(p.ok()) << p.status();
  // Three indices that each wait for all three to start: needs the caller and both threads.
  std::atomic<int> started{0};
  std::atomic<int> met{0};
  std::mutex mu;
  std::set<int> workers;
  (*p)->ParallelFor(3, [&](size_t, int worker) {
    {
      std::lock_guard<std::mutex> l(mu);
      workers.insert(worker);
    }
    ++started;
    if (AwaitCount(started, 3)) ++met;
  });
  EXPECT_EQ(met.load(), 3);
  EXPECT_EQ(workers, (std::set<int>{0, 1, 2}));
}

// A loop inside a task while every pool thread is busy: the caller does all of it.
TEST(ThreadPoolTest, ParallelForInsideATaskFinishesWhenThePoolIsBusy) {
  absl::StatusOr<std::unique_ptr<ThreadPool>> p = ThreadPool::Create(1);
  ASSERT_TRUE(p.ok()) << p.status();
  std::atomic<int> sum{0};
  std::atomic<bool> done{false};
  (*p)->Submit([&] {
    (*p)->ParallelFor(100, [&](size_t i, int) { sum += static_cast<int>(i); });
    done = true;
  });
  const auto give_up = steady_clock::now() + std::chrono::seconds(10);
  while (!done && steady_clock::now() < give_up) std::this_thread::sleep_for(milliseconds(1));
  ASSERT_TRUE(done.load()) << "the nested loop did not finish";
  EXPECT_EQ(sum.load(), 4950);
}

}  // namespace
}  // namespace odu::core
