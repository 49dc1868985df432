// The gRPC service against the library it serves, side by side in one process
// (docs/BENCHMARKS.md, "Service"):
//   (a) Library::Recognize of one ~100 KB JPEG in-process (DecodeChecked + Recognize, what the
//       service's handler runs) vs (b) the same bytes through a real gRPC server on
//       127.0.0.1:0 (odu::server::Service + grpc::ServerBuilder in this process, a synchronous
//       stub), with (a') the in-process call handed to a core::ThreadPool(2) like the service's, so
//       that the thread hop and the worker thread are told apart from gRPC itself. Rotating
//       triples, differences within a triple, per-round medians, the median of the rounds. The
//       service reports its own time (times.total_ms), so "wall - stages" is each call's cost
//       outside decode + recognition, measured directly; and a Recognize the service refuses at
//       its first check (top_n 101) times the bare round trip with and without the image.
//   (c) throughput with 1 vs 2 client threads (gRPC, and in-process as the baseline), a fixed
//       number of calls per configuration, median of the rounds.
//   (e) a lone robot's frame of four 320x240 ROIs through odu::client::Client: one Recognize
//       after another vs Client::RecognizeAll with 2 in flight, with OpenCV's threads per call
//       (one per core) vs one thread per call (the server's default), frame time medians.
//   Sections (a), (c), (d) run with OpenCV's per-core default unless they say otherwise; the
//   server binary's default is one thread per call (--opencv-threads 1).
//   (d) Recognize latency p50 / p99 (in-process) alone, next to a thread that loops
//       ExtractFeatures on the images AddView gets (the CPU-sharing control), and next to a
//       thread that loops Library::AddView with new request ids (CPU sharing + the store write +
//       the writer lock): the "reader stall" is the AddView row beyond the control row. With 1
//       and with 2 Recognize threads: with 2, a writer queued behind one reader's locked stage
//       (query + verification) also holds up the other reader (core::FairSharedMutex lets a
//       waiting writer go before new readers). Interleaved blocks.
//
// The library: the 10 opencv-doc SampleCatalog images plus `--warps` warped copies of each as
// extra views, added through odu::library::Library in a temporary SQLite database, then one
// Retrain (shipped defaults: K=10, L=6, 1500 keypoints, 200 calibration queries).
//
// Usage: bench_server [--rounds=7] [--calls=30] [--throughput-rounds=5]
//                     [--throughput-calls=40] [--latency-calls=120] [--warps=2]
//                     [--query=graf1.png] [--jpeg-target-kb=100] [--dir=/tmp]
//                     [--frames=10] [--sections=acde]
//
// Length (~820 lines, over the ~700 guide): five measurements share one in-process server and
// library (Bench); one file keeps each next to the harness it shares.
#include <grpcpp/grpcpp.h>
#include <spdlog/sinks/basic_file_sink.h>
#include <spdlog/spdlog.h>
#include <stdlib.h>
#include <sys/resource.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <future>
#include <iterator>
#include <memory>
#include <opencv2/core/utility.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <string>
#include <string_view>
#include <system_error>
#include <thread>
#include <vector>

#include "bench_flags.h"
#include "bench_stats.h"
#include "input_check.h"
#include "odu/client/client.h"
#include "odu/core/mutex.h"
#include "odu/core/thread_pool.h"
#include "odu/library/library.h"
#include "odu/storage/sqlite_store.h"
#include "odufinder/v1/odufinder.grpc.pb.h"
#include "service.h"
#include "test_support.h"

