// Locks that clang's thread-safety analysis checks (-Wthread-safety: `ABSL_GUARDED_BY(mu_)` on
// shared state, `ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_)` on functions that expect it held), built on
// std::mutex and std::condition_variable so that ThreadSanitizer sees every synchronization
// (Debian's absl::Mutex is not instrumented). std::mutex itself carries no annotations in
// libstdc++, so clang cannot check code that locks it directly: use these instead.
//
//   Mutex            an exclusive lock (Lock/Unlock/TryLock), with MutexLock as its scope guard
//   CondVar          waits on a Mutex: `while (!ready_) cv_.Wait(&mu_);` (the loop, not a
//                    predicate lambda, keeps the guarded reads inside the analysed function)
//   FairSharedMutex  a reader-writer lock that lets a waiting writer in before new readers;
//                    ReaderLock / WriterLock are its scope guards
//
// Header only: the client library uses it without linking odu_core.
#pragma once

#include <chrono>
#include <condition_variable>
#include <mutex>

#include "absl/base/thread_annotations.h"

namespace odu::core {

class CondVar;

class ABSL_LOCKABLE Mutex {
 public:
  Mutex() = default;
  Mutex(const Mutex&) = delete;
  Mutex& operator=(const Mutex&) = delete;

  void Lock() ABSL_EXCLUSIVE_LOCK_FUNCTION() { mu_.lock(); }
  void Unlock() ABSL_UNLOCK_FUNCTION() { mu_.unlock(); }
  bool TryLock() ABSL_EXCLUSIVE_TRYLOCK_FUNCTION(true) { return mu_.try_lock(); }
  // Tells the analysis that this mutex is held where it cannot see it (two names for one lock,
  // e.g. an object reached through a back reference to its owner, whose lock the caller holds).
  // Checks nothing at run time.
  void AssertHeld() const ABSL_ASSERT_EXCLUSIVE_LOCK() {}

 private:
  friend class CondVar;
  std::mutex mu_;
};

class ABSL_SCOPED_LOCKABLE MutexLock {
 public:
  explicit MutexLock(Mutex* mu) ABSL_EXCLUSIVE_LOCK_FUNCTION(mu) : mu_(mu) { mu_->Lock(); }
  ~MutexLock() ABSL_UNLOCK_FUNCTION() { mu_->Unlock(); }
  MutexLock(const MutexLock&) = delete;
  MutexLock& operator=(const MutexLock&) = delete;

 private:
  Mutex* const mu_;
};

// A condition variable for Mutex. Waits may wake spuriously: always wait in a loop on the
// condition. The caller holds `mu` on entry and on return, as with std::condition_variable.
class CondVar {
 public:
  void Wait(Mutex* mu) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
    std::unique_lock<std::mutex> lock(mu->mu_, std::adopt_lock);
    cv_.wait(lock);
    lock.release();  // still held: ownership goes back to the caller's scope
  }
  // False when `deadline` passed (the caller re-checks its condition either way).
  template <typename Clock, typename Duration>
  bool WaitUntil(Mutex* mu, const std::chrono::time_point<Clock, Duration>& deadline)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
    std::unique_lock<std::mutex> lock(mu->mu_, std::adopt_lock);
    const bool woken = cv_.wait_until(lock, deadline) == std::cv_status::no_timeout;
    lock.release();
    return woken;
  }
  void Signal() { cv_.notify_one(); }
  void SignalAll() { cv_.notify_all(); }

 private:
  std::condition_variable cv_;
};

// A reader-writer lock that lets a waiting writer in before new readers, so that a steady stream
// of overlapping readers (Recognize) cannot starve a writer (AddView). Readers already inside
// finish first; readers arriving while a writer waits queue behind it. Meets the standard
// SharedMutex requirements (lock, try_lock, unlock, lock_shared, try_lock_shared, unlock_shared),
// but prefer ReaderLock / WriterLock, which the analysis understands (std::shared_lock is not
// annotated). Not recursive: a thread holding it in either mode must not lock it again.
class ABSL_LOCKABLE FairSharedMutex {
 public:
  FairSharedMutex() = default;
  FairSharedMutex(const FairSharedMutex&) = delete;
  FairSharedMutex& operator=(const FairSharedMutex&) = delete;

  void lock() ABSL_EXCLUSIVE_LOCK_FUNCTION() {
    MutexLock l(&mu_);
    ++waiting_writers_;
    while (writer_ || readers_ > 0) cv_.Wait(&mu_);
    --waiting_writers_;
    writer_ = true;
  }
  bool try_lock() ABSL_EXCLUSIVE_TRYLOCK_FUNCTION(true) {
    MutexLock l(&mu_);
    if (writer_ || readers_ > 0) return false;
    writer_ = true;
    return true;
  }
  void unlock() ABSL_UNLOCK_FUNCTION() {
    {
      MutexLock l(&mu_);
      writer_ = false;
    }
    cv_.SignalAll();
  }
  void lock_shared() ABSL_SHARED_LOCK_FUNCTION() {
    MutexLock l(&mu_);
    while (writer_ || waiting_writers_ > 0) cv_.Wait(&mu_);
    ++readers_;
  }
  // Fails, like lock_shared would wait, while a writer holds the lock or waits for it.
  bool try_lock_shared() ABSL_SHARED_TRYLOCK_FUNCTION(true) {
    MutexLock l(&mu_);
    if (writer_ || waiting_writers_ > 0) return false;
    ++readers_;
    return true;
  }
  void unlock_shared() ABSL_UNLOCK_FUNCTION() {
    bool last;
    {
      MutexLock l(&mu_);
      last = --readers_ == 0;
    }
    if (last) cv_.SignalAll();
  }

 private:
  Mutex mu_;
  CondVar cv_;
  int readers_ ABSL_GUARDED_BY(mu_) = 0;
  int waiting_writers_ ABSL_GUARDED_BY(mu_) = 0;
  bool writer_ ABSL_GUARDED_BY(mu_) = false;
};

class ABSL_SCOPED_LOCKABLE ReaderLock {
 public:
  explicit ReaderLock(FairSharedMutex* mu) ABSL_SHARED_LOCK_FUNCTION(mu) : mu_(mu) {
    mu_->lock_shared();
  }
  ~ReaderLock() ABSL_UNLOCK_FUNCTION() { mu_->unlock_shared(); }
  ReaderLock(const ReaderLock&) = delete;
  ReaderLock& operator=(const ReaderLock&) = delete;

 private:
  FairSharedMutex* const mu_;
};

class ABSL_SCOPED_LOCKABLE WriterLock {
 public:
  explicit WriterLock(FairSharedMutex* mu) ABSL_EXCLUSIVE_LOCK_FUNCTION(mu) : mu_(mu) {
    mu_->lock();
  }
  ~WriterLock() ABSL_UNLOCK_FUNCTION() { mu_->unlock(); }
  WriterLock(const WriterLock&) = delete;
  WriterLock& operator=(const WriterLock&) = delete;

 private:
  FairSharedMutex* const mu_;
};

}  // namespace odu::core
