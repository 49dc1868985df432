#include "service.h"

#include <spdlog/spdlog.h>

#include <chrono>
#include <cmath>
#include <ctime>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "backup_dir.h"
#include "log_format.h"
#include "model_options_proto.h"

namespace odu::server {
namespace v1 = odufinder::v1;
namespace {

// An admission refusal's trailer: the call may be retried after about this long (the client
// library backs off with jitter from it; docs/FLEET.md). Other RESOURCE_EXHAUSTED answers (a
// message too large, gRPC's memory quota) carry none and are not retried.
constexpr char kRetryAfterKey[] = "odu-retry-after-ms";
constexpr char kRetryAfterMs[] = "100";

double NowSeconds() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

const char* CodeName(grpc::StatusCode c) {
  switch (c) {
    case grpc::OK:
      return "OK";
    case grpc::CANCELLED:
      return "CANCELLED";
    case grpc::UNKNOWN:
      return "UNKNOWN";
    case grpc::INVALID_ARGUMENT:
      return "INVALID_ARGUMENT";
    case grpc::DEADLINE_EXCEEDED:
      return "DEADLINE_EXCEEDED";
    case grpc::NOT_FOUND:
      return "NOT_FOUND";
    case grpc::ALREADY_EXISTS:
      return "ALREADY_EXISTS";
    case grpc::PERMISSION_DENIED:
      return "PERMISSION_DENIED";
    case grpc::RESOURCE_EXHAUSTED:
      return "RESOURCE_EXHAUSTED";
    case grpc::FAILED_PRECONDITION:
      return "FAILED_PRECONDITION";
    case grpc::ABORTED:
      return "ABORTED";
    case grpc::OUT_OF_RANGE:
      return "OUT_OF_RANGE";
    case grpc::UNIMPLEMENTED:
      return "UNIMPLEMENTED";
    case grpc::INTERNAL:
      return "INTERNAL";
    case grpc::UNAVAILABLE:
      return "UNAVAILABLE";
    case grpc::DATA_LOSS:
      return "DATA_LOSS";
    case grpc::UNAUTHENTICATED:
      return "UNAUTHENTICATED";
    default:
      return "?";
  }
}

bool Expired(grpc::CallbackServerContext* ctx) {
  return ctx->IsCancelled() || ctx->deadline() < std::chrono::system_clock::now();
}

void FillView(const storage::ViewRecord& v, v1::ViewInfo* out) {
  out->set_view_id(v.id);
  out->set_object_id(v.object_id);
  out->set_label(v.label);
  out->set_request_id(v.request_id);
  out->set_source(v.source);
  out->set_robot_id(v.robot_id);
  out->set_image_width(v.image_width);
  out->set_image_height(v.image_height);
  out->set_num_keypoints(v.num_keypoints);
  out->set_created_at_unix_ms(v.created_at_ms);
}

void FillObject(const storage::ObjectRecord& o, v1::ObjectInfo* out) {
  out->set_object_id(o.id);
  out->set_label(o.label);
  out->set_num_views(o.num_views);
  out->set_created_at_unix_ms(o.created_at_ms);
}

void FillModel(const library::ModelInfo& m, v1::ModelStats* out) {
  out->set_version(m.version);
  out->set_branching(m.branching);
  out->set_levels(m.levels);
  out->set_seed(m.seed);
  out->set_words(m.words);
  out->set_views(m.views);
  out->set_objects(m.objects);
  out->set_training_descriptors(m.training_descriptors);
  out->set_sha256(m.sha256);
  out->set_created_at_unix_ms(m.created_at_ms);
  out->set_build_seconds(m.build_seconds);
}

void FillProgress(const library::RetrainStatus& s, v1::RetrainProgress* out) {
  out->set_phase(s.phase);
  out->set_done(s.done);
  out->set_total(s.total);
  if (s.finished && s.status.ok()) FillModel(s.model, out->mutable_model());
}

bool ChangesLibrary(std::string_view method) {
  return method == "AddView" || method == "DeleteView" || method == "DeleteObject" ||
         method == "Retrain" || method == "CancelRetrain" || method == "Backup";
}

// Now, as 2026-12-20T20:39:53.123Z.
std::string UtcNow() {
  const auto now = std::chrono::system_clock::now();
  const std::time_t t = std::chrono::system_clock::to_time_t(now);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof(buf), "%Y-%m-%dT%H:%M:%S", &tm);
  const int ms = static_cast<int>(
      std::chrono::duration_cast<std::chrono::milliseconds>(now.time_since_epoch()).count() % 1000);
  return absl::StrFormat("%s.%03dZ", buf, ms);
}

// A caller's string for a log field: escaped and cut (EscapeForLog).
std::string LogField(std::string_view s) { return EscapeForLog(s, 64); }

}  // namespace