namespace {

using odu::bench::Median;
using odu::bench::Percentile;

namespace v1 = odufinder::v1;
using odu::library::Library;

double NowMs() {
  return std::chrono::duration<double, std::milli>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

// Fatal, from any thread: flushed, then _Exit (std::exit is not safe while other threads run).
[[noreturn]] void Die(const std::string& what) {
  std::fprintf(stderr, "bench_server: %s\n", what.c_str());
  std::fflush(nullptr);
  std::_Exit(1);
}

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

std::string EncodeJpeg(const cv::Mat& image, int quality) {
  std::vector<uint8_t> buf;
  cv::imencode(".jpg", image, buf, {cv::IMWRITE_JPEG_QUALITY, quality});
  return std::string(buf.begin(), buf.end());
}

// The JPEG quality whose size is closest to `target` bytes (size grows with quality).
std::string JpegNear(const cv::Mat& image, size_t target, int* quality) {
  std::string best;
  for (int q = 5; q <= 100; ++q) {
    std::string b = EncodeJpeg(image, q);
    const auto dist = [target](const std::string& s) {
      return s.size() > target ? s.size() - target : target - s.size();
    };
    if (best.empty() || dist(b) < dist(best)) {
      best = std::move(b);
      *quality = q;
    }
  }
  return best;
}

// One in-process call: what the service handler does between parse and encode.
struct Call {
  double wall_ms = 0;
  double server_ms = 0;  // decode + Recognize stages (the service's times.total_ms)
  std::string label;
};

Call InProcess(const Library& lib, const std::string& jpeg) {
  const double t0 = NowMs();
  absl::StatusOr<cv::Mat> img = odu::server::DecodeChecked(jpeg, odu::server::ImageLimits{});
  if (!img.ok()) Die("decode: " + std::string(img.status().message()));
  const double t1 = NowMs();
  absl::StatusOr<odu::library::RecognizeResult> r =
      lib.Recognize(*img, odu::library::RecognizeParams{}, nullptr);
  const double t2 = NowMs();
  if (!r.ok()) Die("Recognize: " + std::string(r.status().message()));
  Call c;
  c.wall_ms = t2 - t0;
  c.server_ms = (t1 - t0) + r->recognition.times.total_ms;
  if (!r->recognition.objects.empty()) c.label = r->recognition.objects[0].label;
  return c;
}

// One gRPC Recognize with a 120 s deadline; *ms gets its round trip.
grpc::Status TimedRecognize(v1::Odufinder::Stub& stub, const v1::RecognizeRequest& req,
                            v1::RecognizeResponse* resp, double* ms) {
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(120));
  const double t0 = NowMs();
  grpc::Status s = stub.Recognize(&ctx, req, resp);
  *ms = NowMs() - t0;
  return s;
}

Call OverGrpc(v1::Odufinder::Stub& stub, const v1::RecognizeRequest& req) {
  v1::RecognizeResponse resp;
  Call c;
  grpc::Status s = TimedRecognize(stub, req, &resp, &c.wall_ms);
  if (!s.ok()) Die("gRPC Recognize: " + s.error_message());
  c.server_ms = resp.times().total_ms();
  if (resp.detections_size() > 0) c.label = resp.detections(0).label();
  return c;
}

// A Recognize the service refuses at its first check (top_n 101), after the full transport and
// the hop to its worker pool: the round trip without the recognition.
double Refused(v1::Odufinder::Stub& stub, const v1::RecognizeRequest& req) {
  v1::RecognizeResponse resp;
  double ms = 0;
  grpc::Status s = TimedRecognize(stub, req, &resp, &ms);
  if (s.error_code() != grpc::INVALID_ARGUMENT)
    Die("expected INVALID_ARGUMENT: " + s.error_message());
  return ms;
}

std::string Stem(const std::string& name) { return name.substr(0, name.find('.')); }

// The command line; the defaults are the figures of docs/BENCHMARKS.md.
struct Flags {
  int rounds = 7, calls = 30, tp_rounds = 5, tp_calls = 40, latency_calls = 120, warps = 2;
  int jpeg_target_kb = 100;
  std::string query_name = "graf1.png";
  std::string dir = std::filesystem::temp_directory_path().string();
  int frames = 10;
  std::string sections = "acde";

  bool Wanted(char section) const { return sections.find(section) != std::string::npos; }
};

// nullopt: go on; otherwise main's exit code (0 after --help, 2 after CLI11's message).
std::optional<int> ParseArgs(int argc, char** argv, Flags* f) {
  CLI::App app{"bench_server: gRPC service vs in-process library, throughput, reader stall"};
  const CLI::Validator positive = odu::bench::Positive();
  app.add_option("--rounds", f->rounds, "(a)/(b) rounds")->capture_default_str();
  app.add_option("--calls", f->calls, "calls of each of (a) and (b) per round")
      ->capture_default_str();
  app.add_option("--throughput-rounds", f->tp_rounds, "(c) and (e) rounds")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--throughput-calls", f->tp_calls,
                 "(c) calls per configuration and round (split "
                 "over the client threads)")
      ->capture_default_str();
  app.add_option("--latency-calls", f->latency_calls, "(d) Recognize calls per condition")
      ->capture_default_str();
  app.add_option("--warps", f->warps, "warped extra views per catalog image")
      ->capture_default_str();
  app.add_option("--query", f->query_name, "opencv-doc sample the query is warped from")
      ->capture_default_str();
  app.add_option("--jpeg-target-kb", f->jpeg_target_kb, "query JPEG size to aim at")
      ->capture_default_str();
  app.add_option("--dir", f->dir, "where the temporary database goes")->capture_default_str();
  app.add_option("--frames", f->frames, "(e) frames per configuration and round")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--sections", f->sections,
                 "which parts run: a = (a)/(b) overhead, c = throughput, d = reader stall, "
                 "e = a lone robot's frame of ROIs")
      ->check(CLI::Validator(
          [](std::string& value) -> std::string {
            if (!value.empty() && value.find_first_not_of("acde") == std::string::npos) return "";
            return "'" + value + "': letters from acde";
          },
          ""))
      ->capture_default_str();
  return odu::bench::ParseFlags(app, argc, argv);
}

