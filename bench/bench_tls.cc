// What TLS and the token check cost a call (docs/BENCHMARKS.md, "TLS and tokens"; issue 12):
// two odu::server::Service instances over one empty library, in this process, one served in
// plaintext without --auth-tokens (the baseline), one over TLS with a tokens file, each on its
// own 127.0.0.1:0 port. Certificates are made by scripts/make-certs.sh in a temporary folder.
//   (a) per-call latency on a kept connection (the robot's case): GetStats (a tiny answer) and a
//       Recognize of a ~100 KB JPEG that the service refuses at its first check (top_n 101),
//       so that the bytes cross the wire and the token is checked but no image work runs.
//       Blocks of `calls` calls alternate plaintext / TLS; each round's median per call, the
//       difference and ratio of the round medians, the median over the rounds.
//   (b) the handshake: a new channel (its own connection) and its first GetStats, plaintext vs
//       TLS, alternating, median over `handshakes` of each.
//
// Usage: bench_tls [--rounds=7] [--calls=200] [--handshakes=40] [--jpeg-kb=100] [--dir=/tmp]
#include <grpcpp/grpcpp.h>
#include <spdlog/sinks/basic_file_sink.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iterator>
#include <memory>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <thread>
#include <vector>

#include "auth.h"
#include "bench_flags.h"
#include "bench_stats.h"
#include "odu/library/library.h"
#include "odu/storage/sqlite_store.h"
#include "odufinder/v1/odufinder.grpc.pb.h"
#include "service.h"
#include "test_support.h"
#include "tls.h"

namespace {

namespace v1 = odufinder::v1;
using odu::bench::Median;

struct Flags {
  int rounds = 7;
  int calls = 200;
  int handshakes = 40;
  int jpeg_kb = 100;
  std::string dir = "/tmp";
};

double NowMs() {
  return std::chrono::duration<double, std::milli>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

[[noreturn]] void Die(const std::string& what) {
  std::fprintf(stderr, "bench_tls: %s\n", what.c_str());
  std::fflush(nullptr);
  std::_Exit(1);
}

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

// A service on its own port: plaintext (tokens == nullptr) or TLS with the tokens file.
struct Endpoint {
  std::unique_ptr<odu::server::Service> service;
  std::unique_ptr<grpc::Server> server;
  int port = 0;
};

Endpoint Serve(odu::library::Library& lib, std::shared_ptr<grpc::ServerCredentials> creds,
               std::shared_ptr<odu::server::TokenFile> tokens,
               std::shared_ptr<spdlog::logger> log) {
  odu::server::ServiceOptions o;
  o.tokens = std::move(tokens);
  absl::StatusOr<std::unique_ptr<odu::server::Service>> svc =
      odu::server::Service::Create(lib, o, std::move(log));
  if (!svc.ok()) Die(std::string(svc.status().message()));
  Endpoint e;
  e.service = *std::move(svc);
  grpc::ServerBuilder b;
  b.AddListeningPort("127.0.0.1:0", std::move(creds), &e.port);
  b.SetMaxReceiveMessageSize(16 << 20);
  b.RegisterService(e.service.get());
  e.server = b.BuildAndStart();
  if (!e.server || e.port == 0) Die("cannot listen");
  return e;
}

std::shared_ptr<grpc::Channel> Channel(int port,
                                       const std::shared_ptr<grpc::ChannelCredentials>& c) {
  grpc::ChannelArguments args;
  args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);  // its own connection
  args.SetMaxSendMessageSize(16 << 20);
  return grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port), c, args);
}

struct Client {
  std::unique_ptr<v1::Odufinder::Stub> stub;
  std::string token;  // "" = none
  void Prepare(grpc::ClientContext* ctx) const {
    ctx->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
    if (!token.empty()) ctx->AddMetadata("authorization", "Bearer " + token);
  }
  double Stats() const {
    grpc::ClientContext ctx;
    Prepare(&ctx);
    v1::GetStatsResponse resp;
    const double t0 = NowMs();
    const grpc::Status s = stub->GetStats(&ctx, {}, &resp);
    const double ms = NowMs() - t0;
    if (!s.ok()) Die("GetStats: " + s.error_message());
    return ms;
  }
  double RefusedRecognize(const v1::RecognizeRequest& req) const {
    grpc::ClientContext ctx;
    Prepare(&ctx);
    v1::RecognizeResponse resp;
    const double t0 = NowMs();
    const grpc::Status s = stub->Recognize(&ctx, req, &resp);
    const double ms = NowMs() - t0;
    if (s.error_code() != grpc::INVALID_ARGUMENT) Die("Recognize: " + s.error_message());
    return ms;
  }
};

// Per-round medians of `plain` and `tls` calls, alternating blocks; prints the rows.
void Compare(const char* what, int rounds, int calls, const std::function<double()>& plain,
             const std::function<double()>& tls) {
  std::vector<double> p_med, t_med, diff, ratio;
  for (int i = 0; i < calls / 4; ++i) {  // warm-up
    plain();
    tls();
  }
  for (int r = 0; r < rounds; ++r) {
    std::vector<double> p, t;
    for (int half = 0; half < 2; ++half) {  // plaintext first, then TLS first
      for (int k = 0; k < 2; ++k) {
        const bool tls_now = (k == 1) != (half == 1);
        for (int i = 0; i < calls / 2; ++i) (tls_now ? t : p).push_back(tls_now ? tls() : plain());
      }
    }
    p_med.push_back(Median(p));
    t_med.push_back(Median(t));
    diff.push_back(t_med.back() - p_med.back());
    ratio.push_back(t_med.back() / p_med.back());
  }
  std::printf("%-32s plaintext %.3f ms  TLS+token %.3f ms  difference %+.3f ms  ratio %.2f\n", what,
              Median(p_med), Median(t_med), Median(diff), Median(ratio));
}