// One log line per call: method, peer, identity, robot id, target, status, latency, model
// version; and for a call that changes the library, one audit line.
class Service::CallLog {
 public:
  CallLog(const Service& service, grpc::CallbackServerContext* ctx, const char* method,
          std::string_view target, std::string_view robot_id)
      : service_(service),
        method_(method),
        peer_(LogField(ctx->peer())),
        target_(LogField(target)),
        robot_id_(LogField(robot_id)),
        start_(NowSeconds()) {}
  void SetIdentity(const Identity& who) { identity_ = who; }
  std::string identity() const { return identity_ ? identity_->name : "-"; }
  void Done(const grpc::Status& status, int64_t model_version, const std::string& extra = {}) {
    const double ms = (NowSeconds() - start_) * 1000;
    if (service_.options_.metrics) {
      service_.options_.metrics->CountCall(method_, CodeName(status.error_code()), ms / 1000,
                                           identity_ ? identity_->name : "");
    }
    // Our messages quote what callers sent (cut and escaped); escaped again here for whatever a
    // lower layer put in, but cut later: they say what was wrong.
    const std::string message = EscapeForLog(status.error_message(), 512);
    nlohmann::json j = {{"method", method_},
                        {"peer", peer_},
                        {"status", CodeName(status.error_code())},
                        {"latency_ms", ms},
                        {"model_version", model_version}};
    if (identity_) {
      j["identity"] = identity_->name;
      j["role"] = RoleName(identity_->role);
    }
    if (!robot_id_.empty()) j["robot_id"] = robot_id_;
    if (!target_.empty()) j["target"] = target_;
    if (!status.ok()) j["message"] = message;
    if (!extra.empty()) j["detail"] = extra;
    const std::string who =
        identity_ ? absl::StrCat(" ", identity_->name, "/", RoleName(identity_->role)) : " -";
    const std::string text = absl::StrFormat(
        "%s %s%s%s%s %s %.1f ms model %d%s%s", method_, peer_, who,
        robot_id_.empty() ? "" : " robot " + robot_id_,
        target_.empty() ? "" : " target \"" + target_ + "\"", CodeName(status.error_code()), ms,
        model_version, status.ok() ? "" : ": " + message, extra.empty() ? "" : " " + extra);
    service_.log_->info("{}", CallBody(service_.options_.json_logs, j, text));
    if (ChangesLibrary(method_)) Audit(status);
  }

 private:
  void Audit(const grpc::Status& status) const {
    nlohmann::json a = {{"time", UtcNow()},
                        {"identity", identity_ ? identity_->name : ""},
                        {"role", identity_ ? RoleName(identity_->role) : ""},
                        {"via", identity_ ? identity_->via : ""},
                        {"peer", peer_},
                        {"method", method_},
                        {"target", target_},
                        {"status", CodeName(status.error_code())}};
    if (!robot_id_.empty()) a["robot_id"] = robot_id_;
    if (service_.options_.audit) {
      service_.options_.audit->info("{}", JsonDump(a));
    } else if (service_.options_.json_logs) {
      service_.log_->info("\"audit\":{}", JsonDump(a));
    } else {
      service_.log_->info("audit {}", JsonDump(a));
    }
  }

  const Service& service_;
  const char* method_;
  std::string peer_, target_, robot_id_;
  std::optional<Identity> identity_;
  double start_;
};

grpc::Status ToGrpc(const absl::Status& s) {
  if (s.ok()) return grpc::Status::OK;
  return grpc::Status(static_cast<grpc::StatusCode>(s.code()), std::string(s.message()));
}

// ---------------------------------------------------------------------------------------------

// A served call, from its handler's entry until its answer is handed to gRPC (Drain waits for
// it); its arrival and its answer restart Drain's quiet spell.
class Service::CallToken {
 public:
  explicit CallToken(Service& service) : service_(service) { service_.NoteActivity(); }
  ~CallToken() {
    // An answer restarts the quiet spell too: its client may send the next call at once.
    service_.NoteActivity();
    service_.EndCall();
  }
  CallToken(const CallToken&) = delete;
  CallToken& operator=(const CallToken&) = delete;

 private:
  Service& service_;
};

absl::StatusOr<std::unique_ptr<Service>> Service::Create(library::Library& library,
                                                         const ServiceOptions& options,
                                                         std::shared_ptr<spdlog::logger> log) {
  absl::StatusOr<std::unique_ptr<core::ThreadPool>> pool =
      core::ThreadPool::Create(std::max(1, options.workers));
  if (!pool.ok()) return pool.status();
  return std::unique_ptr<Service>(new Service(library, options, std::move(log), *std::move(pool)));
}

Service::Service(library::Library& library, const ServiceOptions& options,
                 std::shared_ptr<spdlog::logger> log, std::unique_ptr<core::ThreadPool> pool)
    : library_(library),
      options_(options),
      log_(std::move(log)),
      started_(NowSeconds()),
      pool_(std::move(pool)) {}

Service::~Service() = default;