// What the sections share: the library, the query, and the gRPC server in this process that
// serves the one to the other. Members go in reverse order: the stub and its channel before
// the server, the server before the service, the service before the library it borrows.
struct Bench {
  std::string samples;                       // the opencv-doc images
  odu::library::LibraryOptions lib_options;  // the server's defaults
  std::unique_ptr<Library> lib;
  std::string jpeg;  // the query
  std::shared_ptr<spdlog::logger> log;
  std::unique_ptr<odu::server::Service> service;
  std::unique_ptr<grpc::Server> server;
  int port = 0;
  std::shared_ptr<grpc::Channel> channel;
  std::unique_ptr<v1::Odufinder::Stub> stub;
  v1::RecognizeRequest req;  // the query's Recognize
};

// The library: every catalog image and `warps` warped copies of each, added as views to a new
// SQLite database at `db`, then one Retrain; prints what it holds.
std::unique_ptr<Library> BuildLibrary(const std::string& db, const std::string& samples,
                                      const odu::library::LibraryOptions& lib_options, int warps) {
  absl::StatusOr<std::unique_ptr<odu::storage::Store>> store = odu::storage::OpenSqliteStore(db);
  if (!store.ok()) Die(std::string(store.status().message()));
  absl::StatusOr<std::unique_ptr<Library>> opened =
      Library::Open(*std::move(store), lib_options, nullptr);
  if (!opened.ok()) Die(std::string(opened.status().message()));
  Library& lib = **opened;

  int added = 0;
  auto add = [&](const std::string& label, const std::string& request_id, const std::string& bytes,
                 const cv::Mat& image) {
    odu::library::AddViewParams p;
    p.label = label;
    p.request_id = request_id;
    p.source = "bench";
    p.image_bytes = bytes;
    p.image = image;
    absl::StatusOr<odu::library::AddViewResult> r = lib.AddView(p);
    if (!r.ok()) Die("AddView " + request_id + ": " + std::string(r.status().message()));
    ++added;
  };
  const double t_build = NowMs();
  for (const std::string& name : odu::testing::SampleCatalog()) {
    cv::Mat img = cv::imread(samples + "/" + name, cv::IMREAD_COLOR);
    if (img.empty()) Die("missing sample " + samples + "/" + name + " (install opencv-doc)");
    add(Stem(name), "catalog-" + name, ReadFile(samples + "/" + name), img);
    for (int k = 0; k < warps; ++k) {
      cv::Mat w = odu::testing::RandomWarp(img, 100 + k);
      add(Stem(name), "warp-" + std::to_string(k) + "-" + name, EncodeJpeg(w, 90), w);
    }
  }
  absl::StatusOr<std::shared_ptr<odu::library::RetrainJob>> job = lib.StartRetrain({});
  if (!job.ok()) Die(std::string(job.status().message()));
  odu::library::RetrainStatus st;
  while (!(st = (*job)->status()).finished) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  if (!st.status.ok()) Die("retrain: " + std::string(st.status.message()));
  std::printf(
      "library: %d views (%zu catalog images + %d warps each), %zu objects, model %lld, "
      "%llu words; built and trained in %.1f s\n",
      added, odu::testing::SampleCatalog().size(), warps, static_cast<size_t>(st.model.objects),
      static_cast<long long>(st.model.version), static_cast<unsigned long long>(st.model.words),
      (NowMs() - t_build) / 1000);
  return *std::move(opened);
}

// The query: a 640x480 warped catalog image, JPEG of about the target size.
std::string MakeQuery(const std::string& samples, const std::string& query_name,
                      int jpeg_target_kb) {
  cv::Mat query_img = cv::imread(samples + "/" + query_name, cv::IMREAD_COLOR);
  if (query_img.empty()) Die("missing sample " + query_name);
  query_img = odu::testing::RandomWarp(query_img, 1001);
  cv::resize(query_img, query_img, cv::Size(640, 480), 0, 0, cv::INTER_AREA);
  int quality = 0;
  std::string jpeg = JpegNear(query_img, static_cast<size_t>(jpeg_target_kb) * 1000, &quality);
  std::printf("query: %s warped (seed 1001), 640x480, JPEG quality %d, %zu bytes\n",
              query_name.c_str(), quality, jpeg.size());
  return jpeg;
}

// The server, in this process, serving bench.lib on 127.0.0.1:0, and a stub on a channel to it.
// An error: the service could not be created (the caller prints it).
absl::Status StartServer(Bench& bench) {
  // Logged as odufinder-server logs (one line per call, flushed), into /dev/null.
  bench.log = spdlog::basic_logger_mt("bench", "/dev/null");
  bench.log->set_pattern("%Y-%m-%d %H:%M:%S.%e %l %v");
  bench.log->flush_on(spdlog::level::info);
  odu::server::ServiceOptions svc_options;
  svc_options.workers = static_cast<int>(std::max(2u, std::thread::hardware_concurrency()));
  absl::StatusOr<std::unique_ptr<odu::server::Service>> service =
      odu::server::Service::Create(*bench.lib, svc_options, bench.log);
  if (!service.ok()) return service.status();
  bench.service = *std::move(service);
  grpc::ServerBuilder builder;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &bench.port);
  builder.SetMaxReceiveMessageSize(16 << 20);
  builder.SetMaxSendMessageSize(16 << 20);
  builder.RegisterService(bench.service.get());
  bench.server = builder.BuildAndStart();
  if (!bench.server || bench.port == 0) Die("cannot listen on 127.0.0.1:0");
  bench.channel = grpc::CreateChannel("127.0.0.1:" + std::to_string(bench.port),
                                      grpc::InsecureChannelCredentials());
  bench.stub = v1::Odufinder::NewStub(bench.channel);
  bench.req.set_image(bench.jpeg);
  bench.req.set_robot_id("bench");
  std::printf("server: 127.0.0.1:%d, %d workers; OpenCV threads %d; %u hardware threads\n",
              bench.port, svc_options.workers, cv::getNumThreads(),
              std::thread::hardware_concurrency());
  return absl::OkStatus();
}

