// The gRPC service (proto/odufinder/v1/odufinder.proto) over a library::Library: decode and check
// the request, run it on the worker pool, encode the answer. Callback API; handlers never block
// gRPC's threads: image decoding, features and SQLite writes run on `workers` own threads.
//
// Limits: at most `max_concurrent_recognize` Recognize calls are queued or running, the next
// one fails at once with RESOURCE_EXHAUSTED (a robot should back off, not pile up). AddView
// has its own bound. Calls whose deadline passed or that were cancelled stop at the next stage
// boundary. While draining (shutdown), new calls get UNAVAILABLE.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "auth.h"
#include "input_check.h"
#include "metrics.h"
#include "odu/core/thread_pool.h"
#include "odu/library/library.h"
#include "odufinder/v1/odufinder.grpc.pb.h"

namespace spdlog {
class logger;
}

namespace odu::server {

struct ServiceOptions {
  int workers = 2;                   // threads for decoding, features, storage
  int max_concurrent_recognize = 8;  // queued + running; beyond: RESOURCE_EXHAUSTED
  int max_concurrent_add_view = 8;
  // The share of each limit one caller may hold (at least one slot): a caller is a token's or
  // client certificate's identity, or, without either, one connection (gRPC peer).
  double caller_share = 0.5;
  ImageLimits image_limits;
  // A lower pixel limit for Recognize: robot crops and camera frames are small, and a small
  // file claiming a huge image must not buy a large allocation (AddView keeps image_limits).
  int64_t recognize_max_pixels = 12'000'000;
  bool json_logs = false;  // one JSON object per call
  // --auth-tokens: who may call what (auth.h). Null: every caller is admin, as "anonymous"
  // (or the client certificate's common name under mTLS): the loopback default.
  std::shared_ptr<TokenFile> tokens;
  // The server's HTTP gateway (http_api.h) calls over the in-process channel; the client
  // certificate it verified reaches the service as metadata kHttpCertificateMetadata
  // "SECRET NAME", believed only with this process's secret (random, made at start-up, never
  // sent off the machine). Empty: that metadata is never believed.
  std::string in_process_secret;
  // --backup-dir: Backup creates its files here and nowhere else. Empty: Backup is refused
  // with FAILED_PRECONDITION.
  std::string backup_dir;
  // --audit-log: one JSON line per call that changes the library. Null: those lines go to the
  // service's log, as "audit" objects.
  std::shared_ptr<spdlog::logger> audit;
  // --metrics-listen: calls, latencies, stages, refusals counted here. Null: none.
  std::shared_ptr<Metrics> metrics;
};

class Service final : public odufinder::v1::Odufinder::CallbackService {
 public:
  // RESOURCE_EXHAUSTED when the workers' threads cannot be started.
  static absl::StatusOr<std::unique_ptr<Service>> Create(library::Library& library,
                                                         const ServiceOptions& options,
                                                         std::shared_ptr<spdlog::logger> log);
  ~Service() override;

  // Shutdown's first half, while gRPC still hands calls to the handlers. From now on new calls
  // get UNAVAILABLE and a running retrain is abandoned (its model is never activated, so its
  // progress streams end now). Returns once no call is running and `quiet` has passed since the
  // drain began and since the last admitted call's arrival or answer, or at `deadline`, with
  // the number of calls still running. The quiet spell is for calls on their way when the
  // signal came and for the next call of a client answered just now: they still reach a
  // handler and get a clean UNAVAILABLE. Refused calls do not extend it, so clients that keep
  // retrying cannot hold the exit to the deadline.
  // After Server::Shutdown they would get CANCELLED from gRPC itself, which kills calls it has
  // received but not yet handed to a handler (gRPC 1.51; grpc/grpc#41785), so Shutdown must
  // come after this.
  int Drain(std::chrono::steady_clock::time_point deadline, std::chrono::milliseconds quiet);