absl::StatusOr<Identity> Service::Identify(grpc::CallbackServerContext* ctx, const char* method) {
  std::optional<std::string> common_name;
  if (std::shared_ptr<const grpc::AuthContext> auth = ctx->auth_context();
      auth != nullptr && auth->IsPeerAuthenticated()) {
    for (const grpc::string_ref& v : auth->FindPropertyValues("x509_common_name")) {
      // The CA signed it, but it still reaches logs and statistics: escaped and cut like any
      // caller string (a tokens-file name never needs escaping, so a match is unaffected).
      common_name = EscapeForLog(std::string_view(v.data(), v.size()), 64);
      break;
    }
  }
  if (auto it = ctx->client_metadata().find(kHttpCertificateMetadata);
      it != ctx->client_metadata().end()) {
    // From the HTTP gateway in this process, with the secret only it knows: the common name of
    // the client certificate it verified. Anyone else sending this metadata is refused.
    const std::string_view value(it->second.data(), it->second.size());
    const size_t space = value.find(' ');
    const std::string& want = options_.in_process_secret;
    if (want.empty() || space == std::string_view::npos ||
        !SameSecret(value.substr(0, space), want)) {
      return absl::UnauthenticatedError(
          absl::StrCat(kHttpCertificateMetadata, " metadata is only the server's own"));
    }
    common_name = EscapeForLog(value.substr(space + 1), 64);
  }
  if (options_.tokens == nullptr) {
    // No --auth-tokens: everyone is admin (the loopback default; docs/SECURITY.md).
    return common_name ? Identity{*common_name, Role::kAdmin, "certificate"}
                       : Identity{"anonymous", Role::kAdmin, "none"};
  }
  const std::shared_ptr<const TokenTable> table = options_.tokens->table();
  std::optional<Identity> who;
  const auto& metadata = ctx->client_metadata();
  if (auto it = metadata.find("authorization"); it != metadata.end()) {
    const std::optional<std::string_view> token =
        BearerToken(std::string_view(it->second.data(), it->second.size()));
    if (!token) {
      return absl::UnauthenticatedError("the authorization metadata is not \"Bearer TOKEN\"");
    }
    who = table->FindToken(*token);
    if (!who) {
      return absl::UnauthenticatedError(
          "the bearer token is not in the server's tokens file (revoked, or mistyped)");
    }
  } else if (common_name) {
    who = table->FindCertificate(*common_name);
    if (!who) {
      return absl::UnauthenticatedError(absl::StrCat(
          "the client certificate's common name \"", *common_name, "\"",
          " is not an x509 line of the server's tokens file, and the call has no bearer token"));
    }
  } else {
    return absl::UnauthenticatedError(
        absl::StrCat(method,
                     " needs a bearer token (metadata authorization: Bearer TOKEN; odufinder "
                     "--token-file or ODUFINDER_TOKEN) or a client certificate the server knows"));
  }
  return *who;
}

absl::Status Service::Permit(const Identity& who, const char* method) {
  const std::optional<Role> needs = RequiredRole(method);
  if (!needs) return absl::InternalError(absl::StrCat(method, " has no role in auth.cc"));
  if (static_cast<int>(who.role) < static_cast<int>(*needs)) {
    return absl::PermissionDeniedError(absl::StrCat(method, " needs role ", RoleName(*needs), "; ",
                                                    who.name, " has role ", RoleName(who.role)));
  }
  return absl::OkStatus();
}

absl::Status Service::Authorize(grpc::CallbackServerContext* ctx, const char* method, CallLog* log,
                                std::string* caller) {
  absl::StatusOr<Identity> who = Identify(ctx, method);
  if (!who.ok()) return who.status();
  log->SetIdentity(*who);
  CountCall(who->name);
  // Whose share of the call slots this call takes: a known identity's, else the connection's
  // (every caller is "anonymous" without tokens or client certificates).
  *caller = who->via == "none" ? "peer " + ctx->peer() : "identity " + who->name;
  return Permit(*who, method);
}

int Service::CallerLimit(int limit) const {
  return std::max(1, static_cast<int>(std::ceil(limit * options_.caller_share)));
}

bool Service::TakeCallerSlot(const std::string& key, int caller_limit) {
  core::MutexLock lock(&slots_mu_);
  int& held = caller_slots_[key];
  if (held >= caller_limit) {
    if (held == 0) caller_slots_.erase(key);
    return false;
  }
  ++held;
  return true;
}

void Service::ReleaseCallerSlot(const std::string& key) {
  core::MutexLock lock(&slots_mu_);
  auto it = caller_slots_.find(key);
  if (it != caller_slots_.end() && --it->second <= 0) caller_slots_.erase(it);
}

void Service::CountCall(const std::string& identity) {
  core::MutexLock lock(&identity_mu_);
  ++calls_by_identity_[identity];
}

namespace {
constexpr size_t kMaxRobotsCounted = 1000;
constexpr char kOtherRobots[] = "(other robots)";
}  // namespace

void Service::CountRobotCall(std::string_view robot_id) {
  if (robot_id.empty() || !CheckRobotId(robot_id).ok()) return;
  std::string key(robot_id);
  core::MutexLock lock(&identity_mu_);
  auto it = calls_by_robot_.find(key);
  if (it != calls_by_robot_.end()) {
    ++it->second;
  } else if (calls_by_robot_.size() < kMaxRobotsCounted) {
    calls_by_robot_.emplace(std::move(key), 1);
  } else {
    ++calls_by_robot_[kOtherRobots];
  }
}

// An admitted call's reactor: a call that ends early (its deadline passed, its client
// cancelled or went away) gives its slots back at once, not only when a worker reaches it and
// finds it expired; otherwise calls a client already gave up on would keep refusing others.
// A cancelled call a worker is already running still finishes its stage, so at most `workers`
// such calls run beside the limit's.
class Service::AdmittedReactor final : public grpc::ServerUnaryReactor {
 public:
  explicit AdmittedReactor(std::function<void()> release) : release_(std::move(release)) {}
  void OnCancel() override { release_(); }
  void OnDone() override { delete this; }