// Warm-up, and the answers must agree.
void WarmUp(Bench& bench, const std::string& query_name) {
  const Call wa = InProcess(*bench.lib, bench.jpeg);
  const Call wb = OverGrpc(*bench.stub, bench.req);
  std::printf("answer: in-process \"%s\", gRPC \"%s\" (expected \"%s\")\n\n", wa.label.c_str(),
              wb.label.c_str(), Stem(query_name).c_str());
  if (wa.label != wb.label) Die("the two paths disagree");
}

// --- (a) vs (b) ----------------------------------------------------------------------------------

// (a') an in-process call handed to `pool` and waited for: the thread hop the service makes,
// without gRPC.
Call InPool(odu::core::ThreadPool& pool, const Library& lib, const std::string& jpeg) {
  std::promise<Call> done;
  std::future<Call> result = done.get_future();
  const double t0 = NowMs();
  pool.Submit([&] { done.set_value(InProcess(lib, jpeg)); });
  Call c = result.get();
  c.wall_ms = NowMs() - t0;
  return c;
}

// One round's medians: wall times of a, a', b; differences within a triple; wall - stages of
// each; the refused calls without and with the image.
struct OverheadRound {
  double a, h, b, ba, ha, bh, ga, gh, gb, refused_empty, refused_payload;
};

// One round: `calls` refused calls of each kind, then `calls` triples in rotating order.
OverheadRound RunOverheadRound(Bench& bench, odu::core::ThreadPool& hop_pool,
                               const v1::RecognizeRequest& refused_empty,
                               const v1::RecognizeRequest& refused_payload, int calls) {
  std::vector<double> a, h, b, ba, ha, bh, ga, gh, gb, x0, x1;
  for (int i = 0; i < calls; ++i) {
    x0.push_back(Refused(*bench.stub, refused_empty));
    x1.push_back(Refused(*bench.stub, refused_payload));
  }
  for (int i = 0; i < calls; ++i) {
    Call c[3];
    for (int j = 0; j < 3; ++j) {
      const int which = (i + j) % 3;
      c[which] = which == 0   ? InProcess(*bench.lib, bench.jpeg)
                 : which == 1 ? InPool(hop_pool, *bench.lib, bench.jpeg)
                              : OverGrpc(*bench.stub, bench.req);
    }
    a.push_back(c[0].wall_ms), h.push_back(c[1].wall_ms), b.push_back(c[2].wall_ms);
    ba.push_back(c[2].wall_ms - c[0].wall_ms);
    ha.push_back(c[1].wall_ms - c[0].wall_ms);
    bh.push_back(c[2].wall_ms - c[1].wall_ms);
    ga.push_back(c[0].wall_ms - c[0].server_ms);
    gh.push_back(c[1].wall_ms - c[1].server_ms);
    gb.push_back(c[2].wall_ms - c[2].server_ms);
  }
  return {Median(a),  Median(h),  Median(b),  Median(ba), Median(ha), Median(bh),
          Median(ga), Median(gh), Median(gb), Median(x0), Median(x1)};
}

