#include "odu/client/client.h"

#include <arpa/inet.h>
#include <grpcpp/grpcpp.h>
#include <netdb.h>
#include <sys/socket.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <optional>
#include <random>
#include <string_view>
#include <thread>

#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "channel_target.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "in_process.h"
#include "odu/core/address.h"
#include "odu/core/mutex.h"
#include "odu/core/thread_pool.h"
#include "odufinder/v1/odufinder.grpc.pb.h"
#include "retrain_request.h"

namespace odu::client {
namespace v1 = odufinder::v1;
namespace {

double NowMs() {
  return std::chrono::duration<double, std::milli>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

std::chrono::system_clock::time_point DeadlineIn(double seconds) {
  return std::chrono::system_clock::now() +
         std::chrono::microseconds(static_cast<int64_t>(seconds * 1e6));
}

absl::Status FromGrpc(const grpc::Status& s, const std::string& address) {
  if (s.ok()) return absl::OkStatus();
  std::string msg = s.error_message();
  if (s.error_code() == grpc::UNAVAILABLE) {
    msg = absl::StrCat("server ", address, " unavailable: ", msg,
                       " (is odufinder-server running there?)");
  } else if (s.error_code() == grpc::DEADLINE_EXCEEDED) {
    msg = absl::StrCat("deadline exceeded talking to ", address, ": ", msg);
  }
  return absl::Status(static_cast<absl::StatusCode>(s.error_code()), msg);
}

// The server's "odu-retry-after-ms" trailer on a RESOURCE_EXHAUSTED admission refusal.
std::optional<double> RetryAfterMs(const grpc::Status& s, const grpc::ClientContext& ctx) {
  if (s.error_code() != grpc::RESOURCE_EXHAUSTED) return std::nullopt;
  const auto& trailers = ctx.GetServerTrailingMetadata();
  auto it = trailers.find("odu-retry-after-ms");
  if (it == trailers.end()) return std::nullopt;
  double ms = 0;
  if (!absl::SimpleAtod(absl::string_view(it->second.data(), it->second.size()), &ms) ||
      !(ms >= 0) || ms > 60000) {
    return std::nullopt;
  }
  return ms;
}

Detection FromProto(const v1::Detection& d) {
  Detection out;
  out.object_id = d.object_id();
  out.label = d.label();
  out.view_id = d.view_id();
  out.score = d.score();
  out.confidence = d.confidence();
  out.accepted = d.accepted();
  out.inliers = d.inliers();
  out.matches = d.matches();
  if (d.has_box()) out.box = Box{d.box().x(), d.box().y(), d.box().width(), d.box().height()};
  out.outline.reserve(d.outline_size());
  for (const v1::Point& p : d.outline()) out.outline.push_back(Point{p.x(), p.y()});
  out.clusters = d.clusters();
  out.matched_keypoints.assign(d.matched_keypoints().begin(), d.matched_keypoints().end());
  return out;
}

ModelStats FromProto(const v1::ModelStats& m) {
  ModelStats out;
  out.version = m.version();
  out.branching = m.branching();
  out.levels = m.levels();
  out.seed = m.seed();
  out.words = m.words();
  out.views = m.views();
  out.objects = m.objects();
  out.training_descriptors = m.training_descriptors();
  out.sha256 = m.sha256();
  out.created_at_unix_ms = m.created_at_unix_ms();
  out.build_seconds = m.build_seconds();
  return out;
}

ObjectInfo FromProto(const v1::ObjectInfo& o) {
  return {o.object_id(), o.label(), o.num_views(), o.created_at_unix_ms()};
}

ViewInfo FromProto(const v1::ViewInfo& v) {
  ViewInfo out;
  out.view_id = v.view_id();
  out.object_id = v.object_id();
  out.label = v.label();
  out.request_id = v.request_id();
  out.source = v.source();
  out.robot_id = v.robot_id();
  out.image_width = v.image_width();
  out.image_height = v.image_height();
  out.num_keypoints = v.num_keypoints();
  out.created_at_unix_ms = v.created_at_unix_ms();
  return out;
}

// The addresses of a comma-separated list ("h1:p1,h2:p2"); one entry for a single address.
std::vector<std::string> SplitAddresses(const std::string& address) {
  if (address.find(',') == std::string::npos) return {address};
  return absl::StrSplit(address, ',', absl::SkipWhitespace());
}

// HOST gets the default port: "robot-hub" -> "robot-hub:50051", "[::1]" / "::1" ->
// "[::1]:50051". A HOST:PORT, or anything in gRPC's scheme syntax (dns:///, unix:, ipv4:, ...),
// is left as it is.
std::string WithDefaultPort(const std::string& entry) {
  if (entry.find(":/") != std::string::npos || absl::StartsWith(entry, "unix:") ||
      absl::StartsWith(entry, "unix-abstract:") || absl::StartsWith(entry, "ipv4:") ||
      absl::StartsWith(entry, "ipv6:") || absl::StartsWith(entry, "vsock:") ||
      absl::StartsWith(entry, "dns:")) {
    return entry;
  }
  const std::string port = absl::StrCat(":", Client::kDefaultPort);
  if (!entry.empty() && entry.front() == '[') {
    return entry.back() == ']' ? entry + port : entry;  // [v6] or [v6]:PORT
  }
  const size_t colons = static_cast<size_t>(std::count(entry.begin(), entry.end(), ':'));
  if (colons == 0) return entry + port;
  in6_addr a6{};
  if (colons > 1 && inet_pton(AF_INET6, entry.c_str(), &a6) == 1) {
    return absl::StrCat("[", entry, "]", port);  // a bare IPv6 literal
  }
  return entry;
}

}  // namespace

namespace internal {

absl::StatusOr<std::string> ChannelTarget(const std::string& address) {
  std::vector<std::string> list = SplitAddresses(address);
  for (std::string& entry : list) entry = WithDefaultPort(entry);
  if (list.size() == 1) return list[0];  // gRPC's own syntax: HOST:PORT, dns:///NAME:PORT, ...
  // gRPC's static lists take IP literals of one family: names are resolved here, once.
  std::vector<std::string> v4;
  std::vector<std::string> v6;
  for (const std::string& item : list) {
    const size_t colon = item.rfind(':');
    if (colon == std::string::npos || colon + 1 == item.size() ||
        item.find("://") != std::string::npos) {
      return absl::InvalidArgumentError(absl::StrCat(
          "server address list entry '", item, "' is not HOST:PORT (a list is HOST:PORT,...; ",
          "for a DNS name with several records use dns:///NAME:PORT alone)"));
    }
    std::string host = item.substr(0, colon);
    const std::string port = item.substr(colon + 1);
    if (host.size() >= 2 && host.front() == '[' && host.back() == ']') {
      host = host.substr(1, host.size() - 2);
    }
    in_addr a4{};
    in6_addr a6{};
    if (inet_pton(AF_INET, host.c_str(), &a4) == 1) {
      v4.push_back(absl::StrCat(host, ":", port));
      continue;
    }
    if (inet_pton(AF_INET6, host.c_str(), &a6) == 1) {
      v6.push_back(absl::StrCat("[", host, "]:", port));
      continue;
    }
    addrinfo hints{};
    hints.ai_family = AF_INET;
    hints.ai_socktype = SOCK_STREAM;
    addrinfo* found = nullptr;
    if (const int rc = getaddrinfo(host.c_str(), port.c_str(), &hints, &found); rc != 0) {
      return absl::UnavailableError(absl::StrCat("cannot resolve ", host,
                                                 " (server address list "
                                                 "entry '",
                                                 item, "'): ", gai_strerror(rc)));
    }
    for (addrinfo* ai = found; ai != nullptr; ai = ai->ai_next) {
      char text[INET_ADDRSTRLEN] = {};
      const auto* sin = reinterpret_cast<const sockaddr_in*>(ai->ai_addr);
      if (inet_ntop(AF_INET, &sin->sin_addr, text, sizeof(text)) != nullptr) {
        v4.push_back(absl::StrCat(text, ":", port));
      }
    }
    freeaddrinfo(found);
  }
  if (!v4.empty() && !v6.empty()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "server address list '", address, "' mixes IPv4 and IPv6 addresses; give one family"));
  }
  return v4.empty() ? absl::StrCat("ipv6:", absl::StrJoin(v6, ","))
                    : absl::StrCat("ipv4:", absl::StrJoin(v4, ","));
}

}  // namespace internal