 private:
  const std::function<void()> release_;  // idempotent
};

grpc::ServerUnaryReactor* Service::Run(grpc::CallbackServerContext* ctx, const char* method,
                                       std::atomic<int>* in_flight, int limit,
                                       std::function<grpc::Status(int64_t*)> work,
                                       std::string_view target, std::string_view robot_id) {
  auto log = std::make_shared<CallLog>(*this, ctx, method, target, robot_id);
  // A call answered without being admitted.
  const auto answer = [&](const grpc::Status& s, bool retry_after) {
    grpc::ServerUnaryReactor* reactor = ctx->DefaultReactor();
    log->Done(s, library_.model_version());
    if (retry_after) ctx->AddTrailingMetadata(kRetryAfterKey, kRetryAfterMs);
    reactor->Finish(s);
    return reactor;
  };
  std::string caller;
  if (absl::Status s = Authorize(ctx, method, log.get(), &caller); !s.ok()) {
    return answer(ToGrpc(s), false);
  }
  CountRobotCall(robot_id);
  std::shared_ptr<CallToken> call = Enter();
  if (call == nullptr) return answer(ShuttingDown(), false);
  if (in_flight->fetch_add(1) >= limit) {
    in_flight->fetch_sub(1);
    if (options_.metrics) options_.metrics->CountRefusal(method, "slots");
    return answer(grpc::Status(grpc::RESOURCE_EXHAUSTED,
                               absl::StrCat(method, ": ", limit,
                                            " calls are already queued or running; retry with "
                                            "backoff")),
                  true);
  }
  // One caller (a robot, or one connection without identities) may hold only its share of
  // the slots, so that it cannot starve the others.
  std::string slot_key = absl::StrCat(method, " ", caller);
  if (const int caller_limit = CallerLimit(limit); !TakeCallerSlot(slot_key, caller_limit)) {
    in_flight->fetch_sub(1);
    if (options_.metrics) options_.metrics->CountRefusal(method, "caller_share");
    return answer(grpc::Status(grpc::RESOURCE_EXHAUSTED,
                               absl::StrCat(method, ": this caller already has ", caller_limit,
                                            " of the ", limit, " slots (--caller-share ",
                                            options_.caller_share, "); retry with backoff")),
                  true);
  }
  if (options_.metrics) options_.metrics->AddInFlight(method, 1);
  // The slots go back once: at the answer, or earlier when the call is cancelled.
  auto released = std::make_shared<std::atomic<bool>>(false);
  std::function<void()> release = [this, method, in_flight, released, slot_key]() {
    if (released->exchange(true)) return;
    in_flight->fetch_sub(1);
    ReleaseCallerSlot(slot_key);
    if (options_.metrics) options_.metrics->AddInFlight(method, -1);
  };
  auto* reactor = new AdmittedReactor(release);
  pool_->Submit([this, ctx, reactor, log, call, release, work = std::move(work)]() mutable {
    grpc::Status s;
    int64_t version = library_.model_version();
    if (Expired(ctx)) {
      s = grpc::Status(ctx->IsCancelled() ? grpc::CANCELLED : grpc::DEADLINE_EXCEEDED,
                       "the call ended before its turn came");
    } else {
      s = work(&version);
    }
    release();
    log->Done(s, version);
    reactor->Finish(s);
    call.reset();
  });
  return reactor;
}

std::shared_ptr<Service::CallToken> Service::Enter() {
  // Counted before draining_ is read, and Drain sets draining_ before it reads the count (both
  // sequentially consistent): a call that saw draining_ false is one Drain waits for.
  active_calls_.fetch_add(1);
  if (draining_) {
    EndCall();
    return nullptr;
  }
  return std::make_shared<CallToken>(*this);
}

void Service::EndCall() {
  if (active_calls_.fetch_sub(1) == 1) {
    core::MutexLock lock(&calls_mu_);
    calls_cv_.SignalAll();
  }
}

grpc::Status Service::ShuttingDown() {
  return grpc::Status(grpc::UNAVAILABLE, "the server is shutting down; retry on another replica");
}

void Service::NoteActivity() {
  const int64_t now = std::chrono::duration_cast<std::chrono::nanoseconds>(
                          std::chrono::steady_clock::now().time_since_epoch())
                          .count();
  int64_t seen = last_activity_ns_.load();
  while (seen < now && !last_activity_ns_.compare_exchange_weak(seen, now)) {
  }
}

int Service::Drain(std::chrono::steady_clock::time_point deadline,
                   std::chrono::milliseconds quiet) {
  using Clock = std::chrono::steady_clock;
  draining_ = true;
  // After draining_: a Retrain that started before it sees draining_ and cancels its own job.
  library_.CancelRetrain();
  NoteActivity();  // the quiet spell also runs from now: calls sent just before the signal
  core::MutexLock lock(&calls_mu_);
  for (;;) {
    const Clock::time_point now = Clock::now();
    if (now >= deadline) break;
    if (active_calls_ > 0) {
      calls_cv_.WaitUntil(&calls_mu_, deadline);
      continue;
    }
    const Clock::time_point quiet_from =
        Clock::time_point(std::chrono::nanoseconds(last_activity_ns_.load())) + quiet;
    if (now >= quiet_from) break;
    calls_cv_.WaitUntil(&calls_mu_, std::min(quiet_from, deadline));
  }
  return active_calls_;
}