  grpc::ServerUnaryReactor* Recognize(grpc::CallbackServerContext* ctx,
                                      const odufinder::v1::RecognizeRequest* req,
                                      odufinder::v1::RecognizeResponse* resp) override;
  grpc::ServerUnaryReactor* AddView(grpc::CallbackServerContext* ctx,
                                    const odufinder::v1::AddViewRequest* req,
                                    odufinder::v1::AddViewResponse* resp) override;
  grpc::ServerWriteReactor<odufinder::v1::RetrainProgress>* Retrain(
      grpc::CallbackServerContext* ctx, const odufinder::v1::RetrainRequest* req) override;
  grpc::ServerUnaryReactor* CancelRetrain(grpc::CallbackServerContext* ctx,
                                          const odufinder::v1::CancelRetrainRequest* req,
                                          odufinder::v1::CancelRetrainResponse* resp) override;
  grpc::ServerUnaryReactor* ListObjects(grpc::CallbackServerContext* ctx,
                                        const odufinder::v1::ListObjectsRequest* req,
                                        odufinder::v1::ListObjectsResponse* resp) override;
  grpc::ServerUnaryReactor* GetObject(grpc::CallbackServerContext* ctx,
                                      const odufinder::v1::GetObjectRequest* req,
                                      odufinder::v1::GetObjectResponse* resp) override;
  grpc::ServerUnaryReactor* DeleteView(grpc::CallbackServerContext* ctx,
                                       const odufinder::v1::DeleteViewRequest* req,
                                       odufinder::v1::DeleteViewResponse* resp) override;
  grpc::ServerUnaryReactor* DeleteObject(grpc::CallbackServerContext* ctx,
                                         const odufinder::v1::DeleteObjectRequest* req,
                                         odufinder::v1::DeleteObjectResponse* resp) override;
  grpc::ServerUnaryReactor* GetStats(grpc::CallbackServerContext* ctx,
                                     const odufinder::v1::GetStatsRequest* req,
                                     odufinder::v1::GetStatsResponse* resp) override;
  grpc::ServerUnaryReactor* Backup(grpc::CallbackServerContext* ctx,
                                   const odufinder::v1::BackupRequest* req,
                                   odufinder::v1::BackupResponse* resp) override;
  grpc::ServerUnaryReactor* GetViewImage(grpc::CallbackServerContext* ctx,
                                         const odufinder::v1::GetViewImageRequest* req,
                                         odufinder::v1::GetViewImageResponse* resp) override;

 private:
  class CallLog;
  class AdmittedReactor;
  // Authorizes the caller for `method`, then runs `work` on the pool, finishing the reactor
  // with its status. `target` (what the call acts on: a label, a view id, a backup name) and
  // `robot_id` go to the call's log line and, for a call that changes the library, its audit
  // line, cut and escaped.
  grpc::ServerUnaryReactor* Run(grpc::CallbackServerContext* ctx, const char* method,
                                std::atomic<int>* in_flight, int limit,
                                std::function<grpc::Status(int64_t* model_version)> work,
                                std::string_view target = {}, std::string_view robot_id = {});
  // Who the caller is (bearer token, else client certificate; UNAUTHENTICATED without a known
  // identity), noted in `log` and counted, then whether its role allows `method`
  // (PERMISSION_DENIED naming the method and the role it needs).
  // `caller` is set to whose share of the call slots the call takes.
  absl::Status Authorize(grpc::CallbackServerContext* ctx, const char* method, CallLog* log,
                         std::string* caller);
  int CallerLimit(int limit) const;
  bool TakeCallerSlot(const std::string& key, int caller_limit);
  void ReleaseCallerSlot(const std::string& key);
  absl::StatusOr<Identity> Identify(grpc::CallbackServerContext* ctx, const char* method);
  static absl::Status Permit(const Identity& who, const char* method);
  void CountCall(const std::string& identity);
  void CountRobotCall(std::string_view robot_id);

  Service(library::Library& library, const ServiceOptions& options,
          std::shared_ptr<spdlog::logger> log, std::unique_ptr<core::ThreadPool> pool);

  library::Library& library_;
  const ServiceOptions options_;
  std::shared_ptr<spdlog::logger> log_;
  // A call to be served gets a token, held until its answer is handed to gRPC (Drain waits for
  // it); while draining, Enter() refuses it with nullptr (answer ShuttingDown()).
  class CallToken;
  std::shared_ptr<CallToken> Enter();
  void EndCall();
  static grpc::Status ShuttingDown();
  void NoteActivity();  // last_activity_ns_ = now, never backwards

  std::atomic<bool> draining_{false};
  core::Mutex calls_mu_;  // with calls_cv_: Drain waits for active_calls_ to reach 0
  core::CondVar calls_cv_;
  std::atomic<int> active_calls_{0};
  std::atomic<int64_t> last_activity_ns_{0};  // steady clock: a served call's entry or answer
  std::atomic<int> recognize_in_flight_{0};
  std::atomic<int> add_view_in_flight_{0};
  std::atomic<int> other_in_flight_{0};
  std::atomic<uint64_t> recognize_calls_{0};
  std::atomic<uint64_t> add_view_calls_{0};
  core::Mutex slots_mu_;
  absl::flat_hash_map<std::string, int> caller_slots_ ABSL_GUARDED_BY(slots_mu_);  // held, > 0
  core::Mutex identity_mu_;
  absl::flat_hash_map<std::string, uint64_t> calls_by_identity_ ABSL_GUARDED_BY(identity_mu_);
  // Recognize / AddView calls per robot_id (valid, non-empty ones), at most kMaxRobotsCounted
  // keys; the calls of robots beyond them are counted under kOtherRobots.
  absl::flat_hash_map<std::string, uint64_t> calls_by_robot_ ABSL_GUARDED_BY(identity_mu_);
  const double started_;
  const std::unique_ptr<core::ThreadPool> pool_;  // the workers
};

// absl::Status -> grpc::Status (the codes are the same numbers).
grpc::Status ToGrpc(const absl::Status& s);

}  // namespace odu::server