namespace {

bool AllLoopback(const std::string& address) {
  for (const std::string& a : SplitAddresses(address)) {
    if (!core::IsLoopbackAddress(a)) return false;
  }
  return true;
}

}  // namespace

absl::Status ClientOptions::Validate() const {
  if (address.empty()) return absl::InvalidArgumentError("server address is empty");
  if (!(deadline_s > 0)) {
    return absl::InvalidArgumentError(absl::StrCat("deadline_s is ", deadline_s, ", must be > 0"));
  }
  if (max_attempts < 1 || max_attempts > 20) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_attempts is ", max_attempts, ", must be 1..20"));
  }
  if (!(initial_backoff_s > 0) || !(max_backoff_s >= initial_backoff_s)) {
    return absl::InvalidArgumentError(absl::StrCat("backoff ", initial_backoff_s, "..",
                                                   max_backoff_s, " s is not 0 < initial <= max"));
  }
  if (!(connect_timeout_s >= 0.1) || connect_timeout_s > 300) {
    return absl::InvalidArgumentError(
        absl::StrCat("connect_timeout_s is ", connect_timeout_s, ", must be 0.1..300"));
  }
  if (keepalive_time_ms < 1000 || keepalive_timeout_ms < 100) {
    return absl::InvalidArgumentError(
        absl::StrCat("keepalive ", keepalive_time_ms, "/", keepalive_timeout_ms,
                     " ms: time must be >= 1000 ms and timeout >= 100 ms"));
  }
  if (tls_cert_chain_pem.empty() != tls_private_key_pem.empty()) {
    return absl::InvalidArgumentError(
        "a client certificate and its private key go together (mTLS: both, or neither)");
  }
  if (!tls_cert_chain_pem.empty() && tls_root_certs_pem.empty()) {
    return absl::InvalidArgumentError(
        "a client certificate (mTLS) needs TLS: give the root certificates (--tls-ca) too");
  }
  if (!tls_server_name.empty() && tls_root_certs_pem.empty()) {
    return absl::InvalidArgumentError("tls_server_name needs TLS (--tls-ca)");
  }
  for (size_t i = 0; i < token.size(); ++i) {
    const auto c = static_cast<unsigned char>(token[i]);
    if (c < 0x21 || c > 0x7E) {
      return absl::InvalidArgumentError(absl::StrCat(
          "the token has byte ", absl::Hex(c, absl::kZeroPad2), " at offset ", i,
          "; a token is printable ASCII without spaces (a token file's trailing newline is "
          "dropped, nothing else)"));
    }
  }
  if (!token.empty() && tls_root_certs_pem.empty() && !AllLoopback(address)) {
    return absl::InvalidArgumentError(
        absl::StrCat("refusing to send a token in plaintext to ", address,
                     ", which is not a loopback address: use TLS (--tls-ca with the site CA)"));
  }
  if (max_message_bytes < (1 << 16)) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_message_bytes is ", max_message_bytes, ", must be >= 65536"));
  }
  return absl::OkStatus();
}