grpc::ServerUnaryReactor* Service::Recognize(grpc::CallbackServerContext* ctx,
                                             const v1::RecognizeRequest* req,
                                             v1::RecognizeResponse* resp) {
  ++recognize_calls_;
  return Run(
      ctx, "Recognize", &recognize_in_flight_, options_.max_concurrent_recognize,
      [this, ctx, req, resp](int64_t* version) -> grpc::Status {
        const double t0 = NowSeconds();
        if (absl::Status s = CheckTopN(req->top_n()); !s.ok()) return ToGrpc(s);
        if (absl::Status s = CheckRobotId(req->robot_id()); !s.ok()) return ToGrpc(s);
        // Before any image work: a bad scope costs no SIFT.
        const std::vector<std::string_view> scope(req->scope().begin(), req->scope().end());
        if (absl::Status s = CheckScope(scope); !s.ok()) return ToGrpc(s);
        if (req->has_min_confidence() &&
            !(req->min_confidence() >= 0 && req->min_confidence() <= 1)) {
          return ToGrpc(absl::InvalidArgumentError(
              absl::StrCat("min_confidence is ", req->min_confidence(), ", must be in [0, 1]")));
        }
        ImageLimits limits = options_.image_limits;
        limits.max_pixels = std::min(limits.max_pixels, options_.recognize_max_pixels);
        absl::StatusOr<cv::Mat> img = DecodeChecked(req->image(), limits);
        if (!img.ok()) return ToGrpc(img.status());
        const double t_decode = NowSeconds();
        library::RecognizeParams p;
        p.top_n = req->top_n() == 0 ? kDefaultTopN : req->top_n();
        p.clusters = !req->disable_clusters();
        p.verify = !req->disable_verification();
        p.scope.assign(req->scope().begin(), req->scope().end());
        if (req->has_min_confidence()) p.min_confidence = req->min_confidence();
        absl::StatusOr<library::RecognizeResult> r =
            library_.Recognize(*img, p, [ctx] { return Expired(ctx); });
        if (!r.ok()) return ToGrpc(r.status());
        *version = r->model_version;
        const core::Recognition& rec = r->recognition;
        for (size_t i = 0; i < rec.objects.size(); ++i) {
          const core::Detection& d = rec.objects[i];
          v1::Detection* out = resp->add_detections();
          out->set_object_id(r->object_ids[i]);
          out->set_label(d.label);
          out->set_view_id(d.best_view);
          out->set_score(d.score);
          out->set_confidence(d.confidence);
          out->set_accepted(d.accepted);
          out->set_inliers(d.inliers);
          out->set_matches(d.matches);
          if (!d.box.empty()) {
            out->mutable_box()->set_x(d.box.x);
            out->mutable_box()->set_y(d.box.y);
            out->mutable_box()->set_width(d.box.width);
            out->mutable_box()->set_height(d.box.height);
            for (const cv::Point2f& c : d.outline) {
              v1::Point* pt = out->add_outline();
              pt->set_x(c.x);
              pt->set_y(c.y);
            }
          }
          out->set_clusters(static_cast<int32_t>(d.clusters.size()));
          if (req->include_evidence()) {
            for (int k : d.matched) out->add_matched_keypoints(k);
          }
        }
        if (req->include_evidence()) {
          v1::Evidence* e = resp->mutable_evidence();
          e->mutable_keypoints()->Reserve(static_cast<int>(rec.features.size()));
          for (const core::Keypoint& k : rec.features.keypoints) {
            v1::Keypoint* kp = e->add_keypoints();
            kp->set_x(k.x);
            kp->set_y(k.y);
            kp->set_size(k.scale);
          }
          for (const std::vector<int>& c : rec.clusters) {
            v1::Cluster* out = e->add_clusters();
            for (int k : c) out->add_keypoints(k);
          }
          e->set_radius(rec.radius);
        }
        resp->set_unknown(rec.unknown);
        resp->set_model_version(r->model_version);
        resp->set_num_keypoints(rec.num_keypoints);
        resp->set_num_clusters(static_cast<int32_t>(rec.clusters.size()));
        v1::StageTimes* t = resp->mutable_times();
        t->set_decode_ms((t_decode - t0) * 1000);
        t->set_features_ms(rec.times.features_ms);
        t->set_quantize_ms(rec.times.quantize_ms);
        t->set_cluster_ms(rec.times.cluster_ms);
        t->set_query_ms(rec.times.query_ms);
        t->set_verify_ms(rec.times.verify_ms);
        t->set_total_ms((NowSeconds() - t0) * 1000);
        if (options_.metrics) {
          options_.metrics->ObserveStages(
              {t_decode - t0, rec.times.features_ms / 1000, rec.times.quantize_ms / 1000,
               (rec.times.cluster_ms + rec.times.query_ms) / 1000, rec.times.verify_ms / 1000});
        }
        return grpc::Status::OK;
      },
      {}, req->robot_id());
}