// Calls go in triples: (a) in-process on this thread, (a') in-process handed to a
// core::ThreadPool(2) and waited for (the thread hop the service makes, without gRPC), (b)
// gRPC; the order rotates from triple to triple, and differences are taken within a triple, so
// that the machine's load drifting between calls cancels out.
void RunOverhead(Bench& bench, const Flags& flags) {
  absl::StatusOr<std::unique_ptr<odu::core::ThreadPool>> hop_pool =
      odu::core::ThreadPool::Create(2);
  if (!hop_pool.ok()) Die(std::string(hop_pool.status().message()));
  v1::RecognizeRequest refused_empty;
  refused_empty.set_top_n(101);
  v1::RecognizeRequest refused_payload = bench.req;
  refused_payload.set_top_n(101);
  std::printf(
      "(a) in-process vs (b) gRPC: %d rounds x %d calls of each, in rotating triples with (a') "
      "in-process through a 2-thread pool; per-round medians\n",
      flags.rounds, flags.calls);
  std::printf(
      "round |   a ms |  a' ms |   b ms | b - a ms | a' - a ms | b - a' ms | wall - stages: a, "
      "a', b ms | refused: no image, %zu B ms\n",
      bench.jpeg.size());
  std::vector<double> ma, mh, mb, dba, dha, dbh, oa, oh, ob, r0, r1;
  for (int r = 0; r < flags.rounds; ++r) {
    const OverheadRound o =
        RunOverheadRound(bench, **hop_pool, refused_empty, refused_payload, flags.calls);
    ma.push_back(o.a), mh.push_back(o.h), mb.push_back(o.b);
    dba.push_back(o.ba), dha.push_back(o.ha), dbh.push_back(o.bh);
    oa.push_back(o.ga), oh.push_back(o.gh), ob.push_back(o.gb);
    r0.push_back(o.refused_empty), r1.push_back(o.refused_payload);
    std::printf(
        "%5d | %6.1f | %6.1f | %6.1f | %8.3f | %9.3f | %9.3f | %7.3f, %6.3f, %6.3f   "
        "| %6.3f, %6.3f\n",
        r + 1, o.a, o.h, o.b, o.ba, o.ha, o.bh, o.ga, o.gh, o.gb, o.refused_empty,
        o.refused_payload);
  }
  std::printf(
      "median| %6.1f | %6.1f | %6.1f | %8.3f | %9.3f | %9.3f | %7.3f, %6.3f, %6.3f   "
      "| %6.3f, %6.3f\n",
      Median(ma), Median(mh), Median(mb), Median(dba), Median(dha), Median(dbh), Median(oa),
      Median(oh), Median(ob), Median(r0), Median(r1));
  std::printf(
      "(wall - stages: the call's wall time minus the decode and recognition stages the library "
      "timed; for b the stages are the service's times.total_ms)\n");
  std::printf(
      "=> gRPC - in-process (median of the per-round medians of b - a within a triple): %.3f ms "
      "(target <= 0.5 ms); of which the pool hop (a' - a) %.3f ms and gRPC proper (b - a') %.3f "
      "ms; outside the stages: b %.3f ms vs a %.3f ms; a refused call's round trip %.3f ms with "
      "the image\n\n",
      Median(dba), Median(dha), Median(dbh), Median(ob), Median(oa), Median(r1));
}

// --- (c) throughput ------------------------------------------------------------------------------

double CpuSeconds() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return static_cast<double>(u.ru_utime.tv_sec + u.ru_stime.tv_sec) +
         1e-6 * static_cast<double>(u.ru_utime.tv_usec + u.ru_stime.tv_usec);
}

// Runs `calls` calls split over `threads` threads; returns calls/s, and leaves in *cores the
// cores the process kept busy meanwhile (CPU time / wall time, getrusage).
double Throughput(Bench& bench, int calls, int threads, bool grpc_path, double* cores) {
  // Each client thread has its own stub on the shared channel, made by its first call.
  std::vector<std::unique_ptr<v1::Odufinder::Stub>> stubs(threads);
  const double cpu0 = CpuSeconds();
  const double t0 = NowMs();
  odu::core::ParallelFor(calls, threads, [&](size_t, int worker) {
    if (grpc_path) {
      std::unique_ptr<v1::Odufinder::Stub>& own = stubs[worker];
      if (own == nullptr) own = v1::Odufinder::NewStub(bench.channel);
      OverGrpc(*own, bench.req);
    } else {
      InProcess(*bench.lib, bench.jpeg);
    }
  });
  const double wall_s = (NowMs() - t0) / 1000;
  *cores = (CpuSeconds() - cpu0) / wall_s;
  return calls / wall_s;
}

// The "Parallel framework:" of OpenCV's build information, "?" when it does not say.
std::string OpenCvParallelFramework() {
  const std::string& info = cv::getBuildInformation();
  const size_t at = info.find("Parallel framework:");
  if (at == std::string::npos) return "?";
  const size_t from = info.find_first_not_of(' ', at + 19);
  return info.substr(from, info.find('\n', from) - from);
}