std::string NewRequestId() {
  thread_local std::mt19937_64 rng{std::random_device{}() ^
                                   (static_cast<uint64_t>(std::random_device{}()) << 32)};
  const uint64_t a = rng(), b = rng();
  const uint32_t p1 = static_cast<uint32_t>(a >> 32);
  const uint16_t p2 = static_cast<uint16_t>(a >> 16);
  const uint16_t p3 = static_cast<uint16_t>((a & 0x0fff) | 0x4000);
  const uint16_t p4 = static_cast<uint16_t>(((b >> 48) & 0x3fff) | 0x8000);
  const uint64_t p5 = b & 0xffffffffffffULL;
  return absl::StrFormat("%08x-%04x-%04x-%04x-%012x", p1, p2, p3, p4, p5);
}

struct Client::Impl {
  ClientOptions options;
  std::shared_ptr<grpc::Channel> channel;
  std::unique_ptr<v1::Odufinder::Stub> stub;
  std::unique_ptr<grpc::health::v1::Health::Stub> health;
  std::vector<std::pair<std::string, std::string>> metadata;  // ChannelAccess::Over's

  void Prepare(grpc::ClientContext* ctx, double deadline_s) const {
    ctx->set_deadline(DeadlineIn(deadline_s > 0 ? deadline_s : options.deadline_s));
    Authorize(ctx);
  }
  void Authorize(grpc::ClientContext* ctx) const {
    if (!options.token.empty()) ctx->AddMetadata("authorization", "Bearer " + options.token);
    for (const auto& [key, value] : metadata) ctx->AddMetadata(key, value);
  }