grpc::ServerUnaryReactor* Service::AddView(grpc::CallbackServerContext* ctx,
                                           const v1::AddViewRequest* req,
                                           v1::AddViewResponse* resp) {
  ++add_view_calls_;
  return Run(
      ctx, "AddView", &add_view_in_flight_, options_.max_concurrent_add_view,
      [this, req, resp](int64_t* version) -> grpc::Status {
        if (absl::Status s = CheckLabel(req->label()); !s.ok()) return ToGrpc(s);
        if (absl::Status s = CheckRequestId(req->request_id()); !s.ok()) {
          return ToGrpc(s);
        }
        if (absl::Status s = CheckRobotId(req->robot_id()); !s.ok()) return ToGrpc(s);
        if (absl::Status s = CheckSource(req->source()); !s.ok()) return ToGrpc(s);
        absl::StatusOr<cv::Mat> img = DecodeChecked(req->image(), options_.image_limits);
        if (!img.ok()) return ToGrpc(img.status());
        library::AddViewParams p;
        if (!req->mask().empty()) {
          absl::StatusOr<cv::Mat> mask =
              DecodeMask(req->mask(), img->cols, img->rows, options_.image_limits);
          if (!mask.ok()) return ToGrpc(mask.status());
          p.mask = *std::move(mask);
        }
        p.label = req->label();
        p.request_id = req->request_id();
        p.source = req->source();
        p.robot_id = req->robot_id();
        p.image_bytes = req->image();
        p.image = *std::move(img);
        absl::StatusOr<library::AddViewResult> r = library_.AddView(p);
        if (!r.ok()) return ToGrpc(r.status());
        *version = r->model_version;
        resp->set_view_id(r->view_id);
        resp->set_object_id(r->object_id);
        resp->set_duplicate(r->duplicate);
        resp->set_model_version(r->model_version);
        resp->set_num_keypoints(r->num_keypoints);
        return grpc::Status::OK;
      },
      req->label(), req->robot_id());
}

grpc::ServerUnaryReactor* Service::CancelRetrain(grpc::CallbackServerContext* ctx,
                                                 const v1::CancelRetrainRequest*,
                                                 v1::CancelRetrainResponse* resp) {
  return Run(ctx, "CancelRetrain", &other_in_flight_, 64, [this, resp](int64_t*) {
    resp->set_cancelled(library_.CancelRetrain());
    return grpc::Status::OK;
  });
}

grpc::ServerUnaryReactor* Service::ListObjects(grpc::CallbackServerContext* ctx,
                                               const v1::ListObjectsRequest*,
                                               v1::ListObjectsResponse* resp) {
  return Run(ctx, "ListObjects", &other_in_flight_, 64, [this, resp](int64_t*) {
    absl::StatusOr<std::vector<storage::ObjectRecord>> objects = library_.store().ListObjects();
    if (!objects.ok()) return ToGrpc(objects.status());
    for (const storage::ObjectRecord& o : *objects) FillObject(o, resp->add_objects());
    return grpc::Status::OK;
  });
}

grpc::ServerUnaryReactor* Service::GetObject(grpc::CallbackServerContext* ctx,
                                             const v1::GetObjectRequest* req,
                                             v1::GetObjectResponse* resp) {
  return Run(
      ctx, "GetObject", &other_in_flight_, 64,
      [this, req, resp](int64_t*) {
        if (absl::Status s = CheckLabel(req->label()); !s.ok()) return ToGrpc(s);
        absl::StatusOr<storage::ObjectRecord> o = library_.store().GetObject(req->label());
        if (!o.ok()) return ToGrpc(o.status());
        FillObject(*o, resp->mutable_object());
        absl::StatusOr<std::vector<storage::ViewRecord>> views = library_.store().ListViews(o->id);
        if (!views.ok()) return ToGrpc(views.status());
        for (const storage::ViewRecord& v : *views) FillView(v, resp->add_views());
        return grpc::Status::OK;
      },
      req->label());
}

grpc::ServerUnaryReactor* Service::DeleteView(grpc::CallbackServerContext* ctx,
                                              const v1::DeleteViewRequest* req,
                                              v1::DeleteViewResponse* resp) {
  return Run(
      ctx, "DeleteView", &other_in_flight_, 64,
      [this, req, resp](int64_t*) {
        if (req->view_id() == 0) {
          return grpc::Status(grpc::INVALID_ARGUMENT, "view_id is 0; view ids start at 1");
        }
        absl::StatusOr<bool> r = library_.DeleteView(req->view_id());
        if (!r.ok()) return ToGrpc(r.status());
        resp->set_object_deleted(*r);
        return grpc::Status::OK;
      },
      absl::StrCat(req->view_id()));
}

grpc::ServerUnaryReactor* Service::DeleteObject(grpc::CallbackServerContext* ctx,
                                                const v1::DeleteObjectRequest* req,
                                                v1::DeleteObjectResponse* resp) {
  return Run(
      ctx, "DeleteObject", &other_in_flight_, 64,
      [this, req, resp](int64_t*) {
        if (absl::Status s = CheckLabel(req->label()); !s.ok()) return ToGrpc(s);
        absl::StatusOr<std::vector<uint64_t>> r = library_.DeleteObject(req->label());
        if (!r.ok()) return ToGrpc(r.status());
        resp->set_views_deleted(r->size());
        return grpc::Status::OK;
      },
      req->label());
}

