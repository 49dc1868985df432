#include "odu/core/mutex.h"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <thread>
#include <vector>

#include "test_support.h"

namespace odu::core {
namespace {

using std::chrono::milliseconds;
using std::chrono::steady_clock;

using testing::AwaitCount;

// Whether a try-lock in that mode succeeds now (released at once if so). The outcome is what the
// tests look at, which the analysis cannot follow; these are outside it.
bool CanLockShared(FairSharedMutex& mu) ABSL_NO_THREAD_SAFETY_ANALYSIS {
  if (!mu.try_lock_shared()) return false;
  mu.unlock_shared();
  return true;
}
bool CanLock(FairSharedMutex& mu) ABSL_NO_THREAD_SAFETY_ANALYSIS {
  if (!mu.try_lock()) return false;
  mu.unlock();
  return true;
}
bool CanLock(Mutex& mu) ABSL_NO_THREAD_SAFETY_ANALYSIS {
  if (!mu.TryLock()) return false;
  mu.Unlock();
  return true;
}

// Two readers that each wait, inside the lock, for the other to be inside: they only both
// get there if readers really share the lock.
TEST(FairSharedMutexTest, ReadersOverlap) {
  FairSharedMutex mu;
  std::atomic<int> inside{0};
  std::atomic<int> met{0};
  std::vector<std::thread> readers;
  for (int r = 0; r < 2; ++r) {
    readers.emplace_back([&] {
      ReaderLock lock(&mu);
      ++inside;
      if (AwaitCount(inside, 2)) ++met;
    });
  }
  for (std::thread& t : readers) t.join();
  EXPECT_EQ(met.load(), 2);
}

TEST(FairSharedMutexTest, AWriterExcludesReadersAndWriters) {
  FairSharedMutex mu;
  mu.lock();
  std::atomic<bool> shared_got{true}, exclusive_got{true};
  std::thread other([&] {
    shared_got = CanLockShared(mu);
    exclusive_got = CanLock(mu);
  });
  other.join();
  EXPECT_FALSE(shared_got.load());
  EXPECT_FALSE(exclusive_got.load());
  mu.unlock();
  EXPECT_TRUE(CanLockShared(mu));
}

TEST(FairSharedMutexTest, AReaderExcludesWritersButNotReaders) {
  FairSharedMutex mu;
  mu.lock_shared();
  std::atomic<bool> shared_got{false}, exclusive_got{true};
  std::thread other([&] {
    exclusive_got = CanLock(mu);
    shared_got = CanLockShared(mu);
  });
  other.join();
  EXPECT_FALSE(exclusive_got.load());
  EXPECT_TRUE(shared_got.load());
  mu.unlock_shared();
  EXPECT_TRUE(CanLock(mu));
}

// A writer blocked on a reader gets in when the reader leaves, and no reader is inside with it:
// every reader and writer records what it saw inside the lock.
TEST(FairSharedMutexTest, WritersSeeNoOneElseInside) {
  FairSharedMutex mu;
  std::atomic<int> readers_inside{0}, writers_inside{0};
  std::atomic<int> violations{0};
  std::vector<std::thread> threads;
  for (int t = 0; t < 3; ++t) {
    threads.emplace_back([&] {
      for (int i = 0; i < 2000; ++i) {
        WriterLock lock(&mu);
        if (++writers_inside != 1 || readers_inside.load() != 0) ++violations;
        --writers_inside;
      }
    });
    threads.emplace_back([&] {
      for (int i = 0; i < 2000; ++i) {
        ReaderLock lock(&mu);
        ++readers_inside;
        if (writers_inside.load() != 0) ++violations;
        --readers_inside;
      }
    });
  }
  for (std::thread& t : threads) t.join();
  EXPECT_EQ(violations.load(), 0);
}

// A waiting writer blocks new readers: with a reader inside and a writer waiting, a second
// reader's try_lock_shared fails (a reader-preferring lock would let it in).
TEST(FairSharedMutexTest, AWaitingWriterGoesBeforeNewReaders) {
  FairSharedMutex mu;
  mu.lock_shared();
  std::atomic<bool> writer_in{false};
  std::thread writer([&] {
    mu.lock();
    writer_in = true;
    mu.unlock();
  });
  // The writer is waiting once try_lock_shared starts failing (it cannot be inside yet).
  const auto give_up = steady_clock::now() + std::chrono::seconds(10);
  bool blocked = false;
  while (!blocked && steady_clock::now() < give_up) {
    if (CanLockShared(mu)) {
      std::this_thread::sleep_for(milliseconds(1));
    } else {
      blocked = true;
    }
  }
  EXPECT_TRUE(blocked) << "a new reader got in while a writer waited";
  EXPECT_FALSE(writer_in.load());
  mu.unlock_shared();
  writer.join();
  EXPECT_TRUE(writer_in.load());
}

// Readers that overlap all the time (each holds the lock 2 ms, three of them, staggered) would
// keep a reader-preferring lock held forever; the writer must still get in.
TEST(FairSharedMutexTest, WriterIsNotStarvedByOverlappingReaders) {
  FairSharedMutex mu;
  std::atomic<bool> stop{false};
  std::vector<std::thread> readers;
  for (int r = 0; r < 3; ++r) {
    readers.emplace_back([&, r] {
      std::this_thread::sleep_for(std::chrono::microseconds(700 * r));
      while (!stop) {
        ReaderLock lock(&mu);
        std::this_thread::sleep_for(milliseconds(2));
      }
    });
  }
  std::this_thread::sleep_for(milliseconds(20));
  int writes = 0;
  const auto t0 = steady_clock::now();
  while (steady_clock::now() - t0 < milliseconds(300)) {
    WriterLock lock(&mu);
    ++writes;
  }
  stop = true;
  for (std::thread& t : readers) t.join();
  EXPECT_GT(writes, 10);
}

TEST(MutexTest, CondVarWakesAWaiterAndWaitUntilTimesOut) {
  Mutex mu;
  CondVar cv;
  bool ready = false;
  std::thread t([&] {
    MutexLock l(&mu);
    ready = true;
    cv.SignalAll();
  });
  {
    MutexLock l(&mu);
    while (!ready) cv.Wait(&mu);
  }
  t.join();
  MutexLock l(&mu);
  EXPECT_FALSE(cv.WaitUntil(&mu, steady_clock::now() + milliseconds(5)));
  // Still held after the wait: another thread cannot take it.
  std::atomic<bool> other_got{true};
  std::thread other([&] { other_got = CanLock(mu); });
  other.join();
  EXPECT_FALSE(other_got.load());
}

}  // namespace
}  // namespace odu::core