  // One unary call without retry (the operator's calls: a person sees the error at once).
  template <typename Req, typename Resp>
  absl::Status Unary(grpc::Status (v1::Odufinder::Stub::*method)(grpc::ClientContext*, const Req&,
                                                                 Resp*),
                     const Req& req, Resp* resp, double deadline_s = 0) const {
    grpc::ClientContext ctx;
    Prepare(&ctx, deadline_s);
    return FromGrpc((stub.get()->*method)(&ctx, req, resp), options.address);
  }

  // Calls `rpc` until it returns something other than UNAVAILABLE or CANCELLED, the attempts
  // run out, or the next backoff would pass the deadline. These contexts are never cancelled
  // here, so a CANCELLED came from the server's side: gRPC gives it to a call that arrives
  // while a server shuts down, before any handler ran it (grpc/grpc#41785).
  template <typename Rpc>
  grpc::Status WithRetry(double deadline_s, Rpc rpc) const {
    const double budget_ms = (deadline_s > 0 ? deadline_s : options.deadline_s) * 1000;
    const double start = NowMs();
    double backoff = options.initial_backoff_s;
    thread_local std::mt19937 rng{std::random_device{}()};
    grpc::Status s;
    for (int attempt = 1;; ++attempt) {
      grpc::ClientContext ctx;
      const double left_ms = budget_ms - (NowMs() - start);
      ctx.set_deadline(DeadlineIn(std::max(0.001, left_ms / 1000)));
      Authorize(&ctx);
      s = rpc(&ctx);
      const bool down = s.error_code() == grpc::UNAVAILABLE || s.error_code() == grpc::CANCELLED;
      // An admission refusal (the server's slots are full) says when to come back.
      const std::optional<double> retry_after_ms = RetryAfterMs(s, ctx);
      if ((!down && !retry_after_ms) || attempt >= options.max_attempts) return s;
      double sleep_ms;
      if (retry_after_ms) {
        // Full jitter over [0, 2 x max(hint, backoff)]: robots refused together come back
        // spread out, not in lockstep.
        std::uniform_real_distribution<double> spread(0.0, 2.0);
        sleep_ms = std::max(*retry_after_ms, std::min(backoff, options.max_backoff_s) * 1000) *
                   spread(rng);
      } else {
        std::uniform_real_distribution<double> jitter(0.8, 1.2);
        sleep_ms = std::min(backoff, options.max_backoff_s) * 1000 * jitter(rng);
      }
      if (NowMs() - start + sleep_ms >= budget_ms) return s;
      std::this_thread::sleep_for(std::chrono::microseconds(static_cast<int64_t>(sleep_ms * 1000)));
      backoff *= 2;
    }
  }
};

