#include "read_pool.h"

namespace odu::storage::internal {

absl::Status ReadPool::Fill() {
  for (size_t i = 0; i < capacity_; ++i) {
    absl::StatusOr<std::unique_ptr<Connection>> c = OpenOne();
    if (!c.ok()) return c.status();
    core::MutexLock lock(&mu_);
    idle_.push_back(*std::move(c));
  }
  return absl::OkStatus();
}

absl::StatusOr<ReadPool::Lease> ReadPool::Acquire() {
  {
    core::MutexLock lock(&mu_);
    if (!idle_.empty()) {
      std::unique_ptr<Connection> c = std::move(idle_.back());
      idle_.pop_back();
      return Lease(this, std::move(c));
    }
  }
  absl::StatusOr<std::unique_ptr<Connection>> c = OpenOne();
  if (!c.ok()) return c.status();
  return Lease(this, *std::move(c));
}

absl::StatusOr<std::unique_ptr<Connection>> ReadPool::OpenOne() {
  return Connection::Open(path_, /*read_only=*/true, busy_timeout_ms_);
}

void ReadPool::Release(std::unique_ptr<Connection> c) {
  core::MutexLock lock(&mu_);
  if (idle_.size() < capacity_) idle_.push_back(std::move(c));
}

}  // namespace odu::storage::internal