grpc::ServerUnaryReactor* Service::GetStats(grpc::CallbackServerContext* ctx,
                                            const v1::GetStatsRequest*,
                                            v1::GetStatsResponse* resp) {
  return Run(ctx, "GetStats", &other_in_flight_, 64, [this, resp](int64_t* version) {
    const library::LibraryStats s = library_.Stats();
    *version = s.model_version;
    resp->set_objects(s.objects);
    resp->set_views(s.views);
    resp->set_words(s.words);
    resp->set_model_version(s.model_version);
    resp->set_index_memory_bytes(s.memory_bytes);
    resp->set_uptime_seconds(NowSeconds() - started_);
    resp->set_retrain_running(s.retrain.has_value());
    if (s.retrain) FillProgress(*s.retrain, resp->mutable_retrain_progress());
    resp->set_recognize_calls(recognize_calls_);
    resp->set_add_view_calls(add_view_calls_);
    core::MutexLock lock(&identity_mu_);
    for (const auto& [robot, calls] : calls_by_robot_) {
      (*resp->mutable_calls_by_robot())[robot] = calls;
    }
    for (const auto& [name, calls] : calls_by_identity_) {
      (*resp->mutable_calls_by_identity())[name] = calls;
    }
    return grpc::Status::OK;
  });
}

grpc::ServerUnaryReactor* Service::Backup(grpc::CallbackServerContext* ctx,
                                          const v1::BackupRequest* req, v1::BackupResponse* resp) {
  return Run(
      ctx, "Backup", &other_in_flight_, 2,
      [this, req, resp](int64_t*) {
        if (options_.backup_dir.empty()) {
          return grpc::Status(grpc::FAILED_PRECONDITION,
                              "this server takes no backups: it was started without --backup-dir");
        }
        if (absl::Status s = CheckBackupName(req->name()); !s.ok()) return ToGrpc(s);
        const double t0 = NowSeconds();
        absl::StatusOr<uint64_t> bytes =
            BackupInto(library_.store(), options_.backup_dir, req->name());
        if (!bytes.ok()) return ToGrpc(bytes.status());
        resp->set_bytes(*bytes);
        resp->set_seconds(NowSeconds() - t0);
        return grpc::Status::OK;
      },
      req->name());
}

grpc::ServerUnaryReactor* Service::GetViewImage(grpc::CallbackServerContext* ctx,
                                                const v1::GetViewImageRequest* req,
                                                v1::GetViewImageResponse* resp) {
  return Run(
      ctx, "GetViewImage", &other_in_flight_, 64,
      [this, req, resp](int64_t*) {
        if (req->view_id() == 0) {
          return grpc::Status(grpc::INVALID_ARGUMENT, "view_id is 0; view ids start at 1");
        }
        const int max_side = req->max_side() == 0 ? 256 : req->max_side();
        if (max_side < 16 || max_side > 4096) {
          return grpc::Status(
              grpc::INVALID_ARGUMENT,
              absl::StrCat("max_side is ", req->max_side(), ", must be 0 (256) or in 16..4096"));
        }
        absl::StatusOr<std::string> stored = library_.store().LoadImage(req->view_id());
        if (!stored.ok()) return ToGrpc(stored.status());
        // It passed these checks when it was added; a stored image that no longer does is data
        // loss, not the caller's fault.
        absl::StatusOr<cv::Mat> img = DecodeChecked(*stored, options_.image_limits);
        if (!img.ok()) {
          return grpc::Status(grpc::DATA_LOSS,
                              absl::StrCat("the stored image of view ", req->view_id(),
                                           " does not decode: ", img.status().message()));
        }
        resp->set_stored_width(img->cols);
        resp->set_stored_height(img->rows);
        cv::Mat out = *img;
        const int side = std::max(img->cols, img->rows);
        if (side > max_side) {
          const double f = static_cast<double>(max_side) / side;
          cv::resize(
              *img, out,
              cv::Size(std::max(1, cvRound(img->cols * f)), std::max(1, cvRound(img->rows * f))), 0,
              0, cv::INTER_AREA);
        }
        std::vector<uchar> jpeg;
        if (!cv::imencode(".jpg", out, jpeg, {cv::IMWRITE_JPEG_QUALITY, 85})) {
          return grpc::Status(grpc::INTERNAL, "JPEG encoding of the thumbnail failed");
        }
        resp->set_jpeg(jpeg.data(), jpeg.size());
        resp->set_width(out.cols);
        resp->set_height(out.rows);
        return grpc::Status::OK;
      },
      absl::StrCat(req->view_id()));
}

// ---------------------------------------------------------------------------------------------
// Retrain: a server stream fed by the job's listener. Progress is coalesced to the latest
// message while a write is in flight; the final message is never dropped. The client going
// away ends the stream, not the job.