Client::Client(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
Client::~Client() = default;
const ClientOptions& Client::options() const { return impl_->options; }

absl::StatusOr<std::unique_ptr<Client>> Client::Connect(const ClientOptions& options) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  grpc::ChannelArguments args;
  args.SetInt(GRPC_ARG_KEEPALIVE_TIME_MS, options.keepalive_time_ms);
  args.SetInt(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, options.keepalive_timeout_ms);
  args.SetInt(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  args.SetInt(GRPC_ARG_HTTP2_MAX_PINGS_WITHOUT_DATA, 0);
  // gRPC's own reconnect backoff (1 s growing x1.6 up to 120 s by default) makes every call
  // fail fast while it waits, so after a server restart our retries would keep failing long
  // after the server is back. Reconnect on our retry schedule instead. gRPC's "min reconnect
  // backoff" is its minimum connect timeout (doc/connection-backoff.md, MIN_CONNECT_TIMEOUT):
  // setting it to the short retry backoff abandoned handshakes on a loaded server.
  args.SetInt(GRPC_ARG_INITIAL_RECONNECT_BACKOFF_MS,
              static_cast<int>(options.initial_backoff_s * 1000));
  args.SetInt(GRPC_ARG_MIN_RECONNECT_BACKOFF_MS,
              static_cast<int>(options.connect_timeout_s * 1000));
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, static_cast<int>(options.max_backoff_s * 1000));
  args.SetMaxReceiveMessageSize(options.max_message_bytes);
  args.SetMaxSendMessageSize(options.max_message_bytes);
  // Retries are ours (with request ids); gRPC's transparent retries stay as they are.
  std::shared_ptr<grpc::ChannelCredentials> creds;
  if (options.tls_root_certs_pem.empty()) {
    creds = grpc::InsecureChannelCredentials();
  } else {
    grpc::SslCredentialsOptions ssl;
    ssl.pem_root_certs = options.tls_root_certs_pem;
    ssl.pem_cert_chain = options.tls_cert_chain_pem;
    ssl.pem_private_key = options.tls_private_key_pem;
    creds = grpc::SslCredentials(ssl);
    if (!options.tls_server_name.empty()) {
      args.SetSslTargetNameOverride(options.tls_server_name);
    }
  }
  // Several replicas (a list, or a DNS name with several records): calls spread over them,
  // and a replica that is down is skipped (its connection fails, the next pick is another).
  args.SetLoadBalancingPolicyName("round_robin");
  absl::StatusOr<std::string> target = internal::ChannelTarget(options.address);
  if (!target.ok()) return target.status();
  auto impl = std::make_unique<Impl>();
  impl->options = options;
  impl->channel = grpc::CreateCustomChannel(*target, creds, args);
  impl->stub = v1::Odufinder::NewStub(impl->channel);
  impl->health = grpc::health::v1::Health::NewStub(impl->channel);
  return std::unique_ptr<Client>(new Client(std::move(impl)));
}

std::unique_ptr<Client> internal::ChannelAccess::Over(
    std::shared_ptr<grpc::Channel> channel, const ClientOptions& options,
    std::vector<std::pair<std::string, std::string>> metadata) {
  auto impl = std::make_unique<Client::Impl>();
  impl->options = options;
  impl->metadata = std::move(metadata);
  impl->channel = std::move(channel);
  impl->stub = v1::Odufinder::NewStub(impl->channel);
  impl->health = grpc::health::v1::Health::NewStub(impl->channel);
  return std::unique_ptr<Client>(new Client(std::move(impl)));
}