int Main(int argc, char** argv) {
  Flags f;
  CLI::App app{"bench_tls: the cost of TLS and the token check per call, and of a handshake"};
  app.add_option("--rounds", f.rounds)->capture_default_str();
  app.add_option("--calls", f.calls, "calls of each kind per round")->capture_default_str();
  app.add_option("--handshakes", f.handshakes, "new connections of each kind")
      ->capture_default_str();
  app.add_option("--jpeg-kb", f.jpeg_kb, "size of the refused Recognize's image")
      ->capture_default_str();
  app.add_option("--dir", f.dir, "temporary folder")->capture_default_str();
  if (std::optional<int> exit = odu::bench::ParseFlags(app, argc, argv)) return *exit;

  const std::string dir = f.dir + "/bench_tls_" + std::to_string(getpid());
  std::filesystem::create_directories(dir);
  const std::string certs = dir + "/certs";
  if (std::system(
          ("bash " ODU_SOURCE_DIR "/scripts/make-certs.sh " + certs + " > /dev/null").c_str()) !=
      0) {
    Die("scripts/make-certs.sh failed");
  }
  absl::StatusOr<std::string> token = odu::server::NewToken();
  if (!token.ok()) Die("token");
  std::ofstream(dir + "/tokens.tsv")
      << odu::server::TokenFileLine("bench", odu::server::Role::kReader, *token) << "\n";
  absl::StatusOr<std::unique_ptr<odu::server::TokenFile>> tokens =
      odu::server::TokenFile::Open(dir + "/tokens.tsv");
  if (!tokens.ok()) Die(std::string(tokens.status().message()));

  absl::StatusOr<std::unique_ptr<odu::storage::Store>> store =
      odu::storage::OpenSqliteStore(dir + "/library.db");
  if (!store.ok()) Die(std::string(store.status().message()));
  absl::StatusOr<std::unique_ptr<odu::library::Library>> lib =
      odu::library::Library::Open(*std::move(store), {}, nullptr);
  if (!lib.ok()) Die(std::string(lib.status().message()));
  auto log = spdlog::basic_logger_mt("bench", "/dev/null");  // the call lines, as the server's

  Endpoint plain = Serve(**lib, grpc::InsecureServerCredentials(), nullptr, log);
  // The credentials odufinder-server builds for --tls-cert/--tls-key (tls.h).
  Endpoint tls = Serve(
      **lib, odu::server::TlsServerCredentials(certs + "/server.pem", certs + "/server.key", "", 1),
      std::move(*tokens), log);
  grpc::SslCredentialsOptions sco;
  sco.pem_root_certs = ReadFile(certs + "/ca.pem");
  const auto tls_creds = grpc::SslCredentials(sco);
  Client pc{v1::Odufinder::NewStub(Channel(plain.port, grpc::InsecureChannelCredentials())), ""};
  Client tc{v1::Odufinder::NewStub(Channel(tls.port, tls_creds)), *token};

  cv::Mat img = odu::testing::LoadSample("baboon.jpg");
  cv::resize(img, img, cv::Size(640, 480));
  std::vector<uint8_t> jpeg;
  for (int q = 100; q >= 10; q -= 5) {
    cv::imencode(".jpg", img, jpeg, {cv::IMWRITE_JPEG_QUALITY, q});
    if (jpeg.size() <= static_cast<size_t>(f.jpeg_kb) * 1000) break;
  }
  v1::RecognizeRequest refused;
  refused.set_image(std::string(jpeg.begin(), jpeg.end()));
  refused.set_top_n(101);

  std::printf(
      "bench_tls: %d rounds x %d calls of each kind, kept connections, %u hardware "
      "threads\n",
      f.rounds, f.calls, std::thread::hardware_concurrency());
  Compare(
      "(a) GetStats", f.rounds, f.calls, [&] { return pc.Stats(); }, [&] { return tc.Stats(); });
  Compare(("(a) Recognize, " + std::to_string(jpeg.size() / 1000) + " KB, refused").c_str(),
          f.rounds, f.calls, [&] { return pc.RefusedRecognize(refused); },
          [&] { return tc.RefusedRecognize(refused); });

  std::vector<double> hp, ht;
  for (int i = 0; i < f.handshakes; ++i) {
    for (int k = 0; k < 2; ++k) {
      const bool use_tls = (k == 1) != (i % 2 == 1);
      const double t0 = NowMs();
      Client c{
          v1::Odufinder::NewStub(Channel(use_tls ? tls.port : plain.port,
                                         use_tls ? tls_creds : grpc::InsecureChannelCredentials())),
          use_tls ? *token : ""};
      c.Stats();
      (use_tls ? ht : hp).push_back(NowMs() - t0);
    }
  }
  std::printf("%-32s plaintext %.3f ms  TLS+token %.3f ms  difference %+.3f ms  ratio %.2f\n",
              "(b) new connection + 1st call", Median(hp), Median(ht), Median(ht) - Median(hp),
              Median(ht) / Median(hp));
  plain.server->Shutdown();
  tls.server->Shutdown();
  std::filesystem::remove_all(dir);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_tls", [&] { return Main(argc, argv); });
}