namespace {

class RetrainReactor : public grpc::ServerWriteReactor<v1::RetrainProgress> {
 public:
  // `call` is held until the stream is done (Service::Drain waits for it).
  RetrainReactor(std::shared_ptr<library::RetrainJob> job, std::shared_ptr<void> call,
                 std::function<void(const grpc::Status&)> done)
      : job_(std::move(job)), call_(std::move(call)), done_(std::move(done)) {}

  void Start() {
    // The listener may outlive this reactor by one call (the job copies its listeners before
    // calling them), so it holds the state, not the reactor.
    std::weak_ptr<State> weak = state_;
    handle_ = job_->Subscribe([weak](const library::RetrainStatus& s) {
      if (std::shared_ptr<State> st = weak.lock()) st->Push(s);
    });
    state_->Attach(this);
  }

  void OnWriteDone(bool ok) override { state_->WriteDone(ok); }
  void OnCancel() override { state_->WriteDone(false); }
  void OnDone() override {
    job_->Unsubscribe(handle_);
    state_->Detach();
    delete this;
  }

 private:
  struct State {
    core::Mutex mu;
    RetrainReactor* reactor ABSL_GUARDED_BY(mu) = nullptr;
    bool writing ABSL_GUARDED_BY(mu) = false;
    bool finished ABSL_GUARDED_BY(mu) = false;  // Finish called
    std::optional<library::RetrainStatus> pending ABSL_GUARDED_BY(mu);
    v1::RetrainProgress msg ABSL_GUARDED_BY(mu);

    void Attach(RetrainReactor* r) {
      core::MutexLock lock(&mu);
      reactor = r;
      Pump();
    }
    void Detach() {
      core::MutexLock lock(&mu);
      reactor = nullptr;
    }
    void Push(const library::RetrainStatus& s) {
      core::MutexLock lock(&mu);
      if (pending && pending->finished) return;
      pending = s;
      Pump();
    }
    void WriteDone(bool ok) {
      core::MutexLock lock(&mu);
      if (ok) writing = false;
      if (!ok && reactor != nullptr && !finished) {
        finished = true;  // the client went away; the job goes on
        reactor->Finish(grpc::Status(grpc::CANCELLED, "client went away"));
        return;
      }
      Pump();
    }
    // gRPC 1.51 runs reactions on its own executor threads, so StartWrite / Finish under `mu`
    // cannot re-enter this state on this thread.
    void Pump() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) {
      if (reactor == nullptr || writing || finished || !pending) return;
      const library::RetrainStatus s = *pending;
      if (s.finished && !s.status.ok()) {
        finished = true;
        reactor->done_(ToGrpc(s.status));
        reactor->Finish(ToGrpc(s.status));
        return;
      }
      if (s.finished && msg.phase() == library::kPhaseDone) {
        finished = true;
        reactor->done_(grpc::Status::OK);
        reactor->Finish(grpc::Status::OK);
        return;
      }
      msg.Clear();
      FillProgress(s, &msg);
      writing = true;
      if (!s.finished) pending.reset();
      reactor->StartWrite(&msg);
    }
  };

  std::shared_ptr<library::RetrainJob> job_;
  std::shared_ptr<void> call_;
  std::function<void(const grpc::Status&)> done_;
  std::shared_ptr<State> state_ = std::make_shared<State>();
  uint64_t handle_ = 0;
};

class ImmediateWriteReactor : public grpc::ServerWriteReactor<v1::RetrainProgress> {
 public:
  explicit ImmediateWriteReactor(const grpc::Status& s) { Finish(s); }
  void OnDone() override { delete this; }
};

}  // namespace

grpc::ServerWriteReactor<v1::RetrainProgress>* Service::Retrain(grpc::CallbackServerContext* ctx,
                                                                const v1::RetrainRequest* req) {
  auto log =
      std::make_shared<CallLog>(*this, ctx, "Retrain", std::string_view{}, std::string_view{});
  auto fail = [&](const grpc::Status& s) {
    log->Done(s, library_.model_version());
    return new ImmediateWriteReactor(s);
  };
  std::string caller;  // a retrain takes no call slot: only one runs at a time
  if (absl::Status s = Authorize(ctx, "Retrain", log.get(), &caller); !s.ok())
    return fail(ToGrpc(s));
  std::shared_ptr<CallToken> call = Enter();
  if (call == nullptr) return fail(ShuttingDown());
  // The options set in the request on top of the current model's; StartRetrain validates
  // the result (core/model_options.h has the limits).
  library::RetrainParams p;
  p.change = [request = *req](core::ModelOptions& o) { return ApplyRetrainRequest(request, &o); };
  absl::StatusOr<std::shared_ptr<library::RetrainJob>> job = library_.StartRetrain(p);
  if (!job.ok()) return fail(ToGrpc(job.status()));
  // Drain cancels the running retrain after setting draining_; one that started meanwhile is
  // cancelled here (its stream then ends like any cancelled retrain's).
  if (draining_) library_.CancelRetrain();
  log_->info("{}", MessageBody(options_.json_logs,
                               absl::StrCat("retrain ", (*job)->id(), " started by ",
                                            log->identity(), " at ", LogField(ctx->peer()))));
  auto* reactor = new RetrainReactor(*job, std::move(call), [this, log](const grpc::Status& s) {
    log->Done(s, library_.model_version());
  });
  reactor->Start();
  return reactor;
}

}  // namespace odu::server