absl::StatusOr<Recognition> Client::Recognize(std::string_view image,
                                              const RecognizeOptions& options) {
  v1::RecognizeRequest req;
  req.set_image(std::string(image));
  req.set_top_n(options.top_n);
  req.set_disable_clusters(!options.clusters);
  req.set_disable_verification(!options.verify);
  for (const std::string& l : options.scope) req.add_scope(l);
  req.set_robot_id(options.robot_id);
  if (options.min_confidence) req.set_min_confidence(*options.min_confidence);
  req.set_include_evidence(options.evidence);
  v1::RecognizeResponse resp;
  const double t0 = NowMs();
  grpc::Status s = impl_->WithRetry(options.deadline_s, [&](grpc::ClientContext* ctx) {
    resp.Clear();
    return impl_->stub->Recognize(ctx, req, &resp);
  });
  if (!s.ok()) return FromGrpc(s, impl_->options.address);
  Recognition out;
  for (const v1::Detection& d : resp.detections()) out.detections.push_back(FromProto(d));
  out.unknown = resp.unknown();
  out.model_version = resp.model_version();
  out.num_keypoints = resp.num_keypoints();
  out.num_clusters = resp.num_clusters();
  const v1::StageTimes& t = resp.times();
  out.times = {t.decode_ms(), t.features_ms(), t.quantize_ms(), t.cluster_ms(),
               t.query_ms(),  t.verify_ms(),   t.total_ms()};
  out.round_trip_ms = NowMs() - t0;
  if (resp.has_evidence()) {
    Evidence& e = out.evidence.emplace();
    e.keypoints.reserve(resp.evidence().keypoints_size());
    for (const v1::Keypoint& k : resp.evidence().keypoints()) {
      e.keypoints.push_back(Keypoint{k.x(), k.y(), k.size()});
    }
    for (const v1::Cluster& c : resp.evidence().clusters()) {
      e.clusters.emplace_back(c.keypoints().begin(), c.keypoints().end());
    }
    e.radius = resp.evidence().radius();
  }
  return out;
}

absl::StatusOr<std::vector<absl::StatusOr<Recognition>>> Client::RecognizeAll(
    const std::vector<std::string_view>& images, const RecognizeOptions& options,
    int max_in_flight) {
  if (max_in_flight < 1 || max_in_flight > kMaxRecognizeInFlight) {
    return absl::InvalidArgumentError(absl::StrCat("max_in_flight is ", max_in_flight,
                                                   ", must be in 1..", kMaxRecognizeInFlight));
  }
  std::vector<absl::StatusOr<Recognition>> out(images.size(), absl::UnknownError("not recognized"));
  struct {
    core::Mutex mu;
    absl::Status down ABSL_GUARDED_BY(mu);  // the first UNAVAILABLE / DEADLINE_EXCEEDED
  } link;
  core::ParallelFor(images.size(), max_in_flight, [&](size_t i, int) {
    {
      core::MutexLock lock(&link.mu);
      if (!link.down.ok()) {
        out[i] = absl::Status(link.down.code(), absl::StrCat("not sent, another image failed: ",
                                                             link.down.message()));
        return;
      }
    }
    out[i] = Recognize(images[i], options);
    const absl::StatusCode code = out[i].status().code();
    if (code == absl::StatusCode::kUnavailable || code == absl::StatusCode::kDeadlineExceeded) {
      core::MutexLock lock(&link.mu);
      if (link.down.ok()) link.down = out[i].status();
    }
  });
  return out;
}

absl::StatusOr<AddViewResult> Client::AddView(const std::string& label, std::string_view image,
                                              const AddViewOptions& options) {
  v1::AddViewRequest req;
  req.set_label(label);
  req.set_image(std::string(image));
  req.set_request_id(options.request_id.empty() ? NewRequestId() : options.request_id);
  req.set_mask(options.mask_png);
  req.set_source(options.source);
  req.set_robot_id(options.robot_id);
  v1::AddViewResponse resp;
  grpc::Status s = impl_->WithRetry(options.deadline_s, [&](grpc::ClientContext* ctx) {
    resp.Clear();
    return impl_->stub->AddView(ctx, req, &resp);
  });
  if (!s.ok()) return FromGrpc(s, impl_->options.address);
  return AddViewResult{resp.view_id(),       resp.object_id(),     resp.duplicate(),
                       resp.model_version(), resp.num_keypoints(), req.request_id()};
}