void RunThroughput(Bench& bench, const Flags& flags) {
  std::printf("(c) throughput: %d calls per configuration, %d rounds, order alternating\n",
              flags.tp_calls, flags.tp_rounds);
  double last_cores = 0;
  auto throughput = [&](int threads, bool grpc_path) {
    return Throughput(bench, flags.tp_calls, threads, grpc_path, &last_cores);
  };
  // With OpenCV's default threads one SIFT already runs on every core, so a second client can
  // only fill the gaps between parallel sections; with cv::setNumThreads(1) each call keeps to
  // one core and the second client shows what the server's concurrency itself gives.
  const int cv_threads = cv::getNumThreads();
  const std::string framework = OpenCvParallelFramework();
  std::printf(
      "OpenCV parallel framework \"%s\", %d threads by default\n"
      "round | OpenCV %d threads: gRPC 1 client /s, 2 clients /s, ratio | in-process 1, 2 /s, "
      "ratio | OpenCV 1 thread: gRPC 1, 2 /s, ratio\n",
      framework.c_str(), cv_threads, cv_threads);
  std::vector<double> g1, g2, gr, p1, p2, pr, s1, s2, sr;
  std::vector<double> cores1, cores2;  // busy cores, gRPC with OpenCV's default threads
  for (int r = 0; r < flags.tp_rounds; ++r) {
    double x1 = 0, x2 = 0, y1 = 0, y2 = 0, z1 = 0, z2 = 0;
    auto run = [&](int which) {
      switch (which) {
        case 0:
          x1 = throughput(1, true);
          cores1.push_back(last_cores);
          break;
        case 1:
          x2 = throughput(2, true);
          cores2.push_back(last_cores);
          break;
        case 2:
          y1 = throughput(1, false);
          break;
        case 3:
          y2 = throughput(2, false);
          break;
        case 4:
          cv::setNumThreads(1);
          z1 = throughput(1, true);
          cv::setNumThreads(cv_threads);
          break;
        case 5:
          cv::setNumThreads(1);
          z2 = throughput(2, true);
          cv::setNumThreads(cv_threads);
          break;
      }
    };
    for (int k = 0; k < 6; ++k) run(r % 2 == 0 ? k : 5 - k);
    g1.push_back(x1), g2.push_back(x2), gr.push_back(x2 / x1);
    p1.push_back(y1), p2.push_back(y2), pr.push_back(y2 / y1);
    s1.push_back(z1), s2.push_back(z2), sr.push_back(z2 / z1);
    std::printf("%5d | %30.2f, %10.2f, %5.2f | %15.2f, %5.2f, %5.2f | %20.2f, %5.2f, %5.2f\n",
                r + 1, x1, x2, x2 / x1, y1, y2, y2 / y1, z1, z2, z2 / z1);
  }
  std::printf("median| %30.2f, %10.2f, %5.2f | %15.2f, %5.2f, %5.2f | %20.2f, %5.2f, %5.2f\n",
              Median(g1), Median(g2), Median(gr), Median(p1), Median(p2), Median(pr), Median(s1),
              Median(s2), Median(sr));
  std::printf(
      "=> gRPC 2 clients / 1 client: %.2fx (target >= 1.7x) with OpenCV's %d threads "
      "(in-process: %.2fx); %.2fx with 1 OpenCV thread\n",
      Median(gr), cv_threads, Median(pr), Median(sr));
  // A second client can add at most what the first leaves idle: with n cores and one client
  // keeping c of them busy, 2 clients / 1 client <= n / c.
  const unsigned cores = std::max(1u, std::thread::hardware_concurrency());
  std::printf(
      "   busy cores (CPU time / wall time, median): 1 client %.2f, 2 clients %.2f of %u => "
      "ceiling for the ratio %u / %.2f = %.2fx\n\n",
      Median(cores1), Median(cores2), cores, cores, Median(cores1), cores / Median(cores1));
}

// --- (e) a lone robot's frame --------------------------------------------------------------------

// A frame's ROIs: four catalog objects, warped, cropped to 320x240 JPEGs.
std::vector<std::string> FrameRois(const std::string& samples) {
  std::vector<std::string> rois;
  for (size_t i = 0; i < 4; ++i) {
    const std::string& name = odu::testing::SampleCatalog()[i];
    cv::Mat img = cv::imread(samples + "/" + name, cv::IMREAD_COLOR);
    cv::Mat w = odu::testing::RandomWarp(img, 7000 + i);
    cv::resize(w, w, cv::Size(320, 240), 0, 0, cv::INTER_AREA);
    rois.push_back(EncodeJpeg(w, 90));
  }
  return rois;
}

// The median frame time in ms of `frames` frames of `views` through `robot`, with `cv_threads`
// OpenCV threads per call (`cv_default` again after): one Recognize after another, or
// RecognizeAll with 2 in flight.
double FrameMs(odu::client::Client& robot, const std::vector<std::string_view>& views, int frames,
               int cv_threads, int cv_default, bool all_at_once) {
  cv::setNumThreads(cv_threads);
  std::vector<double> ms;
  for (int f = 0; f < frames; ++f) {
    const double t0 = NowMs();
    if (all_at_once) {
      auto r = robot.RecognizeAll(views, {}, 2);
      if (!r.ok()) Die(std::string(r.status().message()));
      for (const auto& x : *r) {
        if (!x.ok()) Die(std::string(x.status().message()));
      }
    } else {
      for (std::string_view v : views) {
        absl::StatusOr<odu::client::Recognition> r = robot.Recognize(v);
        if (!r.ok()) Die(std::string(r.status().message()));
      }
    }
    ms.push_back(NowMs() - t0);
  }
  cv::setNumThreads(cv_default);
  return Median(ms);
}

