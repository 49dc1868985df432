#include "health.h"

#include <optional>

#include "absl/strings/str_cat.h"

namespace odu::server {
namespace health = grpc::health::v1;
namespace {

constexpr const char* kOurService = "odufinder.v1.Odufinder";
constexpr const char* kStorageService = "odufinder.storage";

bool Known(const std::string& service) {
  return service.empty() || service == kOurService || service == kStorageService;
}

}  // namespace

// One Watch stream. All its state is guarded by the service's mu_, held also around StartWrite
// and Finish: this relies on gRPC 1.51 running the reactions (OnWriteDone, OnCancel, OnDone) on
// its executor threads, never inside StartWrite or Finish (not promised by its API; the retrain
// stream in service.cc relies on it as well).
class HealthService::Watcher final : public grpc::ServerWriteReactor<health::HealthCheckResponse> {
 public:
  Watcher(HealthService& service, std::string name) : service_(service), name_(std::move(name)) {}

  // Sends `s` if it differs from what the client was last sent (or will be).
  void Update(Status s) ABSL_EXCLUSIVE_LOCKS_REQUIRED(service_.mu_) {
    if (finished_) return;
    const std::optional<Status> last = pending_ ? pending_ : sent_;
    if (last && *last == s) return;
    pending_ = s;
    Pump();
  }
  // Ends the stream once what is pending is written.
  void End() ABSL_EXCLUSIVE_LOCKS_REQUIRED(service_.mu_) {
    end_ = true;
    Pump();
  }

  void OnWriteDone(bool ok) override {
    core::MutexLock lock(&service_.mu_);
    writing_ = false;
    if (!ok) {
      Finish(grpc::Status(grpc::CANCELLED, "the health watch could not be written"));
      return;
    }
    Pump();
  }
  void OnCancel() override {
    core::MutexLock lock(&service_.mu_);
    Finish(grpc::Status(grpc::CANCELLED, "the client cancelled the watch"));
  }
  void OnDone() override {
    {
      core::MutexLock lock(&service_.mu_);
      service_.watchers_.erase(this);
    }
    delete this;
  }

 private:
  void Pump() ABSL_EXCLUSIVE_LOCKS_REQUIRED(service_.mu_) {
    if (finished_ || writing_) return;
    if (pending_) {
      sent_ = pending_;
      pending_.reset();
      msg_.set_status(*sent_);
      writing_ = true;
      StartWrite(&msg_);
      return;
    }
    if (end_) Finish(grpc::Status(grpc::UNAVAILABLE, "the server is shutting down"));
  }
  void Finish(const grpc::Status& s) ABSL_EXCLUSIVE_LOCKS_REQUIRED(service_.mu_) {
    if (finished_) return;
    finished_ = true;
    ServerWriteReactor::Finish(s);
  }

  HealthService& service_;
  const std::string name_;
  health::HealthCheckResponse msg_ ABSL_GUARDED_BY(service_.mu_);  // the message being written
  std::optional<Status> sent_ ABSL_GUARDED_BY(service_.mu_);
  std::optional<Status> pending_ ABSL_GUARDED_BY(service_.mu_);
  bool writing_ ABSL_GUARDED_BY(service_.mu_) = false;
  bool end_ ABSL_GUARDED_BY(service_.mu_) = false;
  bool finished_ ABSL_GUARDED_BY(service_.mu_) = false;

  friend class HealthService;
};

HealthService::~HealthService() = default;

HealthService::Status HealthService::StatusOf(const std::string& service) const {
  if (!Known(service)) return health::HealthCheckResponse::SERVICE_UNKNOWN;
  const bool up = serving_ && !shut_down_ && (service != kStorageService || storage_writable_);
  return up ? health::HealthCheckResponse::SERVING : health::HealthCheckResponse::NOT_SERVING;
}

void HealthService::NotifyWatchers() {
  for (Watcher* w : watchers_) {
    w->service_.mu_.AssertHeld();  // w->service_ is this service: mu_ is held
    w->Update(StatusOf(w->name_));
  }
}

void HealthService::SetServing(bool serving) {
  core::MutexLock lock(&mu_);
  if (shut_down_) return;
  serving_ = serving;
  NotifyWatchers();
}

void HealthService::SetStorageWritable(bool writable) {
  core::MutexLock lock(&mu_);
  if (shut_down_ || storage_writable_ == writable) return;
  storage_writable_ = writable;
  NotifyWatchers();
}

void HealthService::Shutdown() {
  core::MutexLock lock(&mu_);
  shut_down_ = true;
  for (Watcher* w : watchers_) {
    w->service_.mu_.AssertHeld();  // w->service_ is this service: mu_ is held
    w->Update(StatusOf(w->name_));
    w->End();
  }
}

grpc::ServerUnaryReactor* HealthService::Check(grpc::CallbackServerContext* ctx,
                                               const health::HealthCheckRequest* req,
                                               health::HealthCheckResponse* resp) {
  grpc::ServerUnaryReactor* reactor = ctx->DefaultReactor();
  core::MutexLock lock(&mu_);
  if (!Known(req->service())) {
    reactor->Finish(grpc::Status(
        grpc::NOT_FOUND,
        absl::StrCat("unknown service \"", req->service(), "\"; this server has \"\", \"",
                     kOurService, "\" and \"", kStorageService, "\"")));
    return reactor;
  }
  resp->set_status(StatusOf(req->service()));
  reactor->Finish(grpc::Status::OK);
  return reactor;
}

grpc::ServerWriteReactor<health::HealthCheckResponse>* HealthService::Watch(
    grpc::CallbackServerContext*, const health::HealthCheckRequest* req) {
  auto* w = new Watcher(*this, req->service());
  core::MutexLock lock(&mu_);
  watchers_.insert(w);
  w->service_.mu_.AssertHeld();  // made with *this just above
  w->Update(StatusOf(w->name_));
  if (shut_down_) w->End();
  return w;
}

}  // namespace odu::server