v1::RetrainRequest internal::RetrainRequestOf(const RetrainOptions& o) {
  v1::RetrainRequest req;
  if (o.branching) req.set_branching(*o.branching);
  if (o.levels) req.set_levels(*o.levels);
  if (o.seed) req.set_seed(*o.seed);
  if (o.max_iterations) req.set_max_iterations(*o.max_iterations);
  v1::FeatureOptions f;
  if (o.max_image_side) f.set_max_image_side(*o.max_image_side);
  if (o.min_image_side) f.set_min_image_side(*o.min_image_side);
  if (o.upsample_first_octave) f.set_upsample_first_octave(*o.upsample_first_octave);
  if (o.contrast_threshold) f.set_contrast_threshold(*o.contrast_threshold);
  if (o.edge_threshold) f.set_edge_threshold(*o.edge_threshold);
  if (o.max_keypoints) f.set_max_keypoints(*o.max_keypoints);
  if (o.root_sift) f.set_root_sift(*o.root_sift);
  if (o.extractor) f.set_extractor(*o.extractor);
  if (f.ByteSizeLong() > 0) *req.mutable_features() = f;  // no empty message on the wire
  v1::IndexOptions i;
  if (o.stop_word_fraction) i.set_stop_word_fraction(*o.stop_word_fraction);
  if (o.idf_refresh_fraction) i.set_idf_refresh_fraction(*o.idf_refresh_fraction);
  if (i.ByteSizeLong() > 0) *req.mutable_index() = i;
  if (o.max_training_descriptors) req.set_max_training_descriptors(*o.max_training_descriptors);
  return req;
}

absl::StatusOr<RetrainProgress> Client::StartRetrain(const RetrainOptions& options) {
  const v1::RetrainRequest req = internal::RetrainRequestOf(options);
  grpc::ClientContext ctx;
  impl_->Prepare(&ctx, options.deadline_s);
  std::unique_ptr<grpc::ClientReader<v1::RetrainProgress>> reader = impl_->stub->Retrain(&ctx, req);
  v1::RetrainProgress msg;
  if (reader->Read(&msg)) {
    ctx.TryCancel();
    reader->Finish();
    return RetrainProgress{msg.phase(), msg.done(), msg.total()};
  }
  grpc::Status s = reader->Finish();
  if (!s.ok()) return FromGrpc(s, impl_->options.address);
  return absl::InternalError("the retrain stream ended before its first message");
}

absl::StatusOr<ModelStats> Client::Retrain(
    const RetrainOptions& options, const std::function<void(const RetrainProgress&)>& progress) {
  const v1::RetrainRequest req = internal::RetrainRequestOf(options);
  grpc::ClientContext ctx;
  if (options.deadline_s > 0) ctx.set_deadline(DeadlineIn(options.deadline_s));
  impl_->Authorize(&ctx);
  std::unique_ptr<grpc::ClientReader<v1::RetrainProgress>> reader = impl_->stub->Retrain(&ctx, req);
  v1::RetrainProgress msg;
  std::optional<ModelStats> model;
  while (reader->Read(&msg)) {
    if (progress) progress({msg.phase(), msg.done(), msg.total()});
    if (msg.has_model()) model = FromProto(msg.model());
  }
  grpc::Status s = reader->Finish();
  if (!s.ok()) return FromGrpc(s, impl_->options.address);
  if (!model) return absl::InternalError("the retrain stream ended without the new model");
  return *model;
}

absl::StatusOr<bool> Client::CancelRetrain() {
  v1::CancelRetrainResponse resp;
  if (absl::Status s =
          impl_->Unary(&v1::Odufinder::Stub::CancelRetrain, v1::CancelRetrainRequest(), &resp);
      !s.ok()) {
    return s;
  }
  return resp.cancelled();
}

absl::StatusOr<std::vector<ObjectInfo>> Client::ListObjects() {
  v1::ListObjectsResponse resp;
  if (absl::Status s =
          impl_->Unary(&v1::Odufinder::Stub::ListObjects, v1::ListObjectsRequest(), &resp);
      !s.ok()) {
    return s;
  }
  std::vector<ObjectInfo> out;
  for (const v1::ObjectInfo& o : resp.objects()) out.push_back(FromProto(o));
  return out;
}