// A frame's ROIs through the client library: one Recognize after another, or
// Client::RecognizeAll with 2 in flight; with OpenCV's threads per call (0 = one per core) or one
// thread per call (the server's default).
void RunFrames(Bench& bench, const Flags& flags) {
  const std::vector<std::string> rois = FrameRois(bench.samples);
  const std::vector<std::string_view> views(rois.begin(), rois.end());
  odu::client::ClientOptions co;
  co.address = "127.0.0.1:" + std::to_string(bench.port);
  co.deadline_s = 60;
  absl::StatusOr<std::unique_ptr<odu::client::Client>> robot = odu::client::Client::Connect(co);
  if (!robot.ok()) Die(std::string(robot.status().message()));
  const int cv_default = cv::getNumThreads();
  std::printf(
      "(e) a lone robot's frame of %zu ROIs (320x240 JPEGs), %d frames per configuration, %d "
      "rounds, order alternating; frame ms, median\n"
      "round | OpenCV %d threads: one by one, RecognizeAll(2) | 1 thread: one by one, "
      "RecognizeAll(2) | 1 thread all / %d threads one by one\n",
      rois.size(), flags.frames, flags.tp_rounds, cv_default, cv_default);
  std::vector<double> e[4], er;
  for (int r = 0; r < flags.tp_rounds; ++r) {
    double x[4] = {};
    for (int k = 0; k < 4; ++k) {
      const int which = r % 2 == 0 ? k : 3 - k;
      x[which] = FrameMs(**robot, views, flags.frames, which < 2 ? cv_default : 1, cv_default,
                         which % 2 == 1);
    }
    for (int k = 0; k < 4; ++k) e[k].push_back(x[k]);
    er.push_back(x[3] / x[0]);
    std::printf("%5d | %30.1f, %15.1f | %20.1f, %15.1f | %5.2f\n", r + 1, x[0], x[1], x[2], x[3],
                x[3] / x[0]);
  }
  std::printf("median| %30.1f, %15.1f | %20.1f, %15.1f | %5.2f\n", Median(e[0]), Median(e[1]),
              Median(e[2]), Median(e[3]), Median(er));
  std::printf(
      "=> a frame with the server's default (1 OpenCV thread) and RecognizeAll takes %.2fx the "
      "time of one-by-one calls on a server with %d OpenCV threads per call\n\n",
      Median(er), cv_default);
}

// --- (d) reader stall ----------------------------------------------------------------------------

// An image the background thread adds.
struct Pending {
  std::string label, bytes;
  cv::Mat image;
};

// Condition c: c / 3 + 1 Recognize threads, background c % 3.
enum Background { kNone, kExtract, kAddView };
constexpr int kConditions = 6;

// Recognize latencies and their time outside the stages, from every reader thread; and the
// background thread's operations, written by it alone and read after it joined.
struct StallResults {
  odu::core::Mutex mu;
  std::vector<double> lat[kConditions] ABSL_GUARDED_BY(mu);
  std::vector<double> gap[kConditions] ABSL_GUARDED_BY(mu);
  std::vector<double> bg_op_ms[kConditions];
  double bg_wall_ms[kConditions] = {};
};

// Warps of the catalog not used as views so far.
std::vector<Pending> StallImages(const std::string& samples) {
  std::vector<Pending> extra;
  for (const std::string& name : odu::testing::SampleCatalog()) {
    cv::Mat img = cv::imread(samples + "/" + name, cv::IMREAD_COLOR);
    cv::Mat w = odu::testing::RandomWarp(img, 5000 + extra.size());
    extra.push_back({Stem(name), EncodeJpeg(w, 90), w});
  }
  return extra;
}

// The background load: ExtractFeatures or AddView (new request ids from *request_seq) over
// `extra`, round and round until `stop`; each operation's time goes to *op_ms.
void BackgroundLoop(Library& lib, const std::vector<Pending>& extra,
                    const odu::core::FeatureOptions& features, int background,
                    const std::atomic<bool>& stop, uint64_t* request_seq,
                    std::vector<double>* op_ms) {
  size_t i = 0;
  while (!stop) {
    const Pending& p = extra[i++ % extra.size()];
    const double t0 = NowMs();
    if (background == kExtract) {
      absl::StatusOr<odu::core::Features> f = odu::core::ExtractFeatures(p.image, features);
      if (!f.ok()) Die("ExtractFeatures failed");
    } else {
      odu::library::AddViewParams ap;
      ap.label = p.label;
      ap.request_id = "stall-" + std::to_string((*request_seq)++);
      ap.source = "bench";
      ap.image_bytes = p.bytes;
      ap.image = p.image;
      absl::StatusOr<odu::library::AddViewResult> r = lib.AddView(ap);
      if (!r.ok()) Die("AddView: " + std::string(r.status().message()));
    }
    op_ms->push_back(NowMs() - t0);
  }
}

