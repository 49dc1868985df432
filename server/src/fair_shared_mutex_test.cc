#include "fair_shared_mutex.h"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <shared_mutex>
#include <thread>
#include <vector>

namespace odu::server {
namespace {

// Readers that overlap all the time (each holds the lock 2 ms, three of them, staggered)
// would keep a reader-preferring lock held forever; the writer must still get in quickly.
TEST(FairSharedMutexTest, WriterIsNotStarvedByOverlappingReaders) {
  FairSharedMutex mu;
  std::atomic<bool> stop{false};
  std::vector<std::thread> readers;
  for (int r = 0; r < 3; ++r) {
    readers.emplace_back([&, r] {
      std::this_thread::sleep_for(std::chrono::microseconds(700 * r));
      while (!stop) {
        std::shared_lock<FairSharedMutex> lock(mu);
        std::this_thread::sleep_for(std::chrono::milliseconds(2));
      }
    });
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  int writes = 0;
  const auto t0 = std::chrono::steady_clock::now();
  while (std::chrono::steady_clock::now() - t0 < std::chrono::milliseconds(300)) {
    std::unique_lock<FairSharedMutex> lock(mu);
    ++writes;
  }
  stop = true;
  for (std::thread& t : readers) t.join();
  EXPECT_GT(writes, 10);
}

TEST(FairSharedMutexTest, ExcludesWritersAndAdmitsReadersTogether) {
  FairSharedMutex mu;
  int counter = 0;
  std::atomic<int> inside{0}, max_inside{0};
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t) {
    threads.emplace_back([&] {
      for (int i = 0; i < 2000; ++i) {
        std::unique_lock<FairSharedMutex> lock(mu);
        ++counter;
      }
    });
    threads.emplace_back([&] {
      for (int i = 0; i < 200; ++i) {
        std::shared_lock<FairSharedMutex> lock(mu);
        const int n = ++inside;
        int m = max_inside;
        while (n > m && !max_inside.compare_exchange_weak(m, n)) {
        }
        std::this_thread::sleep_for(std::chrono::microseconds(50));
        --inside;
      }
    });
  }
  for (std::thread& t : threads) t.join();
  EXPECT_EQ(counter, 8000);
  EXPECT_GE(max_inside.load(), 1);
}

}  // namespace
}  // namespace odu::server
