// The SQLite store's read-only connections. Private to odu_storage.
//
// A read takes an idle connection or, when all are busy, opens another rather than wait: a
// ForEach callback that reads the store again must not deadlock on the pool. Beyond `capacity`
// idle ones, returned connections are closed.
//
// Thread safety: Fill and Acquire may be called from any thread; a Lease and its connection
// belong to the thread that acquired it. The pool must outlive its leases.
#pragma once

#include <cstddef>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "odu/core/mutex.h"
#include "sqlite_connection.h"

namespace odu::storage::internal {

class ReadPool {
 public:
  // One connection borrowed from the pool; destroying the lease returns it.
  class Lease {
   public:
    Lease(ReadPool* pool, std::unique_ptr<Connection> connection)
        : pool_(pool), connection_(std::move(connection)) {}
    Lease(Lease&&) = default;
    Lease& operator=(Lease&&) = delete;
    ~Lease() {
      if (connection_ != nullptr) pool_->Release(std::move(connection_));
    }
    Connection& operator*() const { return *connection_; }
    Connection* operator->() const { return connection_.get(); }

   private:
    ReadPool* pool_;
    std::unique_ptr<Connection> connection_;
  };

  // Connections to the database file `path`, read-only, with `busy_timeout_ms`
  // (Connection::Open); up to `capacity` of them stay open while idle.
  ReadPool(std::string path, size_t capacity, int busy_timeout_ms)
      : path_(std::move(path)), capacity_(capacity), busy_timeout_ms_(busy_timeout_ms) {}

  // Opens `capacity` idle connections up front, so that open fails now rather than at the
  // first read. The error of Connection::Open when one fails.
  absl::Status Fill() ABSL_LOCKS_EXCLUDED(mu_);

  // An idle connection, or a new one when none is idle; the error of Connection::Open when
  // that fails.
  absl::StatusOr<Lease> Acquire() ABSL_LOCKS_EXCLUDED(mu_);

 private:
  absl::StatusOr<std::unique_ptr<Connection>> OpenOne();
  void Release(std::unique_ptr<Connection> c) ABSL_LOCKS_EXCLUDED(mu_);

  const std::string path_;
  const size_t capacity_;
  const int busy_timeout_ms_;
  core::Mutex mu_;
  std::vector<std::unique_ptr<Connection>> idle_ ABSL_GUARDED_BY(mu_);
};

}  // namespace odu::storage::internal