// One block of condition `cond`: `per_block` Recognize calls on the condition's reader threads,
// beside its background load.
void RunStallBlock(Bench& bench, int cond, int per_block, const std::vector<Pending>& extra,
                   const odu::core::FeatureOptions& features, uint64_t* request_seq,
                   StallResults& results) {
  const int readers = cond / 3 + 1;
  const int background = cond % 3;
  // The background load: one thread looping until the readers are done (not a loop over
  // indices, so no ParallelFor).
  std::atomic<bool> stop{false};
  std::thread bg;
  const double t_bg0 = NowMs();
  if (background != kNone) {
    bg = std::thread([&, background] {
      BackgroundLoop(*bench.lib, extra, features, background, stop, request_seq,
                     &results.bg_op_ms[cond]);
    });
  }
  odu::core::ParallelFor(per_block, readers, [&](size_t, int) {
    const Call c = InProcess(*bench.lib, bench.jpeg);
    odu::core::MutexLock lock(&results.mu);
    results.lat[cond].push_back(c.wall_ms);
    results.gap[cond].push_back(c.wall_ms - c.server_ms);
  });
  stop = true;
  if (bg.joinable()) bg.join();
  results.bg_wall_ms[cond] += NowMs() - t_bg0;
}

// The table of (d), once the readers are done.
void PrintStall(StallResults& results) {
  const char* bg_names[] = {"alone", "beside ExtractFeatures loop", "beside AddView loop"};
  std::printf(
      "readers | condition                     | calls |  p50 ms |  p99 ms |  max ms | "
      "outside stages p50 / p99 / max ms | background ops/s, median op ms\n");
  // The readers are done; the lock is for the analysis, which cannot see that.
  odu::core::MutexLock lock(&results.mu);
  for (int c = 0; c < kConditions; ++c) {
    const std::vector<double>& lat = results.lat[c];
    const std::vector<double>& gap = results.gap[c];
    std::printf("%7d | %-29s | %5zu | %7.2f | %7.2f | %7.2f | %7.3f / %7.3f / %7.3f | ", c / 3 + 1,
                bg_names[c % 3], lat.size(), Percentile(lat, 0.5), Percentile(lat, 0.99),
                Percentile(lat, 1.0), Percentile(gap, 0.5), Percentile(gap, 0.99),
                Percentile(gap, 1.0));
    if (c % 3 == kNone) {
      std::printf("-\n");
    } else {
      std::printf("%.2f, %.1f\n", results.bg_op_ms[c].size() / (results.bg_wall_ms[c] / 1000),
                  Median(results.bg_op_ms[c]));
    }
  }
  std::printf(
      "(\"outside stages\" = wall - decode - the recognition's stage times: the wait for the "
      "snapshot's reader lock, plus the scope and object-id lookups)\n");
}

void RunStall(Bench& bench, const Flags& flags) {
  // Images the background thread adds: warps of the catalog not used as views so far.
  const std::vector<Pending> extra = StallImages(bench.samples);
  const odu::core::FeatureOptions features = bench.lib_options.model.features;
  StallResults results;
  const int blocks = 5;
  const int per_block = std::max(1, flags.latency_calls / blocks);
  uint64_t request_seq = 0;
  std::printf(
      "(d) Recognize latency (in-process), %d blocks x %d calls per condition, interleaved "
      "(order reversed every other block)\n",
      blocks, per_block);
  for (int b = 0; b < blocks; ++b) {
    for (int k = 0; k < kConditions; ++k) {
      const int cond = (b % 2 == 0) ? k : kConditions - 1 - k;
      RunStallBlock(bench, cond, per_block, extra, features, &request_seq, results);
    }
  }
  PrintStall(results);
  std::printf("library after (d): %llu views\n",
              static_cast<unsigned long long>(bench.lib->Stats().views));
}

}  // namespace

int Main(int argc, char** argv) {
  std::setvbuf(stdout, nullptr, _IOLBF, 0);  // progress shows when the output is a file
  Flags flags;
  if (const std::optional<int> exit_code = ParseArgs(argc, argv, &flags)) return *exit_code;

  std::string tmpl = flags.dir + "/bench_server.XXXXXX";
  if (mkdtemp(tmpl.data()) == nullptr) Die("cannot create a directory in " + flags.dir);
  const std::string work = tmpl;

  Bench bench;
  bench.samples = odu::testing::OpenCvSamplesDir();
  bench.lib = BuildLibrary(work + "/library.db", bench.samples, bench.lib_options, flags.warps);
  bench.jpeg = MakeQuery(bench.samples, flags.query_name, flags.jpeg_target_kb);
  if (const absl::Status s = StartServer(bench); !s.ok()) {
    std::fprintf(stderr, "%s\n", std::string(s.message()).c_str());
    return 1;
  }
  WarmUp(bench, flags.query_name);

  // (d) goes last: its AddView loop grows the library that the other sections query.
  if (flags.Wanted('a')) RunOverhead(bench, flags);
  if (flags.Wanted('c')) RunThroughput(bench, flags);
  if (flags.Wanted('e')) RunFrames(bench, flags);
  if (flags.Wanted('d')) RunStall(bench, flags);

  bench.server->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(5));
  bench.server->Wait();
  std::error_code ec;
  std::filesystem::remove_all(work, ec);
  return 0;
}

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_server", [&] { return Main(argc, argv); });
}
