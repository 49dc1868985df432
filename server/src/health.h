// grpc.health.v1.Health (proto/grpc/health/v1/health.proto) for odufinder-server, in place of
// gRPC's default health service: that one keeps Watch streams open through Server::Shutdown,
// so a single load balancer watching held every shutdown to the full --drain-seconds (measured
// with gRPC 1.51: 5.0 s of a 5 s drain, every time). Here Shutdown() sends NOT_SERVING to every
// watcher and ends its stream with UNAVAILABLE, so the drain waits only for real calls.
//
// Services: "" (the whole server) and "odufinder.v1.Odufinder", both with one status, and
// "odufinder.storage": NOT_SERVING also while the storage cannot write (a full disk, an I/O
// error; storage::WatchedStore), when Recognize still works but AddView, deletions and retrains
// fail: route writes elsewhere, page the operator. Check of
// any other name is NOT_FOUND; Watch of another name sends SERVICE_UNKNOWN and stays open
// (the protocol's rule). Watch sends the current status at once and then each change.
// Thread-safe; the object must outlive the grpc::Server it is registered with.
#pragma once

#include <set>
#include <string>

#include "absl/base/thread_annotations.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "odu/core/mutex.h"

namespace odu::server {

class HealthService final : public grpc::health::v1::Health::CallbackService {
 public:
  HealthService() = default;  // NOT_SERVING until SetServing(true)
  ~HealthService() override;

  void SetServing(bool serving);
  // Whether the storage can write ("odufinder.storage"); true until told otherwise.
  void SetStorageWritable(bool writable);
  // NOT_SERVING from now on, for good: open Watch streams get it and end (UNAVAILABLE, "the
  // server is shutting down"); later Watch calls get it and end at once; SetServing is ignored.
  void Shutdown();

  grpc::ServerUnaryReactor* Check(grpc::CallbackServerContext* ctx,
                                  const grpc::health::v1::HealthCheckRequest* req,
                                  grpc::health::v1::HealthCheckResponse* resp) override;
  grpc::ServerWriteReactor<grpc::health::v1::HealthCheckResponse>* Watch(
      grpc::CallbackServerContext* ctx, const grpc::health::v1::HealthCheckRequest* req) override;

 private:
  class Watcher;
  using Status = grpc::health::v1::HealthCheckResponse::ServingStatus;
  Status StatusOf(const std::string& service) const ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);

  mutable core::Mutex mu_;
  void NotifyWatchers() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);
  bool serving_ ABSL_GUARDED_BY(mu_) = false;
  bool storage_writable_ ABSL_GUARDED_BY(mu_) = true;
  bool shut_down_ ABSL_GUARDED_BY(mu_) = false;
  std::set<Watcher*> watchers_ ABSL_GUARDED_BY(mu_);
};

}  // namespace odu::server