absl::StatusOr<std::pair<ObjectInfo, std::vector<ViewInfo>>> Client::GetObject(
    const std::string& label) {
  v1::GetObjectRequest req;
  req.set_label(label);
  v1::GetObjectResponse resp;
  if (absl::Status s = impl_->Unary(&v1::Odufinder::Stub::GetObject, req, &resp); !s.ok()) {
    return s;
  }
  std::pair<ObjectInfo, std::vector<ViewInfo>> out;
  out.first = FromProto(resp.object());
  for (const v1::ViewInfo& v : resp.views()) out.second.push_back(FromProto(v));
  return out;
}

absl::StatusOr<bool> Client::DeleteView(uint64_t view_id) {
  v1::DeleteViewRequest req;
  req.set_view_id(view_id);
  v1::DeleteViewResponse resp;
  if (absl::Status s = impl_->Unary(&v1::Odufinder::Stub::DeleteView, req, &resp); !s.ok()) {
    return s;
  }
  return resp.object_deleted();
}

absl::StatusOr<uint64_t> Client::DeleteObject(const std::string& label) {
  v1::DeleteObjectRequest req;
  req.set_label(label);
  v1::DeleteObjectResponse resp;
  if (absl::Status s = impl_->Unary(&v1::Odufinder::Stub::DeleteObject, req, &resp); !s.ok()) {
    return s;
  }
  return resp.views_deleted();
}

absl::StatusOr<ServerStats> Client::GetStats() {
  v1::GetStatsResponse resp;
  if (absl::Status s = impl_->Unary(&v1::Odufinder::Stub::GetStats, v1::GetStatsRequest(), &resp);
      !s.ok()) {
    return s;
  }
  ServerStats out;
  out.objects = resp.objects();
  out.views = resp.views();
  out.words = resp.words();
  out.model_version = resp.model_version();
  out.index_memory_bytes = resp.index_memory_bytes();
  out.uptime_seconds = resp.uptime_seconds();
  out.retrain_running = resp.retrain_running();
  out.retrain_progress = {resp.retrain_progress().phase(), resp.retrain_progress().done(),
                          resp.retrain_progress().total()};
  out.recognize_calls = resp.recognize_calls();
  out.add_view_calls = resp.add_view_calls();
  for (const auto& [name, calls] : resp.calls_by_identity()) out.calls_by_identity[name] = calls;
  for (const auto& [robot, calls] : resp.calls_by_robot()) out.calls_by_robot[robot] = calls;
  return out;
}

absl::StatusOr<uint64_t> Client::Backup(const std::string& name) {
  v1::BackupRequest req;
  req.set_name(name);
  v1::BackupResponse resp;
  if (absl::Status s = impl_->Unary(&v1::Odufinder::Stub::Backup, req, &resp, 3600); !s.ok()) {
    return s;
  }
  return resp.bytes();
}

absl::StatusOr<ViewImage> Client::GetViewImage(uint64_t view_id, int max_side) {
  v1::GetViewImageRequest req;
  req.set_view_id(view_id);
  req.set_max_side(max_side);
  v1::GetViewImageResponse resp;
  if (absl::Status s = impl_->Unary(&v1::Odufinder::Stub::GetViewImage, req, &resp); !s.ok()) {
    return s;
  }
  return ViewImage{std::move(*resp.mutable_jpeg()), resp.width(), resp.height(),
                   resp.stored_width(), resp.stored_height()};
}

absl::StatusOr<bool> Client::Health() {
  grpc::ClientContext ctx;
  impl_->Prepare(&ctx, 0);
  grpc::health::v1::HealthCheckRequest req;
  grpc::health::v1::HealthCheckResponse resp;
  grpc::Status s = impl_->health->Check(&ctx, req, &resp);
  if (!s.ok()) return FromGrpc(s, impl_->options.address);
  return resp.status() == grpc::health::v1::HealthCheckResponse::SERVING;
}

}  // namespace odu::client
