// Integration tests of the gRPC service: the real odufinder-server binary as a child process
// (server_harness.h), driven through the generated stubs, as a robot or an operator would.
//
// Most tests start from a copy of one trained library (the 10 SampleCatalog images, fast tree
// settings), built once per test process; each test gets its own server and database, so the
// tests are independent and may run in any order or in parallel.
#include <arpa/inet.h>
#include <fcntl.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <sqlite3.h>
#include <sys/file.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iostream>
#include <latch>
#include <map>
#include <mutex>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <regex>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "google/protobuf/descriptor.pb.h"
#include "grpc/reflection/v1alpha/reflection.grpc.pb.h"
#include "nlohmann/json.hpp"
#include "odu/client/client.h"
#include "server_harness.h"
#include "test_support.h"

namespace odu::testing {
namespace {

namespace v1 = odufinder::v1;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

constexpr std::chrono::milliseconds kCallTimeout = 60s;

double SecondsSince(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

bool Contains(const std::string& text, const std::string& part) {
  return text.find(part) != std::string::npos;
}

// Runs `fn(i)` for i in [0, n) on `threads` threads.
void ParallelFor(int n, int threads, const std::function<void(int)>& fn) {
  std::atomic<int> next{0};
  std::vector<std::thread> pool;
  for (int t = 0; t < threads; ++t) {
    pool.emplace_back([&] {
      for (int i; (i = next++) < n;) fn(i);
    });
  }
  for (std::thread& t : pool) t.join();
}

std::string Stem(const std::string& name) { return name.substr(0, name.find('.')); }

std::string EncodeJpeg(const cv::Mat& image, int quality = 95) {
  std::vector<uint8_t> buf;
  EXPECT_TRUE(cv::imencode(".jpg", image, buf, {cv::IMWRITE_JPEG_QUALITY, quality}));
  return std::string(buf.begin(), buf.end());
}

std::string EncodePng(const cv::Mat& image) {
  std::vector<uint8_t> buf;
  EXPECT_TRUE(cv::imencode(".png", image, buf));
  return std::string(buf.begin(), buf.end());
}

std::string ReadBytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

// An image the server gets: its label, the view (JPEG q95) and a warped copy to recognize.
struct Sample {
  std::string label;
  cv::Mat image;
  std::string jpeg;
  std::string query;
};

Sample MakeSample(const std::string& name, uint64_t warp_seed) {
  Sample s;
  s.label = Stem(name);
  s.image = LoadSample(name);
  if (s.image.empty()) return s;
  s.jpeg = EncodeJpeg(s.image, 95);
  s.query = EncodeJpeg(RandomWarp(s.image, warp_seed), 90);
  return s;
}

const std::vector<Sample>& Catalog() {
  static const std::vector<Sample> catalog = [] {
    std::vector<Sample> out;
    for (size_t i = 0; i < SampleCatalog().size(); ++i) {
      out.push_back(MakeSample(SampleCatalog()[i], 1000 + i));
    }
    return out;
  }();
  return catalog;
}

// opencv-doc images that are not in the catalog (and not views of a catalog object).
const std::vector<std::string>& ExtraSamples() {
  static const std::vector<std::string> names = {"aero1.jpg", "board.jpg", "squirrel_cls.jpg",
                                                 "stuff.jpg"};
  return names;
}

// --- calls -----------------------------------------------------------------------------------

grpc::Status AddView(v1::Odufinder::Stub& stub, const std::string& label, const std::string& image,
                     const std::string& request_id, v1::AddViewResponse* resp,
                     const std::string& mask = {}) {
  v1::AddViewRequest req;
  req.set_label(label);
  req.set_image(image);
  req.set_request_id(request_id);
  req.set_source("test");
  if (!mask.empty()) req.set_mask(mask);
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  return stub.AddView(ctx.get(), req, resp);
}

grpc::Status Recognize(v1::Odufinder::Stub& stub, const v1::RecognizeRequest& req,
                       v1::RecognizeResponse* resp,
                       std::chrono::milliseconds timeout = kCallTimeout) {
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(timeout);
  return stub.Recognize(ctx.get(), req, resp);
}

grpc::Status Recognize(v1::Odufinder::Stub& stub, const std::string& image,
                       v1::RecognizeResponse* resp) {
  v1::RecognizeRequest req;
  req.set_image(image);
  return Recognize(stub, req, resp);
}

std::string FirstLabel(const v1::RecognizeResponse& r) {
  return r.detections_size() > 0 ? r.detections(0).label() : "";
}

v1::GetStatsResponse GetStats(v1::Odufinder::Stub& stub) {
  v1::GetStatsResponse resp;
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  grpc::Status s = stub.GetStats(ctx.get(), v1::GetStatsRequest(), &resp);
  EXPECT_TRUE(s.ok()) << "GetStats: " << s.error_code() << " " << s.error_message();
  return resp;
}

grpc::health::v1::HealthCheckResponse::ServingStatus Health(ServerProcess& server,
                                                            const std::string& service = "") {
  grpc::health::v1::HealthCheckResponse resp;
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(5s);
  grpc::health::v1::HealthCheckRequest req;
  req.set_service(service);
  grpc::Status s = server.health().Check(ctx.get(), req, &resp);
  if (!s.ok()) return grpc::health::v1::HealthCheckResponse::UNKNOWN;
  return resp.status();
}

struct RetrainRun {
  grpc::Status status;
  std::vector<v1::RetrainProgress> progress;
  double seconds = 0;
  const v1::ModelStats& model() const { return progress.back().model(); }
};

RetrainRun Retrain(v1::Odufinder::Stub& stub, const v1::RetrainRequest& req = {},
                   std::chrono::milliseconds timeout = 600s) {
  RetrainRun run;
  const Clock::time_point t0 = Clock::now();
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(timeout);
  std::unique_ptr<grpc::ClientReader<v1::RetrainProgress>> reader = stub.Retrain(ctx.get(), req);
  v1::RetrainProgress p;
  while (reader->Read(&p)) run.progress.push_back(p);
  run.status = reader->Finish();
  run.seconds = SecondsSince(t0);
  return run;
}

// The phases of a progress stream, one entry per run of equal phases, e.g.
// " features 0/10 tree x3 (last 18792/18792)".
std::string Describe(const std::vector<v1::RetrainProgress>& progress) {
  std::string out;
  for (size_t i = 0; i < progress.size();) {
    size_t j = i;
    while (j + 1 < progress.size() && progress[j + 1].phase() == progress[i].phase()) ++j;
    out += " " + progress[i].phase();
    if (j > i) out += " x" + std::to_string(j - i + 1) + " (last";
    out += " " + std::to_string(progress[j].done()) + "/" + std::to_string(progress[j].total());
    if (j > i) out += ")";
    i = j + 1;
  }
  return out;
}

// Phases in the order a retrain goes through them ("tree-sample" precedes "tree"); progress
// is coalesced, so any of them may be skipped.
::testing::AssertionResult ValidProgress(const std::vector<v1::RetrainProgress>& progress,
                                         bool finished_ok) {
  static const std::vector<std::string> kPhases = {"features",    "tree-sample", "tree", "index",
                                                   "calibration", "swap",        "done"};
  size_t last = 0;
  for (size_t i = 0; i < progress.size(); ++i) {
    const v1::RetrainProgress& p = progress[i];
    auto it = std::find(kPhases.begin(), kPhases.end(), p.phase());
    if (it == kPhases.end()) {
      return ::testing::AssertionFailure()
             << "unknown phase \"" << p.phase() << "\" in" << Describe(progress);
    }
    const size_t phase = static_cast<size_t>(it - kPhases.begin());
    if (phase < last) {
      return ::testing::AssertionFailure()
             << "phase " << p.phase() << " after " << kPhases[last] << ":" << Describe(progress);
    }
    if (i > 0 && p.phase() == progress[i - 1].phase() && p.total() == progress[i - 1].total() &&
        p.done() < progress[i - 1].done()) {
      return ::testing::AssertionFailure() << "progress went backwards:" << Describe(progress);
    }
    last = phase;
    if (p.done() > p.total()) {
      return ::testing::AssertionFailure() << "done > total:" << Describe(progress);
    }
    if (p.has_model() != (p.phase() == "done")) {
      return ::testing::AssertionFailure() << "model stats on message " << i << " (phase "
                                           << p.phase() << "):" << Describe(progress);
    }
    if (p.phase() == "done" && i + 1 != progress.size()) {
      return ::testing::AssertionFailure() << "messages after done:" << Describe(progress);
    }
  }
  if (!finished_ok) return ::testing::AssertionSuccess();
  if (progress.empty() || progress.back().phase() != "done") {
    return ::testing::AssertionFailure()
           << "the stream does not end with done:" << Describe(progress);
  }
  const v1::ModelStats& m = progress.back().model();
  if (m.version() < 1 || m.words() == 0 || m.views() == 0 || m.objects() == 0 ||
      m.sha256().size() != 64 || m.training_descriptors() == 0) {
    return ::testing::AssertionFailure() << "implausible model: " << m.ShortDebugString();
  }
  return ::testing::AssertionSuccess();
}

// Adds the catalog views (labels = file stems, request ids "catalog-<stem>").
::testing::AssertionResult AddCatalog(v1::Odufinder::Stub& stub,
                                      std::vector<v1::AddViewResponse>* responses = nullptr) {
  for (const Sample& s : Catalog()) {
    if (s.jpeg.empty()) return ::testing::AssertionFailure() << "missing sample " << s.label;
    v1::AddViewResponse resp;
    grpc::Status st = AddView(stub, s.label, s.jpeg, "catalog-" + s.label, &resp);
    if (!st.ok()) {
      return ::testing::AssertionFailure()
             << "AddView " << s.label << ": " << st.error_code() << " " << st.error_message();
    }
    if (responses != nullptr) responses->push_back(resp);
  }
  return ::testing::AssertionSuccess();
}

// Of the catalog's warped copies, how many are recognized with the right first label.
int CountRecognized(v1::Odufinder::Stub& stub, int64_t* version = nullptr) {
  int right = 0;
  for (const Sample& s : Catalog()) {
    v1::RecognizeResponse r;
    grpc::Status st = Recognize(stub, s.query, &r);
    EXPECT_TRUE(st.ok()) << s.label << ": " << st.error_code() << " " << st.error_message();
    if (FirstLabel(r) == s.label) ++right;
    if (version != nullptr) *version = r.model_version();
  }
  return right;
}

// A library with the catalog and one model, built once per test process; tests copy it.
struct TrainedLibrary {
  std::string db;  // empty when building it failed
  int64_t version = 0;
  uint64_t training_descriptors = 0;
  std::string sha256;  // of the model's tree
};

// The template is built once per server binary and kept in ODU_TEMPLATE_CACHE_DIR (the build
// tree), keyed by the binary's size and modification time: every test is its own process
// (gtest_discover_tests), and building it each time cost ~8 s per test. Processes starting
// together wait on a lock file for the one that builds it.
TrainedLibrary BuildTrained() {
  TrainedLibrary out;
  const Clock::time_point t0 = Clock::now();
  auto holder = std::make_unique<ServerProcess>();
  if (::testing::AssertionResult r = holder->Start(); !r) {
    ADD_FAILURE() << "template server: " << r.message();
    return out;
  }
  if (::testing::AssertionResult r = AddCatalog(holder->stub()); !r) {
    ADD_FAILURE() << "template catalog: " << r.message();
    return out;
  }
  const double add_seconds = SecondsSince(t0);
  RetrainRun run = Retrain(holder->stub());
  if (!run.status.ok() || !ValidProgress(run.progress, true)) {
    ADD_FAILURE() << "template retrain: " << run.status.error_code() << " "
                  << run.status.error_message() << Describe(run.progress);
    return out;
  }
  out.version = run.model().version();
  out.training_descriptors = run.model().training_descriptors();
  out.sha256 = run.model().sha256();
  if (int code = holder->Stop(); code != 0) {
    ADD_FAILURE() << "template server exited with " << code;
    return out;
  }
  std::cout << "[ template ] trained library (10 views, model " << out.version << ") in "
            << SecondsSince(t0) << " s: start + AddView " << add_seconds << " s, Retrain "
            << run.seconds << " s\n";
  // Stopped cleanly: the WAL is checkpointed into the file, which is all there is to copy.
  std::error_code ec;
  const std::string cache_dir = ODU_TEMPLATE_CACHE_DIR;
  std::filesystem::create_directories(cache_dir, ec);
  struct stat st {};
  if (stat(ODU_SERVER_BIN, &st) != 0) {
    ADD_FAILURE() << "stat " << ODU_SERVER_BIN;
    return out;
  }
  const std::string key = std::to_string(st.st_size) + "-" + std::to_string(st.st_mtim.tv_sec) +
                          "-" + std::to_string(st.st_mtim.tv_nsec);
  out.db = cache_dir + "/trained-" + key + ".db";
  std::filesystem::copy_file(holder->db_path(), out.db + ".tmp",
                             std::filesystem::copy_options::overwrite_existing, ec);
  if (ec) {
    ADD_FAILURE() << "copy the template: " << ec.message();
    out.db.clear();
    return out;
  }
  std::filesystem::rename(out.db + ".tmp", out.db, ec);
  std::ofstream(out.db + ".meta") << out.version << " " << out.training_descriptors << " "
                                  << out.sha256 << "\n";
  return out;
}

const TrainedLibrary& Trained() {
  static const TrainedLibrary trained = [] {
    const std::string cache_dir = ODU_TEMPLATE_CACHE_DIR;
    std::error_code ec;
    std::filesystem::create_directories(cache_dir, ec);
    const int lock = open((cache_dir + "/lock").c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
    if (lock >= 0) flock(lock, LOCK_EX);
    TrainedLibrary out;
    struct stat st {};
    if (stat(ODU_SERVER_BIN, &st) == 0) {
      const std::string key = std::to_string(st.st_size) + "-" + std::to_string(st.st_mtim.tv_sec) +
                              "-" + std::to_string(st.st_mtim.tv_nsec);
      const std::string db = cache_dir + "/trained-" + key + ".db";
      std::ifstream meta(db + ".meta");
      if (meta >> out.version >> out.training_descriptors >> out.sha256 &&
          std::filesystem::exists(db)) {
        out.db = db;
      }
    }
    if (out.db.empty()) out = BuildTrained();
    if (lock >= 0) close(lock);  // releases the lock
    return out;
  }();
  return trained;
}

// A server on a copy of the trained library; nullptr (with a failure) when it cannot start.
std::unique_ptr<ServerProcess> StartTrained(std::vector<std::string> extra_args = {}) {
  const TrainedLibrary& t = Trained();
  if (t.db.empty()) {
    ADD_FAILURE() << "no trained library to start from";
    return nullptr;
  }
  ServerOptions options;
  options.seed_db = t.db;
  options.extra_args = std::move(extra_args);
  auto server = std::make_unique<ServerProcess>(options);
  if (::testing::AssertionResult r = server->Start(); !r) {
    ADD_FAILURE() << r.message();
    return nullptr;
  }
  return server;
}

std::unique_ptr<ServerProcess> StartEmpty(std::vector<std::string> extra_args = {}) {
  ServerOptions options;
  options.extra_args = std::move(extra_args);
  auto server = std::make_unique<ServerProcess>(options);
  if (::testing::AssertionResult r = server->Start(); !r) {
    ADD_FAILURE() << r.message();
    return nullptr;
  }
  return server;
}

// A bigger request image (a catalog image scaled to 1600x1200), for calls that should take a
// while on the server.
const std::string& LargeQuery() {
  static const std::string jpeg = [] {
    cv::Mat big;
    cv::resize(RandomWarp(Catalog()[2].image, 5), big, cv::Size(1600, 1200));
    return EncodeJpeg(big, 95);
  }();
  return jpeg;
}

// --- fresh library ---------------------------------------------------------------------------

TEST(Server, FreshLibraryNeedsRetrain) {
  std::unique_ptr<ServerProcess> server = StartEmpty();
  ASSERT_NE(server, nullptr);
  EXPECT_EQ(Health(*server), grpc::health::v1::HealthCheckResponse::SERVING);

  v1::RecognizeResponse r;
  grpc::Status s = Recognize(server->stub(), Catalog()[0].query, &r);
  EXPECT_EQ(s.error_code(), grpc::FAILED_PRECONDITION) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "Retrain")) << s.error_message();

  RetrainRun run = Retrain(server->stub());
  EXPECT_EQ(run.status.error_code(), grpc::FAILED_PRECONDITION) << run.status.error_message();
  EXPECT_TRUE(Contains(run.status.error_message(), "empty")) << run.status.error_message();
  EXPECT_TRUE(run.progress.empty()) << Describe(run.progress);

  v1::GetStatsResponse st = GetStats(server->stub());
  EXPECT_EQ(st.objects(), 0u);
  EXPECT_EQ(st.views(), 0u);
  EXPECT_EQ(st.words(), 0u);
  EXPECT_EQ(st.model_version(), 0);
  EXPECT_FALSE(st.retrain_running());

  v1::ListObjectsResponse list;
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  ASSERT_TRUE(server->stub().ListObjects(ctx.get(), {}, &list).ok());
  EXPECT_EQ(list.objects_size(), 0);
}

// --- the catalog through the API -------------------------------------------------------------

TEST(Server, CatalogThroughAddViewThenRecognize) {
  std::unique_ptr<ServerProcess> server = StartEmpty();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();

  std::vector<v1::AddViewResponse> added;
  ASSERT_TRUE(AddCatalog(stub, &added));
  std::set<uint64_t> view_ids, object_ids;
  for (const v1::AddViewResponse& a : added) {
    EXPECT_FALSE(a.duplicate());
    EXPECT_EQ(a.model_version(), 0) << "no model before the first Retrain";
    EXPECT_GT(a.num_keypoints(), 0);
    EXPECT_LE(a.num_keypoints(), 600);
    view_ids.insert(a.view_id());
    object_ids.insert(a.object_id());
  }
  EXPECT_EQ(view_ids.size(), 10u);
  EXPECT_EQ(object_ids.size(), 10u);

  // Views but no model: still FAILED_PRECONDITION, and the message says how many views wait.
  v1::RecognizeResponse before;
  grpc::Status s = Recognize(stub, Catalog()[0].query, &before);
  EXPECT_EQ(s.error_code(), grpc::FAILED_PRECONDITION) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "10 views")) << s.error_message();

  RetrainRun run = Retrain(stub);
  ASSERT_TRUE(run.status.ok()) << run.status.error_code() << " " << run.status.error_message();
  ASSERT_TRUE(ValidProgress(run.progress, true));
  const v1::ModelStats& m = run.model();
  std::cout << "retrain of 10 views: " << run.seconds << " s," << Describe(run.progress) << "\n"
            << "model: " << m.ShortDebugString() << "\n";
  EXPECT_GE(m.version(), 1);
  EXPECT_GT(m.words(), 0u);
  EXPECT_LE(m.words(), 4096u);  // K^L = 8^4
  EXPECT_EQ(m.views(), 10u);
  EXPECT_EQ(m.objects(), 10u);
  EXPECT_EQ(m.branching(), 8);
  EXPECT_EQ(m.levels(), 4);
  EXPECT_GT(m.training_descriptors(), 0u);

  int right = 0, boxes = 0;
  for (const Sample& sample : Catalog()) {
    v1::RecognizeResponse r;
    grpc::Status rs = Recognize(stub, sample.query, &r);
    ASSERT_TRUE(rs.ok()) << sample.label << ": " << rs.error_message();
    EXPECT_EQ(r.model_version(), m.version());
    EXPECT_GT(r.num_keypoints(), 0);
    EXPECT_GT(r.times().total_ms(), 0);
    if (FirstLabel(r) == sample.label) {
      ++right;
      const v1::Detection& d = r.detections(0);
      if (d.has_box() && d.box().width() > 0 && d.box().height() > 0) ++boxes;
      EXPECT_GT(d.inliers(), 0) << sample.label;
      EXPECT_TRUE(view_ids.count(d.view_id())) << sample.label;
      EXPECT_TRUE(object_ids.count(d.object_id())) << sample.label;
    } else {
      std::cout << sample.label << " recognized as \"" << FirstLabel(r) << "\"\n";
    }
  }
  EXPECT_GE(right, 9);
  EXPECT_GE(boxes, 9);

  v1::ListObjectsResponse list;
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  ASSERT_TRUE(stub.ListObjects(ctx.get(), {}, &list).ok());
  ASSERT_EQ(list.objects_size(), 10);
  std::vector<std::string> labels;
  for (const v1::ObjectInfo& o : list.objects()) {
    labels.push_back(o.label());
    EXPECT_EQ(o.num_views(), 1u) << o.label();
  }
  EXPECT_TRUE(std::is_sorted(labels.begin(), labels.end()));
  std::vector<std::string> expected;
  for (const Sample& sample : Catalog()) expected.push_back(sample.label);
  std::sort(expected.begin(), expected.end());
  EXPECT_EQ(labels, expected);

  for (const Sample& sample : Catalog()) {
    v1::GetObjectRequest req;
    req.set_label(sample.label);
    v1::GetObjectResponse obj;
    std::unique_ptr<grpc::ClientContext> c = ContextWithTimeout(kCallTimeout);
    grpc::Status gs = stub.GetObject(c.get(), req, &obj);
    ASSERT_TRUE(gs.ok()) << sample.label << ": " << gs.error_message();
    EXPECT_EQ(obj.object().label(), sample.label);
    ASSERT_EQ(obj.views_size(), 1);
    const v1::ViewInfo& v = obj.views(0);
    EXPECT_EQ(v.request_id(), "catalog-" + sample.label);
    EXPECT_EQ(v.label(), sample.label);
    EXPECT_EQ(v.source(), "test");
    EXPECT_EQ(v.image_width(), sample.image.cols);
    EXPECT_EQ(v.image_height(), sample.image.rows);
    EXPECT_GT(v.num_keypoints(), 0);
    EXPECT_EQ(v.object_id(), obj.object().object_id());
  }

  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_EQ(st.objects(), 10u);
  EXPECT_EQ(st.views(), 10u);
  EXPECT_EQ(st.words(), m.words());
  EXPECT_EQ(st.model_version(), m.version());
  EXPECT_GT(st.index_memory_bytes(), 0u);
  EXPECT_FALSE(st.retrain_running());
  EXPECT_GE(st.add_view_calls(), 10u);
  EXPECT_GE(st.recognize_calls(), 10u);
  EXPECT_GT(st.uptime_seconds(), 0);
}

TEST(Server, AddViewAfterRetrainIsRecognizedAtOnce) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  const Sample extra = MakeSample("aero1.jpg", 77);
  ASSERT_FALSE(extra.jpeg.empty());

  v1::RecognizeRequest scoped;
  scoped.set_image(extra.query);
  scoped.add_scope(extra.label);
  v1::RecognizeResponse r;
  grpc::Status s = Recognize(stub, scoped, &r);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << "scope of a label not yet in the library";
  ASSERT_TRUE(Recognize(stub, extra.query, &r).ok());
  EXPECT_NE(FirstLabel(r), extra.label);

  v1::AddViewResponse added;
  s = AddView(stub, extra.label, extra.jpeg, "extra-aero1", &added);
  ASSERT_TRUE(s.ok()) << s.error_message();
  EXPECT_FALSE(added.duplicate());
  EXPECT_EQ(added.model_version(), Trained().version) << "indexed by the current model";

  // No Retrain in between: the very next Recognize must find it.
  r.Clear();
  s = Recognize(stub, extra.query, &r);
  ASSERT_TRUE(s.ok()) << s.error_message();
  EXPECT_EQ(FirstLabel(r), extra.label) << r.ShortDebugString();
  EXPECT_EQ(r.model_version(), Trained().version);
  if (r.detections_size() > 0) {
    EXPECT_EQ(r.detections(0).view_id(), added.view_id());
    EXPECT_TRUE(r.detections(0).accepted()) << r.detections(0).ShortDebugString();
    EXPECT_FALSE(r.unknown());
  }
  r.Clear();
  s = Recognize(stub, scoped, &r);
  ASSERT_TRUE(s.ok()) << s.error_message();
  EXPECT_EQ(FirstLabel(r), extra.label);
  for (const v1::Detection& d : r.detections()) EXPECT_EQ(d.label(), extra.label);

  // The catalog is still recognized, and the stats count the new object.
  EXPECT_GE(CountRecognized(stub), 9);
  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_EQ(st.views(), 11u);
  EXPECT_EQ(st.objects(), 11u);
  EXPECT_EQ(st.model_version(), Trained().version);
}

// The same views added in the reverse order train the same model: the same tree (sha256), the
// same calibration and the same answers. (Robots add views in whatever order they come.)
TEST(Server, RetrainDoesNotDependOnTheOrderViewsWereAdded) {
  std::unique_ptr<ServerProcess> trained = StartTrained();
  ASSERT_NE(trained, nullptr);
  ServerProcess reversed;
  ASSERT_TRUE(reversed.Start());
  for (auto it = Catalog().rbegin(); it != Catalog().rend(); ++it) {
    v1::AddViewResponse resp;
    grpc::Status st = AddView(reversed.stub(), it->label, it->jpeg, "catalog-" + it->label, &resp);
    ASSERT_TRUE(st.ok()) << it->label << ": " << st.error_message();
  }
  RetrainRun run = Retrain(reversed.stub());
  ASSERT_TRUE(run.status.ok()) << run.status.error_message();
  ASSERT_TRUE(ValidProgress(run.progress, true));
  EXPECT_EQ(run.model().sha256(), Trained().sha256);
  EXPECT_EQ(run.model().training_descriptors(), Trained().training_descriptors);
  for (const Sample& s : Catalog()) {
    v1::RecognizeResponse a, b;
    ASSERT_TRUE(Recognize(trained->stub(), s.query, &a).ok());
    ASSERT_TRUE(Recognize(reversed.stub(), s.query, &b).ok());
    ASSERT_EQ(a.detections_size(), b.detections_size()) << s.label;
    EXPECT_EQ(a.unknown(), b.unknown()) << s.label;
    for (int k = 0; k < a.detections_size(); ++k) {
      EXPECT_EQ(a.detections(k).label(), b.detections(k).label()) << s.label << " " << k;
      EXPECT_NEAR(a.detections(k).score(), b.detections(k).score(), 1e-6) << s.label;
      EXPECT_NEAR(a.detections(k).confidence(), b.detections(k).confidence(), 1e-6) << s.label;
      EXPECT_EQ(a.detections(k).inliers(), b.detections(k).inliers()) << s.label;
    }
  }
}

// --log-format json: every line the server writes through its logger is one JSON object. A
// call's line has method, peer, status, latency and model version (and the error message);
// free text (start-up, "retrain N started by PEER", shutdown) is an escaped "message".
TEST(Server, JsonLogsAreOneObjectPerLine) {
  std::unique_ptr<ServerProcess> server = StartEmpty({"--log-format", "json"});
  ASSERT_NE(server, nullptr);
  ASSERT_TRUE(AddCatalog(server->stub()));
  v1::AddViewResponse added;
  const std::string bad_label = "say \"cheese\"\x01";  // quotes and a control character
  EXPECT_EQ(AddView(server->stub(), bad_label, Catalog()[0].jpeg, "bad-label", &added).error_code(),
            grpc::INVALID_ARGUMENT);
  RetrainRun run = Retrain(server->stub());
  ASSERT_TRUE(run.status.ok()) << run.status.error_message();
  v1::RecognizeResponse r;
  ASSERT_TRUE(Recognize(server->stub(), Catalog()[1].query, &r).ok());
  ASSERT_EQ(server->Stop(), 0);

  std::map<std::string, int> calls;  // method -> lines
  bool saw_bad_label = false, saw_retrain_started = false, saw_stopped = false;
  int audits = 0;
  std::istringstream lines(server->Log());
  std::string line;
  const std::regex text_format(R"(^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d)");
  while (std::getline(lines, line)) {
    EXPECT_FALSE(std::regex_search(line, text_format)) << "a text-format line: " << line;
    if (line.empty() || line[0] != '{') continue;  // gRPC's or OpenCV's own stderr, if any
    const nlohmann::json j = nlohmann::json::parse(line, nullptr, /*allow_exceptions=*/false);
    ASSERT_TRUE(j.is_object()) << "not one JSON object: " << line;
    EXPECT_TRUE(j.contains("time") && j.contains("level")) << line;
    if (j.contains("call")) {
      const nlohmann::json& c = j["call"];
      ASSERT_TRUE(c.is_object()) << line;
      EXPECT_TRUE(c["method"].is_string()) << line;
      EXPECT_EQ(c["peer"].get<std::string>().rfind("ipv4:127.0.0.1:", 0), 0u) << line;
      EXPECT_TRUE(c["status"].is_string()) << line;
      EXPECT_TRUE(c["latency_ms"].is_number() && c["latency_ms"].get<double>() >= 0) << line;
      EXPECT_TRUE(c["model_version"].is_number_integer()) << line;
      ++calls[c["method"].get<std::string>()];
      if (c["status"] == "INVALID_ARGUMENT" && c["method"] == "AddView") {
        saw_bad_label = c["message"].get<std::string>().find("cheese") != std::string::npos;
      }
    } else if (j.contains("audit")) {
      // A call that changed the library (docs/SECURITY.md): its audit object.
      EXPECT_TRUE(j["audit"]["method"].is_string() && j["audit"]["identity"] == "anonymous")
          << line;
      ++audits;
    } else {
      ASSERT_TRUE(j["message"].is_string()) << line;
      const std::string m = j["message"].get<std::string>();
      saw_retrain_started |= m.rfind("retrain 1 started by anonymous at ipv4:127.0.0.1:", 0) == 0;
      saw_stopped |= m == "stopped";
    }
  }
  EXPECT_EQ(calls["AddView"], static_cast<int>(Catalog().size()) + 1);
  EXPECT_EQ(calls["Retrain"], 1);
  EXPECT_EQ(calls["Recognize"], 1);
  EXPECT_EQ(audits, calls["AddView"] + calls["Retrain"]) << "one audit line per change";
  EXPECT_TRUE(saw_bad_label) << "the refused AddView's line names the label";
  EXPECT_TRUE(saw_retrain_started);
  EXPECT_TRUE(saw_stopped);
}

// The default is one OpenCV thread per call (calls scale over the cores); --opencv-threads 0
// (one per core inside each call, for a lone robot) still answers right and says so at start-up;
// a value out of range is refused naming it.
TEST(Server, OpenCvThreadsFlag) {
  std::unique_ptr<ServerProcess> plain = StartEmpty();
  ASSERT_NE(plain, nullptr);
  ASSERT_EQ(plain->Stop(), 0);
  EXPECT_NE(plain->Log().find("OpenCV: 1 thread per call (--opencv-threads 1)"), std::string::npos)
      << plain->Log();

  std::unique_ptr<ServerProcess> server = StartTrained({"--opencv-threads", "0"});
  ASSERT_NE(server, nullptr);
  v1::RecognizeResponse r;
  ASSERT_TRUE(Recognize(server->stub(), Catalog()[3].query, &r).ok());
  ASSERT_FALSE(r.unknown());
  ASSERT_GT(r.detections_size(), 0);
  EXPECT_EQ(r.detections(0).label(), Catalog()[3].label);
  ASSERT_EQ(server->Stop(), 0);
  const int cores = cv::getNumThreads();  // OpenCV's default in this process as in the server's
  const std::string per_core = "OpenCV: " + std::to_string(cores) + " thread" +
                               (cores == 1 ? "" : "s") +
                               " per call (--opencv-threads 0: one per core)";
  EXPECT_NE(server->Log().find(per_core), std::string::npos) << server->Log();

  int exit_code = 0;
  const std::string out = RunCommand(
      std::string(ODU_SERVER_BIN) + " --db /nonexistent/x.db --opencv-threads -3 2>&1", &exit_code);
  EXPECT_GT(exit_code, 0) << out;
  EXPECT_NE(out.find("--opencv-threads: Value -3 not in range"), std::string::npos) << out;
  const std::string ahead = RunCommand(
      std::string(ODU_SERVER_BIN) + " --db /nonexistent/x.db --read-ahead-threads 17 2>&1",
      &exit_code);
  EXPECT_GT(exit_code, 0) << ahead;
  EXPECT_NE(ahead.find("--read-ahead-threads: Value 17 not in range"), std::string::npos) << ahead;
}

// Server reflection lists our API and the health service, and serves the API's descriptor (what
// grpcurl needs).
TEST(Server, ReflectionDescribesTheApi) {
  std::unique_ptr<ServerProcess> server = StartEmpty();
  ASSERT_NE(server, nullptr);
  namespace refl = grpc::reflection::v1alpha;
  std::unique_ptr<refl::ServerReflection::Stub> stub =
      refl::ServerReflection::NewStub(server->channel());
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  auto stream = stub->ServerReflectionInfo(ctx.get());
  refl::ServerReflectionRequest req;
  req.set_list_services("");
  ASSERT_TRUE(stream->Write(req));
  refl::ServerReflectionResponse resp;
  ASSERT_TRUE(stream->Read(&resp));
  std::set<std::string> services;
  for (const refl::ServiceResponse& s : resp.list_services_response().service()) {
    services.insert(s.name());
  }
  EXPECT_TRUE(services.contains("odufinder.v1.Odufinder")) << resp.ShortDebugString();
  EXPECT_TRUE(services.contains("grpc.health.v1.Health")) << resp.ShortDebugString();

  req.set_file_containing_symbol("odufinder.v1.Odufinder");
  ASSERT_TRUE(stream->Write(req));
  ASSERT_TRUE(stream->Read(&resp));
  ASSERT_GE(resp.file_descriptor_response().file_descriptor_proto_size(), 1)
      << resp.ShortDebugString();
  std::set<std::string> methods;
  for (const std::string& bytes : resp.file_descriptor_response().file_descriptor_proto()) {
    google::protobuf::FileDescriptorProto file;
    ASSERT_TRUE(file.ParseFromString(bytes));
    for (const auto& service : file.service()) {
      if (service.name() != "Odufinder") continue;
      for (const auto& m : service.method()) methods.insert(m.name());
    }
  }
  for (const char* m : {"Recognize", "AddView", "Retrain", "CancelRetrain", "GetStats"}) {
    EXPECT_TRUE(methods.contains(m)) << m;
  }
  stream->WritesDone();
  EXPECT_TRUE(stream->Finish().ok());
}

// The server's own grpc.health.v1.Health (server/src/health.h): "" and the service's full name
// are known; any other name is NOT_FOUND for Check and SERVICE_UNKNOWN (stream kept open) for
// Watch, as the health protocol says.
TEST(Server, HealthKnowsTheServerAndItsService) {
  std::unique_ptr<ServerProcess> server = StartEmpty();
  ASSERT_NE(server, nullptr);
  namespace health = grpc::health::v1;
  for (const char* name : {"", "odufinder.v1.Odufinder"}) {
    health::HealthCheckRequest req;
    req.set_service(name);
    health::HealthCheckResponse resp;
    std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
    grpc::Status s = server->health().Check(ctx.get(), req, &resp);
    ASSERT_TRUE(s.ok()) << "\"" << name << "\": " << s.error_message();
    EXPECT_EQ(resp.status(), health::HealthCheckResponse::SERVING) << name;
  }
  health::HealthCheckRequest unknown;
  unknown.set_service("no.such.Service");
  health::HealthCheckResponse resp;
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  grpc::Status s = server->health().Check(ctx.get(), unknown, &resp);
  EXPECT_EQ(s.error_code(), grpc::NOT_FOUND);
  EXPECT_TRUE(Contains(s.error_message(), "no.such.Service")) << s.error_message();

  grpc::ClientContext watch_ctx;
  watch_ctx.set_deadline(std::chrono::system_clock::now() + 30s);
  auto watch = server->health().Watch(&watch_ctx, unknown);
  ASSERT_TRUE(watch->Read(&resp));
  EXPECT_EQ(resp.status(), health::HealthCheckResponse::SERVICE_UNKNOWN);
  watch_ctx.TryCancel();
  while (watch->Read(&resp)) {
  }
  watch->Finish();
}

TEST(Server, AddViewIsIdempotentPerRequestId) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  const Sample extra = MakeSample("board.jpg", 3);
  ASSERT_FALSE(extra.jpeg.empty());

  v1::AddViewResponse first, second, relabelled;
  ASSERT_TRUE(AddView(stub, "board", extra.jpeg, "same-request", &first).ok());
  EXPECT_FALSE(first.duplicate());
  const uint64_t views = GetStats(stub).views();
  EXPECT_EQ(views, 11u);

  grpc::Status s = AddView(stub, "board", extra.jpeg, "same-request", &second);
  ASSERT_TRUE(s.ok()) << s.error_message();
  EXPECT_TRUE(second.duplicate());
  EXPECT_EQ(second.view_id(), first.view_id());
  EXPECT_EQ(second.object_id(), first.object_id());
  EXPECT_EQ(second.num_keypoints(), first.num_keypoints());
  EXPECT_EQ(GetStats(stub).views(), views);

  // A request id is bound to what it added: another label or image under it is ALREADY_EXISTS
  // naming the original view, and never creates a second view.
  s = AddView(stub, "another-label", Catalog()[0].jpeg, "same-request", &relabelled);
  EXPECT_EQ(s.error_code(), grpc::ALREADY_EXISTS) << s.error_message();
  EXPECT_NE(s.error_message().find("view " + std::to_string(first.view_id())), std::string::npos)
      << s.error_message();
  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_EQ(st.views(), views);
  EXPECT_EQ(st.objects(), 11u) << "no object \"another-label\" created";

  // Retries racing each other (a robot that timed out and retried while the first call was
  // still running): one view, whichever call stores it.
  constexpr int kRetries = 6;
  std::latch start(kRetries);
  std::vector<v1::AddViewResponse> raced(kRetries);
  std::vector<grpc::Status> raced_status(kRetries);
  std::vector<std::thread> threads;
  for (int i = 0; i < kRetries; ++i) {
    threads.emplace_back([&, i] {
      auto stub_i = v1::Odufinder::NewStub(server->NewChannel());
      start.arrive_and_wait();
      raced_status[i] = AddView(*stub_i, "raced", extra.jpeg, "raced-request", &raced[i]);
    });
  }
  for (std::thread& t : threads) t.join();
  int originals = 0;
  for (int i = 0; i < kRetries; ++i) {
    ASSERT_TRUE(raced_status[i].ok()) << raced_status[i].error_message();
    EXPECT_EQ(raced[i].view_id(), raced[0].view_id());
    if (!raced[i].duplicate()) ++originals;
  }
  EXPECT_EQ(originals, 1);
  EXPECT_EQ(GetStats(stub).views(), views + 1);

  v1::GetObjectRequest req;
  req.set_label("another-label");
  v1::GetObjectResponse obj;
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  EXPECT_EQ(stub.GetObject(ctx.get(), req, &obj).error_code(), grpc::NOT_FOUND);
}

TEST(Server, MaskedView) {
  std::unique_ptr<ServerProcess> server = StartEmpty();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  const Sample& sample = Catalog()[2];  // baboon: texture everywhere
  const int w = sample.image.cols, h = sample.image.rows;

  v1::AddViewResponse plain;
  ASSERT_TRUE(AddView(stub, "masked", sample.jpeg, "unmasked", &plain).ok());

  v1::AddViewResponse resp;
  const std::string full = EncodePng(cv::Mat(h, w, CV_8UC1, cv::Scalar(255)));
  grpc::Status s = AddView(stub, "masked", sample.jpeg, "full-mask", &resp, full);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "no keypoints")) << s.error_message();

  cv::Mat half(h, w, CV_8UC1, cv::Scalar(0));
  half(cv::Rect(0, 0, w / 2, h)).setTo(255);
  s = AddView(stub, "masked", sample.jpeg, "half-mask", &resp, EncodePng(half));
  ASSERT_TRUE(s.ok()) << s.error_message();
  EXPECT_GT(resp.num_keypoints(), 0);
  EXPECT_LT(resp.num_keypoints(), plain.num_keypoints() * 3 / 4)
      << "half of the image masked, yet " << resp.num_keypoints() << " of " << plain.num_keypoints()
      << " keypoints kept";

  const std::string wrong = EncodePng(cv::Mat(h / 2, w, CV_8UC1, cv::Scalar(0)));
  s = AddView(stub, "masked", sample.jpeg, "wrong-size-mask", &resp, wrong);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), std::to_string(h / 2))) << s.error_message();
  EXPECT_EQ(GetStats(stub).views(), 2u);
}

// --- bad input -------------------------------------------------------------------------------

// A small real JPEG whose frame header (SOF0) announces width x height.
std::string JpegBomb(int width, int height) {
  cv::Mat small(16, 16, CV_8UC3);
  cv::randu(small, 0, 255);
  std::string jpeg = EncodeJpeg(small, 50);
  for (size_t pos = 2; pos + 9 < jpeg.size();) {
    EXPECT_EQ(static_cast<uint8_t>(jpeg[pos]), 0xFF) << "marker walk lost at " << pos;
    const uint8_t marker = static_cast<uint8_t>(jpeg[pos + 1]);
    const size_t length =
        (static_cast<uint8_t>(jpeg[pos + 2]) << 8) | static_cast<uint8_t>(jpeg[pos + 3]);
    if (marker == 0xC0) {
      jpeg[pos + 5] = static_cast<char>(height >> 8);
      jpeg[pos + 6] = static_cast<char>(height & 0xFF);
      jpeg[pos + 7] = static_cast<char>(width >> 8);
      jpeg[pos + 8] = static_cast<char>(width & 0xFF);
      return jpeg;
    }
    pos += 2 + length;
  }
  ADD_FAILURE() << "no SOF0 in the encoded JPEG";
  return jpeg;
}

TEST(Server, BadImagesAreInvalidArgument) {
  std::unique_ptr<ServerProcess> server = StartEmpty();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  const std::string& good = Catalog()[1].jpeg;
  std::string garbage(5000, '\0');
  std::mt19937 rng(1);
  for (char& c : garbage) c = static_cast<char>(rng() & 0xFF);
  garbage[0] = 'G';  // not FF D8, not the PNG signature
  const std::string bomb = JpegBomb(30000, 30000);
  std::cout << "image bomb: " << bomb.size() << " bytes announcing 30000x30000\n";
  EXPECT_LT(bomb.size(), 1000u);

  struct Case {
    std::string name;
    std::string image;
    std::string message;  // the refusal names this
  };
  const std::vector<Case> cases = {
      {"empty", "", "empty"},
      {"garbage", garbage, "neither JPEG nor PNG"},
      {"truncated JPEG", good.substr(0, good.size() / 2), "truncated"},
      {"image bomb", bomb, "30000x30000"},
  };
  const std::optional<int64_t> hwm_before = server->ProcStatusKb("VmHWM");
  ASSERT_TRUE(hwm_before.has_value());
  for (const Case& c : cases) {
    for (int i = 0; i < 3; ++i) {
      v1::RecognizeResponse r;
      grpc::Status s = Recognize(stub, c.image, &r);
      EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << c.name << ": " << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), c.message)) << c.name << ": " << s.error_message();
      v1::AddViewResponse a;
      s = AddView(stub, "bad", c.image,
                  "bad-" + std::to_string(&c - cases.data()) + "-" + std::to_string(i), &a);
      EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << c.name << ": " << s.error_message();
      EXPECT_TRUE(Contains(s.error_message(), c.message)) << c.name << ": " << s.error_message();
    }
  }
  const std::optional<int64_t> hwm_after = server->ProcStatusKb("VmHWM");
  ASSERT_TRUE(hwm_after.has_value());
  std::cout << "server VmHWM " << *hwm_before / 1024 << " MB -> " << *hwm_after / 1024 << " MB\n";
  EXPECT_LT(*hwm_after - *hwm_before, 50 * 1024) << "peak memory grew on refused images";
  EXPECT_EQ(GetStats(stub).views(), 0u);
  EXPECT_EQ(Health(*server), grpc::health::v1::HealthCheckResponse::SERVING);
}

// A few hundred bytes claiming 6000x6000 (36 MP, under AddView's 40 MP) are refused by
// Recognize's own limit (12 MP) before any pixel is allocated; and a scan cut short with an EOI
// appended, which cv::imdecode decodes grey, is refused as corrupt by both calls.
TEST(Server, RecognizeHasItsOwnPixelLimitAndCorruptJpegsAreRefused) {
  std::unique_ptr<ServerProcess> server = StartEmpty();
  ASSERT_NE(server, nullptr);
  const std::string bomb = JpegBomb(6000, 6000);
  v1::RecognizeResponse r;
  const Clock::time_point t0 = Clock::now();
  grpc::Status s = Recognize(server->stub(), bomb, &r);
  const double seconds = SecondsSince(t0);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "limit is 12.0 MP")) << s.error_message();
  std::cout << bomb.size() << "-byte JPEG claiming 6000x6000: refused in " << seconds * 1000
            << " ms: " << s.error_message() << "\n";
  const std::string& good = Catalog()[1].jpeg;
  const std::string cut = good.substr(0, good.size() * 6 / 10) + "\xFF\xD9";
  s = Recognize(server->stub(), cut, &r);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "corrupt JPEG")) << s.error_message();
  v1::AddViewResponse a;
  s = AddView(server->stub(), "cut", cut, "cut-1", &a);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "corrupt JPEG")) << s.error_message();
}

TEST(Server, BadArgumentsAreInvalidArgument) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  const std::string& image = Catalog()[1].jpeg;

  struct LabelCase {
    std::string label;
    std::string request_id;
    std::string message;
  };
  const std::vector<LabelCase> add_cases = {
      {"", "r1", "label is empty"},
      {"bell\x07label", "r2", "control character"},
      {std::string(201, 'x'), "r3", "201 bytes"},
      {"fine", "", "request_id is empty"},
  };
  for (const LabelCase& c : add_cases) {
    v1::AddViewResponse a;
    grpc::Status s = AddView(stub, c.label, image, c.request_id, &a);
    EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << c.message << ": " << s.error_message();
    EXPECT_TRUE(Contains(s.error_message(), c.message)) << s.error_message();
  }
  // 200 bytes is the limit, not beyond it.
  v1::AddViewResponse a;
  grpc::Status s = AddView(stub, std::string(200, 'y'), image, "r-200", &a);
  EXPECT_TRUE(s.ok()) << s.error_message();

  for (int top_n : {500, -1, 101}) {
    v1::RecognizeRequest req;
    req.set_image(Catalog()[1].query);
    req.set_top_n(top_n);
    v1::RecognizeResponse r;
    s = Recognize(stub, req, &r);
    EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << top_n << ": " << s.error_message();
    EXPECT_TRUE(Contains(s.error_message(), "top_n is " + std::to_string(top_n)))
        << s.error_message();
  }
  {
    v1::RecognizeRequest req;
    req.set_image(Catalog()[1].query);
    req.set_top_n(100);
    v1::RecognizeResponse r;
    EXPECT_TRUE(Recognize(stub, req, &r).ok()) << "top_n 100 is allowed";
  }
  {
    v1::RecognizeRequest req;
    req.set_image(Catalog()[1].query);
    req.add_scope(Catalog()[1].label);
    req.add_scope("no-such-object");
    v1::RecognizeResponse r;
    s = Recognize(stub, req, &r);
    EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << s.error_message();
    EXPECT_TRUE(Contains(s.error_message(), "no-such-object")) << s.error_message();
  }

  v1::DeleteViewRequest del;
  del.set_view_id(987654321);
  v1::DeleteViewResponse del_resp;
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  s = stub.DeleteView(ctx.get(), del, &del_resp);
  EXPECT_EQ(s.error_code(), grpc::NOT_FOUND) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "987654321")) << s.error_message();

  v1::GetObjectRequest get;
  get.set_label("no-such-object");
  v1::GetObjectResponse obj;
  ctx = ContextWithTimeout(kCallTimeout);
  s = stub.GetObject(ctx.get(), get, &obj);
  EXPECT_EQ(s.error_code(), grpc::NOT_FOUND) << s.error_message();
  EXPECT_TRUE(Contains(s.error_message(), "no-such-object")) << s.error_message();

  v1::DeleteObjectRequest del_obj;
  del_obj.set_label("no-such-object");
  v1::DeleteObjectResponse del_obj_resp;
  ctx = ContextWithTimeout(kCallTimeout);
  s = stub.DeleteObject(ctx.get(), del_obj, &del_obj_resp);
  EXPECT_EQ(s.error_code(), grpc::NOT_FOUND) << s.error_message();

  // Nothing above changed the library but the one 200-byte label.
  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_EQ(st.views(), 11u);
  EXPECT_EQ(st.objects(), 11u);
}

TEST(Server, MessageOverLimitIsResourceExhausted) {
  std::unique_ptr<ServerProcess> server = StartEmpty({"--max-message-bytes", "1000000"});
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  const std::string big(2 << 20, 'x');
  v1::RecognizeResponse r;
  grpc::Status s = Recognize(stub, big, &r);
  EXPECT_EQ(s.error_code(), grpc::RESOURCE_EXHAUSTED) << s.error_message();
  v1::AddViewResponse a;
  s = AddView(stub, "big", big, "big-1", &a);
  EXPECT_EQ(s.error_code(), grpc::RESOURCE_EXHAUSTED) << s.error_message();
  // Under the limit the request reaches the service (which refuses the bytes as an image).
  s = Recognize(stub, std::string(900000, 'x'), &r);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << s.error_message();
  EXPECT_EQ(Health(*server), grpc::health::v1::HealthCheckResponse::SERVING);
}

// --- deadlines and limits --------------------------------------------------------------------

TEST(Server, RecognizeDeadlineExceeded) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  v1::RecognizeRequest req;
  req.set_image(LargeQuery());
  for (int i = 0; i < 5; ++i) {
    v1::RecognizeResponse r;
    grpc::Status s = Recognize(stub, req, &r, 1ms);
    EXPECT_EQ(s.error_code(), grpc::DEADLINE_EXCEEDED) << s.error_message();
  }
  EXPECT_EQ(Health(*server), grpc::health::v1::HealthCheckResponse::SERVING);
  v1::RecognizeResponse r;
  grpc::Status s = Recognize(stub, req, &r);
  EXPECT_TRUE(s.ok()) << s.error_message();
  EXPECT_EQ(FirstLabel(r), Catalog()[2].label);
  EXPECT_TRUE(server->running());
}

TEST(Server, ConcurrencyLimitRejectsExcessRecognize) {
  std::unique_ptr<ServerProcess> server =
      StartTrained({"--max-concurrent-recognize", "1", "--workers", "1"});
  ASSERT_NE(server, nullptr);
  constexpr int kCalls = 8;
  std::latch start(kCalls);
  std::vector<grpc::Status> statuses(kCalls);
  std::vector<std::thread> threads;
  for (int i = 0; i < kCalls; ++i) {
    threads.emplace_back([&, i] {
      auto stub = v1::Odufinder::NewStub(server->channel());
      v1::RecognizeRequest req;
      req.set_image(LargeQuery());
      v1::RecognizeResponse r;
      start.arrive_and_wait();
      statuses[i] = Recognize(*stub, req, &r);
    });
  }
  for (std::thread& t : threads) t.join();
  int ok = 0, exhausted = 0;
  for (const grpc::Status& s : statuses) {
    if (s.ok()) {
      ++ok;
    } else if (s.error_code() == grpc::RESOURCE_EXHAUSTED) {
      ++exhausted;
      EXPECT_TRUE(Contains(s.error_message(), "retry")) << s.error_message();
    } else {
      ADD_FAILURE() << "unexpected " << s.error_code() << " " << s.error_message();
    }
  }
  std::cout << kCalls << " concurrent Recognize, limit 1: " << ok << " OK, " << exhausted
            << " RESOURCE_EXHAUSTED\n";
  EXPECT_GE(ok, 1);
  EXPECT_GE(exhausted, 1);
}

TEST(Server, OneCallerCannotTakeEverySlot) {
  // 4 slots, a caller's share 0.5: one connection gets 2, the next caller still gets in.
  std::unique_ptr<ServerProcess> server =
      StartTrained({"--max-concurrent-recognize", "4", "--workers", "1"});
  ASSERT_NE(server, nullptr);
  constexpr int kCalls = 6;
  std::shared_ptr<grpc::Channel> greedy = server->NewChannel();
  std::latch start(kCalls + 1);
  std::vector<grpc::Status> statuses(kCalls);
  std::vector<std::string> retry_after(kCalls);
  std::vector<std::thread> threads;
  for (int i = 0; i < kCalls; ++i) {
    threads.emplace_back([&, i] {
      auto stub = v1::Odufinder::NewStub(greedy);
      v1::RecognizeRequest req;
      req.set_image(LargeQuery());
      v1::RecognizeResponse r;
      start.arrive_and_wait();
      std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
      statuses[i] = stub->Recognize(ctx.get(), req, &r);
      const auto& trailers = ctx->GetServerTrailingMetadata();
      if (auto it = trailers.find("odu-retry-after-ms"); it != trailers.end()) {
        retry_after[i] = std::string(it->second.data(), it->second.size());
      }
    });
  }
  start.arrive_and_wait();
  std::this_thread::sleep_for(300ms);  // the greedy caller's calls have arrived
  v1::RecognizeResponse other;
  const grpc::Status other_status = Recognize(server->stub(), Catalog()[1].query, &other);
  for (std::thread& t : threads) t.join();
  int ok = 0, refused = 0;
  for (int i = 0; i < kCalls; ++i) {
    if (statuses[i].ok()) {
      ++ok;
    } else {
      ++refused;
      EXPECT_EQ(statuses[i].error_code(), grpc::RESOURCE_EXHAUSTED) << statuses[i].error_message();
      EXPECT_TRUE(Contains(statuses[i].error_message(), "this caller already has 2 of the 4"))
          << statuses[i].error_message();
      EXPECT_EQ(retry_after[i], "100");
    }
  }
  std::cout << kCalls << " concurrent Recognize on one connection, 4 slots, share 0.5: " << ok
            << " OK, " << refused << " refused; another connection: "
            << (other_status.ok() ? "OK" : other_status.error_message()) << "\n";
  EXPECT_EQ(ok, 2);
  EXPECT_TRUE(other_status.ok()) << other_status.error_code() << " "
                                 << other_status.error_message();
  EXPECT_EQ(FirstLabel(other), Catalog()[1].label);
}

// A robot's connection kept open without calls, with the client library's own keepalive (a
// ping every 10 s), is neither closed by the server (GOAWAY too_many_pings) nor by the client's
// ping timeout: its next call goes over the same connection (the same client port in the
// server's call lines). ODU_IDLE_SECONDS shortens the idle spell (default 180).
TEST(Server, IdleClientConnectionIsKeptAndReused) {
  std::unique_ptr<ServerProcess> server = StartEmpty();
  ASSERT_NE(server, nullptr);
  odu::client::ClientOptions options;
  options.address = "127.0.0.1:" + std::to_string(server->port());
  absl::StatusOr<std::unique_ptr<odu::client::Client>> client =
      odu::client::Client::Connect(options);
  ASSERT_TRUE(client.ok()) << client.status();
  ASSERT_TRUE((*client)->GetStats().ok());
  double idle_s = 180;
  if (const char* e = std::getenv("ODU_IDLE_SECONDS")) idle_s = std::atof(e);
  std::this_thread::sleep_for(std::chrono::milliseconds(static_cast<int64_t>(idle_s * 1000)));
  absl::StatusOr<odu::client::ServerStats> after = (*client)->GetStats();
  ASSERT_TRUE(after.ok()) << after.status();
  // "GetStats ipv4:127.0.0.1:PORT ...": the client side's port of each call's connection.
  std::vector<std::string> peers;
  const std::regex line(R"(GetStats (ipv4:127\.0\.0\.1:[0-9]+) )");
  const std::string log = server->Log();
  for (std::sregex_iterator it(log.begin(), log.end(), line), end; it != end; ++it) {
    peers.push_back((*it)[1]);
  }
  ASSERT_EQ(peers.size(), 2u) << log;
  EXPECT_EQ(peers[0], peers[1]) << "the idle connection was replaced after " << idle_s << " s";
  EXPECT_FALSE(Contains(log, "too_many_pings")) << log;
  std::cout << "idle " << idle_s << " s with client keepalive " << options.keepalive_time_ms
            << " ms: the next call reused " << peers[1] << "\n";
}

// 30 robots upload a 15 MB request each at the same moment, each on its own connection. What
// gRPC buffers before a handler runs is bounded by --memory-quota-mb (transport.h): the
// server's peak RSS grows by less than 1.5 x the quota + 64 MB (the requests being checked and
// the allocator's slack), and the calls it could not buffer are refused, not queued in memory.
TEST(Server, ConcurrentLargeUploadsStayWithinTheMemoryQuota) {
  int64_t quota_mb = 128;
  if (const char* e = std::getenv("ODU_QUOTA_MB")) quota_mb = std::atoll(e);
  std::unique_ptr<ServerProcess> server =
      StartEmpty({"--memory-quota-mb", std::to_string(quota_mb)});
  ASSERT_NE(server, nullptr);
  const std::optional<int64_t> before_kb = server->ProcStatusKb("VmHWM");
  ASSERT_TRUE(before_kb.has_value());
  constexpr int kCalls = 30;
  std::string payload(15 << 20, '\0');
  std::mt19937 rng(7);
  for (char& c : payload) c = static_cast<char>(rng());
  payload[0] = '\xff';
  payload[1] = '\xd8';  // a JPEG's first bytes; the rest does not decode
  std::latch start(kCalls);
  std::vector<grpc::Status> statuses(kCalls);
  std::vector<std::thread> threads;
  for (int i = 0; i < kCalls; ++i) {
    threads.emplace_back([&, i] {
      std::shared_ptr<grpc::Channel> channel = server->NewChannel();
      auto stub = v1::Odufinder::NewStub(channel);
      v1::RecognizeRequest req;
      req.set_image(payload);
      v1::RecognizeResponse r;
      start.arrive_and_wait();
      statuses[i] = Recognize(*stub, req, &r);
    });
  }
  for (std::thread& t : threads) t.join();
  const std::optional<int64_t> after_kb = server->ProcStatusKb("VmHWM");
  ASSERT_TRUE(after_kb.has_value());
  std::map<int, int> codes;
  for (const grpc::Status& s : statuses) ++codes[s.error_code()];
  const double growth_mb = (*after_kb - *before_kb) / 1024.0;
  std::cout << kCalls << " concurrent 15 MB uploads, --memory-quota-mb " << quota_mb
            << ": peak RSS +" << growth_mb << " MB; codes";
  for (auto [code, n] : codes) std::cout << " " << code << ":" << n;
  std::cout << "\n";
  // Refused calls: RESOURCE_EXHAUSTED for a stream gRPC would not buffer, UNAVAILABLE for a
  // connection its memory reclaimer closed (a client retries on both). The rest get as far as
  // the image check.
  for (const grpc::Status& s : statuses) {
    EXPECT_TRUE(s.error_code() == grpc::INVALID_ARGUMENT ||
                s.error_code() == grpc::RESOURCE_EXHAUSTED || s.error_code() == grpc::UNAVAILABLE)
        << s.error_code() << " " << s.error_message();
  }
  // Measured on 2 cores (quota 64 / 128 / 256 MB): +108 / +197 / +323 MB; unbounded: +355 MB
  // (loopback; slow links let every message build up: 30 x 15 MB x 2 copies).
  EXPECT_LT(growth_mb, quota_mb * 1.5 + 64) << "quota " << quota_mb << " MB";
  EXPECT_TRUE(server->running());
  EXPECT_EQ(Health(*server), grpc::health::v1::HealthCheckResponse::SERVING);
}

// Storage faults under a running server (tests/fault_inject.c, LD_PRELOADed: writes to the WAL
// fail while a trigger file exists): a full disk answers AddView RESOURCE_EXHAUSTED, an I/O
// error INTERNAL (not UNAVAILABLE, which clients would retry forever), neither names a server
// path; health "odufinder.storage" turns NOT_SERVING while "" stays SERVING and Recognize is
// served; once the disk writes again, the server's probe brings health back without a caller's
// write.
TEST(Server, StorageFaultsShowInHealthAndNotAsUnavailable) {
  const std::string trigger = std::filesystem::temp_directory_path() /
                              ("odu-fault-" + std::to_string(getpid()) + "-" +
                               std::to_string(Clock::now().time_since_epoch().count()));
  const TrainedLibrary& t = Trained();
  ASSERT_FALSE(t.db.empty());
  ServerOptions options;
  options.seed_db = t.db;
  options.env = {std::string("LD_PRELOAD=") + ODU_FAULT_INJECT, "ODU_FAULT_FILE=" + trigger};
  ServerProcess server(options);
  ASSERT_TRUE(server.Start());
  using HS = grpc::health::v1::HealthCheckResponse;
  const Sample& s = Catalog()[3];
  v1::AddViewResponse added;
  ASSERT_TRUE(AddView(server.stub(), s.label, s.jpeg, "before-fault", &added).ok());
  EXPECT_EQ(Health(server, "odufinder.storage"), HS::SERVING);

  for (const std::string& fault : {std::string("ENOSPC"), std::string("EIO")}) {
    std::ofstream(trigger) << fault;
    const grpc::Status st = AddView(server.stub(), s.label, s.jpeg, "during-" + fault, &added);
    EXPECT_EQ(st.error_code(), fault == "ENOSPC" ? grpc::RESOURCE_EXHAUSTED : grpc::INTERNAL)
        << fault << ": " << st.error_code() << " " << st.error_message();
    std::cout << fault << ": AddView " << st.error_code() << " " << st.error_message() << "\n";
    EXPECT_FALSE(Contains(st.error_message(), server.dir())) << st.error_message();
    EXPECT_FALSE(Contains(st.error_message(), "library.db")) << st.error_message();
    EXPECT_TRUE(WaitUntil([&] { return Health(server, "odufinder.storage") == HS::NOT_SERVING; }))
        << fault;
    EXPECT_EQ(Health(server), HS::SERVING);
    EXPECT_EQ(Health(server, "odufinder.v1.Odufinder"), HS::SERVING);
    v1::RecognizeResponse r;
    ASSERT_TRUE(Recognize(server.stub(), s.query, &r).ok());
    EXPECT_EQ(FirstLabel(r), s.label);
  }
  std::filesystem::remove(trigger);
  // Nobody writes: the server's own probe (every 5 s) finds the disk writable again.
  EXPECT_TRUE(WaitUntil([&] { return Health(server, "odufinder.storage") == HS::SERVING; }, 20));
  EXPECT_TRUE(AddView(server.stub(), s.label, s.jpeg, "after-fault", &added).ok());
  const std::string log = server.Log();
  EXPECT_TRUE(Contains(log, "storage cannot write")) << log;
  EXPECT_TRUE(Contains(log, "storage writes again")) << log;
  EXPECT_EQ(server.Stop(), 0);
}

// GET http://127.0.0.1:port/path, the whole response (headers too); "" when it cannot connect.
std::string HttpGet(int port, const std::string& path) {
  const int fd = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return "";
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  std::string out;
  if (connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) == 0) {
    const std::string req = "GET " + path + " HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n";
    if (send(fd, req.data(), req.size(), MSG_NOSIGNAL) == static_cast<ssize_t>(req.size())) {
      char buf[65536];
      for (ssize_t n; (n = recv(fd, buf, sizeof buf, 0)) > 0;) out.append(buf, n);
    }
  }
  close(fd);
  return out;
}

// The value of the sample of `name` whose labels include every one of `labels` (k="v"), or -1.
double MetricValue(const std::string& text, const std::string& name,
                   const std::vector<std::string>& labels = {}) {
  std::istringstream in(text);
  for (std::string line; std::getline(in, line);) {
    if (line.rfind(name, 0) != 0) continue;
    const char next = line.size() > name.size() ? line[name.size()] : '\0';
    if (next != '{' && next != ' ') continue;
    bool all = true;
    for (const std::string& l : labels) all = all && Contains(line, l);
    if (all) return std::stod(line.substr(line.rfind(' ') + 1));
  }
  return -1;
}

// Prometheus metrics after known calls: counts by method and code, stage histograms, refusals,
// the library's gauges; no robot-chosen string becomes a label.
TEST(Server, MetricsCountKnownCalls) {
  std::unique_ptr<ServerProcess> server = StartTrained(
      {"--metrics-listen", "127.0.0.1:0", "--max-concurrent-recognize", "1", "--workers", "1"});
  ASSERT_NE(server, nullptr);
  std::smatch m;
  const std::string log = server->Log();
  ASSERT_TRUE(
      std::regex_search(log, m, std::regex(R"(metrics on http://127\.0\.0\.1:([0-9]+)/metrics)")))
      << log;
  const int port = std::stoi(m[1]);
  for (int i = 0; i < 3; ++i) {
    v1::RecognizeRequest req;
    req.set_image(Catalog()[i].query);
    req.set_robot_id("robot-chosen-string-xyz");
    v1::RecognizeResponse r;
    ASSERT_TRUE(Recognize(server->stub(), req, &r).ok());
  }
  v1::RecognizeResponse r;
  EXPECT_EQ(Recognize(server->stub(), std::string(), &r).error_code(), grpc::INVALID_ARGUMENT);
  GetStats(server->stub());
  GetStats(server->stub());
  const std::string text = HttpGet(port, "/metrics");
  ASSERT_TRUE(Contains(text, "200 OK")) << text;
  EXPECT_EQ(MetricValue(text, "odufinder_calls_total", {"method=\"Recognize\"", "code=\"OK\""}), 3)
      << text;
  EXPECT_EQ(MetricValue(text, "odufinder_calls_total",
                        {"method=\"Recognize\"", "code=\"INVALID_ARGUMENT\""}),
            1);
  EXPECT_EQ(MetricValue(text, "odufinder_calls_total", {"method=\"GetStats\"", "code=\"OK\""}), 2);
  EXPECT_EQ(MetricValue(text, "odufinder_call_seconds_count", {"method=\"Recognize\""}), 4);
  for (const char* stage : {"decode", "sift", "quantize", "query", "verify"}) {
    EXPECT_EQ(MetricValue(text, "odufinder_recognize_stage_seconds_count",
                          {std::string("stage=\"") + stage + "\""}),
              3)
        << stage;
  }
  EXPECT_GT(MetricValue(text, "odufinder_recognize_stage_seconds_sum", {"stage=\"sift\""}), 0);
  EXPECT_EQ(MetricValue(text, "odufinder_calls_by_identity_total", {"identity=\"anonymous\""}), 6);
  EXPECT_EQ(MetricValue(text, "odufinder_in_flight", {"method=\"Recognize\""}), 0);
  EXPECT_EQ(MetricValue(text, "odufinder_model_version"), Trained().version);
  EXPECT_EQ(MetricValue(text, "odufinder_views"), 10);
  EXPECT_EQ(MetricValue(text, "odufinder_objects"), 10);
  EXPECT_GT(MetricValue(text, "odufinder_index_bytes"), 0);
  EXPECT_EQ(MetricValue(text, "odufinder_retrain_phase", {"phase=\"idle\""}), 1);
  EXPECT_EQ(MetricValue(text, "odufinder_storage_writable"), 1);
  EXPECT_EQ(MetricValue(text, "odufinder_storage_write_faults_total"), 0);
  EXPECT_FALSE(Contains(text, "robot-chosen-string-xyz"));

  // Refusals at admission: one slot, 6 concurrent calls on 6 connections.
  std::vector<std::thread> threads;
  std::atomic<int> refused{0};
  std::latch start(6);
  for (int i = 0; i < 6; ++i) {
    threads.emplace_back([&] {
      auto stub = v1::Odufinder::NewStub(server->NewChannel());
      v1::RecognizeRequest req;
      req.set_image(LargeQuery());
      v1::RecognizeResponse resp;
      start.arrive_and_wait();
      if (Recognize(*stub, req, &resp).error_code() == grpc::RESOURCE_EXHAUSTED) ++refused;
    });
  }
  for (std::thread& t : threads) t.join();
  const std::string after = HttpGet(port, "/metrics");
  ASSERT_GT(refused.load(), 0);
  EXPECT_EQ(
      MetricValue(after, "odufinder_refused_total", {"method=\"Recognize\"", "reason=\"slots\""}),
      refused.load());
  EXPECT_EQ(MetricValue(after, "odufinder_calls_total",
                        {"method=\"Recognize\"", "code=\"RESOURCE_EXHAUSTED\""}),
            refused.load());
}

// --- retrain ---------------------------------------------------------------------------------

TEST(Server, SecondRetrainWhileRunningThenCancel) {
  // 400 calibration queries keep the retrain busy long enough to act on it.
  std::unique_ptr<ServerProcess> server = StartTrained({"--calibration-queries", "400"});
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();

  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 600s);
  std::unique_ptr<grpc::ClientReader<v1::RetrainProgress>> reader =
      stub.Retrain(&ctx, v1::RetrainRequest());
  std::vector<v1::RetrainProgress> progress(1);
  ASSERT_TRUE(reader->Read(&progress[0])) << reader->Finish().error_message();

  RetrainRun second = Retrain(stub);
  EXPECT_EQ(second.status.error_code(), grpc::FAILED_PRECONDITION) << second.status.error_message();
  EXPECT_TRUE(Contains(second.status.error_message(), "is running"))
      << second.status.error_message();
  EXPECT_TRUE(Contains(second.status.error_message(), "retrain 1"))
      << "names the running retrain: " << second.status.error_message();

  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_TRUE(st.retrain_running());
  EXPECT_FALSE(st.retrain_progress().phase().empty());

  v1::CancelRetrainResponse cancel;
  std::unique_ptr<grpc::ClientContext> c = ContextWithTimeout(kCallTimeout);
  ASSERT_TRUE(stub.CancelRetrain(c.get(), {}, &cancel).ok());
  EXPECT_TRUE(cancel.cancelled());

  const Clock::time_point t0 = Clock::now();
  v1::RetrainProgress p;
  while (reader->Read(&p)) progress.push_back(p);
  grpc::Status end = reader->Finish();
  std::cout << "stream ended " << SecondsSince(t0)
            << " s after CancelRetrain:" << Describe(progress) << "\n";
  EXPECT_EQ(end.error_code(), grpc::CANCELLED) << end.error_message();
  EXPECT_TRUE(ValidProgress(progress, false));
  EXPECT_NE(progress.back().phase(), "done");
  EXPECT_LT(SecondsSince(t0), 10) << "cancel took effect late";

  st = GetStats(stub);
  EXPECT_FALSE(st.retrain_running());
  EXPECT_EQ(st.model_version(), Trained().version);
  c = ContextWithTimeout(kCallTimeout);
  ASSERT_TRUE(stub.CancelRetrain(c.get(), {}, &cancel).ok());
  EXPECT_FALSE(cancel.cancelled()) << "nothing is running any more";
  int64_t version = 0;
  EXPECT_GE(CountRecognized(stub, &version), 9);
  EXPECT_EQ(version, Trained().version);
}

TEST(Server, RetrainSurvivesClientDisconnect) {
  std::unique_ptr<ServerProcess> server = StartTrained({"--calibration-queries", "60"});
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  {
    grpc::ClientContext ctx;
    std::unique_ptr<grpc::ClientReader<v1::RetrainProgress>> reader =
        stub.Retrain(&ctx, v1::RetrainRequest());
    v1::RetrainProgress p;
    ASSERT_TRUE(reader->Read(&p));
    ctx.TryCancel();
    while (reader->Read(&p)) {
    }
    EXPECT_EQ(reader->Finish().error_code(), grpc::CANCELLED);
  }
  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_TRUE(st.retrain_running()) << "the retrain stopped with its client";
  const Clock::time_point t0 = Clock::now();
  // The swap comes a moment before the retrain reports its end: wait for both.
  while ((st.model_version() == Trained().version || st.retrain_running()) &&
         SecondsSince(t0) < 300) {
    std::this_thread::sleep_for(200ms);
    st = GetStats(stub);
  }
  std::cout << "model " << st.model_version() << " appeared " << SecondsSince(t0)
            << " s after the client left\n";
  EXPECT_GT(st.model_version(), Trained().version);
  EXPECT_FALSE(st.retrain_running());
  int64_t version = 0;
  EXPECT_GE(CountRecognized(stub, &version), 9);
  EXPECT_EQ(version, st.model_version());
}

TEST(Server, RetrainBadParameters) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  struct Case {
    v1::RetrainRequest req;
    std::string message;
  };
  // The limits of core/include/odu/core/model_options.h, named with the field.
  std::vector<Case> cases(6);
  cases[0].req.set_branching(1);
  cases[0].message = "tree.branching is 1, must be in [2, 256]";
  cases[1].req.set_levels(99);
  cases[1].message = "tree.levels is 99, must be in [1, 10]";
  cases[2].req.set_branching(257);
  cases[2].message = "tree.branching is 257";
  cases[3].req.mutable_features()->set_max_keypoints(-5);
  cases[3].message = "features.max_keypoints is -5, must be in [0, 100000]";
  // Set to 0 explicitly: not "keep" any more (the field has presence), so refused.
  cases[4].req.set_branching(0);
  cases[4].message = "tree.branching is 0";
  cases[5].req.mutable_index()->set_stop_word_fraction(1.5);
  cases[5].message = "index.stop_word_fraction is 1.5, must be in (0, 1]";
  for (const Case& c : cases) {
    RetrainRun run = Retrain(stub, c.req);
    EXPECT_EQ(run.status.error_code(), grpc::INVALID_ARGUMENT) << run.status.error_message();
    EXPECT_TRUE(Contains(run.status.error_message(), c.message)) << run.status.error_message();
    EXPECT_TRUE(run.progress.empty());
  }
  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_FALSE(st.retrain_running());
  EXPECT_EQ(st.model_version(), Trained().version);
}

TEST(Server, RetrainWithNewFeatureOptions) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  v1::RetrainRequest req;
  req.mutable_features()->set_max_keypoints(400);
  RetrainRun run = Retrain(stub, req);
  ASSERT_TRUE(run.status.ok()) << run.status.error_message();
  ASSERT_TRUE(ValidProgress(run.progress, true));
  std::cout << "retrain with 400 keypoints: " << run.seconds << " s," << Describe(run.progress)
            << "\n";
  EXPECT_EQ(run.progress.front().phase(), "features") << "no re-extraction";
  const v1::ModelStats& m = run.model();
  EXPECT_GT(m.version(), Trained().version);
  EXPECT_EQ(m.views(), 10u);
  EXPECT_LE(m.training_descriptors(), 10u * 400) << "views not re-extracted";
  EXPECT_LT(m.training_descriptors(), Trained().training_descriptors);

  int right = 0;
  for (const Sample& s : Catalog()) {
    v1::RecognizeResponse r;
    grpc::Status st = Recognize(stub, s.query, &r);
    ASSERT_TRUE(st.ok()) << st.error_message();
    EXPECT_EQ(r.model_version(), m.version());
    EXPECT_LE(r.num_keypoints(), 400);
    if (FirstLabel(r) == s.label) ++right;
  }
  EXPECT_GE(right, 9);

  // A view added now is extracted with the new options and found at once.
  const Sample extra = MakeSample("squirrel_cls.jpg", 8);
  v1::AddViewResponse added;
  ASSERT_TRUE(AddView(stub, extra.label, extra.jpeg, "after-features", &added).ok());
  EXPECT_LE(added.num_keypoints(), 400);
  EXPECT_EQ(added.model_version(), m.version());
  v1::RecognizeResponse r;
  ASSERT_TRUE(Recognize(stub, extra.query, &r).ok());
  EXPECT_EQ(FirstLabel(r), extra.label);
}

// Readers and a writer keep going while a retrain builds and swaps the model under them.
TEST(Server, RecognizeAndAddViewDuringRetrainSwap) {
  std::unique_ptr<ServerProcess> server = StartTrained({"--calibration-queries", "60"});
  ASSERT_NE(server, nullptr);
  const int64_t old_version = Trained().version;
  std::atomic<bool> stop{false};
  std::atomic<int64_t> new_version{0};

  struct ReaderLog {
    std::atomic<int> calls{0}, after_new{0};  // read by the main thread while running
    int failures = 0, zero_version = 0, right = 0, refused = 0;
    std::set<int64_t> versions;
    std::string first_failure;
  };
  std::vector<ReaderLog> readers(4);  // 4 robots recognizing, one adding views
  std::vector<std::thread> threads;
  for (size_t t = 0; t < readers.size(); ++t) {
    threads.emplace_back([&, t] {
      auto stub = v1::Odufinder::NewStub(server->NewChannel());
      ReaderLog& log = readers[t];
      for (size_t i = t; !stop; ++i) {
        const Sample& s = Catalog()[i % Catalog().size()];
        v1::RecognizeResponse r;
        grpc::Status st = Recognize(*stub, s.query, &r);
        ++log.calls;
        if (st.error_code() == grpc::RESOURCE_EXHAUSTED) {  // admission: allowed under load
          ++log.refused;
          continue;
        }
        if (!st.ok()) {
          if (log.failures++ == 0) log.first_failure = st.error_message();
          continue;
        }
        if (r.model_version() <= 0) ++log.zero_version;
        log.versions.insert(r.model_version());
        if (FirstLabel(r) == s.label) ++log.right;
        if (new_version != 0 && r.model_version() == new_version) ++log.after_new;
      }
    });
  }
  struct WriterLog {
    int ok = 0, failures = 0, refused = 0, zero_version = 0;
    std::string first_failure;
    std::vector<std::string> extras;  // labels of the distinct new objects added
    std::atomic<size_t> num_extras{0};
  } writer;
  std::atomic<bool> retrain_started{false};
  threads.emplace_back([&] {
    auto stub = v1::Odufinder::NewStub(server->NewChannel());
    std::vector<Sample> extras;
    for (size_t i = 0; i < ExtraSamples().size(); ++i) {
      extras.push_back(MakeSample(ExtraSamples()[i], 500 + i));
    }
    for (int i = 0; !stop; ++i) {
      // One new object early in the retrain (caught up at the swap), then more views of
      // catalog objects.
      const bool extra = retrain_started && writer.extras.size() < extras.size() && i % 3 == 0;
      const Sample& s = extra ? extras[writer.extras.size()] : Catalog()[i % Catalog().size()];
      const std::string image =
          extra ? s.jpeg : EncodeJpeg(RandomWarp(s.image, 9000 + i, 0.05), 90);
      v1::AddViewResponse resp;
      grpc::Status st =
          AddView(*stub, s.label, image, "during-retrain-" + std::to_string(i), &resp);
      // A robot adds a view now and then; the readers are the load.
      std::this_thread::sleep_for(100ms);
      if (st.error_code() == grpc::RESOURCE_EXHAUSTED) {
        ++writer.refused;
      } else if (st.ok()) {
        ++writer.ok;
        if (resp.model_version() <= 0) ++writer.zero_version;
        if (extra) {
          writer.extras.push_back(s.label);
          ++writer.num_extras;
        }
      } else if (writer.failures++ == 0) {
        writer.first_failure = st.error_message();
      }
    }
  });

  // Let the readers see the old model first.
  const Clock::time_point t0 = Clock::now();
  const auto all_readers = [&](auto done) {
    return std::all_of(readers.begin(), readers.end(), done);
  };
  while (!all_readers([](const ReaderLog& l) { return l.calls >= 2; }) && SecondsSince(t0) < 60) {
    std::this_thread::sleep_for(20ms);
  }
  retrain_started = true;
  RetrainRun run = Retrain(server->stub());
  EXPECT_TRUE(run.status.ok()) << run.status.error_message();
  EXPECT_TRUE(ValidProgress(run.progress, true));
  if (run.status.ok() && !run.progress.empty()) new_version = run.model().version();
  std::cout << "retrain under load: " << run.seconds << " s\n";
  // Then let them see the new one.
  const Clock::time_point t1 = Clock::now();
  while (new_version != 0 && SecondsSince(t1) < 60 && (!all_readers([](const ReaderLog& l) {
           return l.after_new >= 3;
         }) || writer.num_extras < ExtraSamples().size())) {
    std::this_thread::sleep_for(50ms);
  }
  stop = true;
  for (std::thread& t : threads) t.join();

  for (size_t t = 0; t < readers.size(); ++t) {
    const ReaderLog& log = readers[t];
    std::cout << "reader " << t << ": " << log.calls << " calls, " << log.right << " right, "
              << log.failures << " failed, " << log.refused << " refused, versions";
    for (int64_t v : log.versions) std::cout << " " << v;
    std::cout << "\n";
    EXPECT_EQ(log.failures, 0) << log.first_failure;
    EXPECT_EQ(log.zero_version, 0);
    EXPECT_TRUE(log.versions.count(old_version)) << "reader " << t << " never saw the old model";
    EXPECT_TRUE(log.versions.count(new_version)) << "reader " << t << " never saw the new model";
    EXPECT_GE(log.right, log.calls * 8 / 10);
  }
  std::cout << "writer: " << writer.ok << " views added, " << writer.failures << " failed, "
            << writer.refused << " refused\n";
  EXPECT_EQ(writer.failures, 0) << writer.first_failure;
  EXPECT_EQ(writer.zero_version, 0);
  EXPECT_GT(writer.ok, 0);

  v1::Odufinder::Stub& stub = server->stub();
  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_EQ(st.views(), 10u + writer.ok);
  EXPECT_EQ(st.model_version(), new_version);
  // Every new object, whether added before or after the swap, is in the model in use.
  for (size_t i = 0; i < writer.extras.size(); ++i) {
    const Sample s = MakeSample(ExtraSamples()[i], 700 + i);
    v1::RecognizeResponse r;
    ASSERT_TRUE(Recognize(stub, s.query, &r).ok());
    EXPECT_EQ(FirstLabel(r), s.label) << r.ShortDebugString();
  }
}

// Views added while the tree is being built are indexed by the same retrain; its progress
// must still count within its total, and its model must hold them.
// (A regression test: the index phase once reported views added during the build beyond its
// total, e.g. "index 13/10".)
// With no feature cache every verification reads the view's features and words from the
// database, so recognitions still running on the old model when a retrain swaps in the new one
// need the old model's words: they may be deleted only after the old model's last recognition.
TEST(Server, RecognizeAcrossSwapsWithoutFeatureCache) {
  std::unique_ptr<ServerProcess> server =
      StartTrained({"--feature-cache-views", "0", "--calibration-queries", "20"});
  ASSERT_NE(server, nullptr);
  std::atomic<bool> stop{false};
  std::atomic<int> calls{0}, failures{0};
  std::mutex mu;
  std::string first_failure;
  std::vector<std::thread> readers;
  for (int t = 0; t < 2; ++t) {
    readers.emplace_back([&, t] {
      auto stub = v1::Odufinder::NewStub(server->NewChannel());
      for (size_t i = static_cast<size_t>(t); !stop; ++i) {
        v1::RecognizeResponse r;
        grpc::Status st = Recognize(*stub, Catalog()[i % Catalog().size()].query, &r);
        ++calls;
        if (!st.ok() && failures++ == 0) {
          std::lock_guard<std::mutex> lock(mu);
          first_failure = std::to_string(st.error_code()) + " " + st.error_message();
        }
      }
    });
  }
  int64_t last_version = 0;
  for (int k = 0; k < 3; ++k) {
    RetrainRun run = Retrain(server->stub());
    ASSERT_TRUE(run.status.ok()) << run.status.error_message();
    last_version = run.model().version();
  }
  std::this_thread::sleep_for(300ms);  // recognitions on the last model as well
  stop = true;
  for (std::thread& t : readers) t.join();
  EXPECT_EQ(failures.load(), 0) << "of " << calls.load() << " calls; first: " << first_failure;
  EXPECT_GT(calls.load(), 20);
  v1::GetStatsResponse st = GetStats(server->stub());
  EXPECT_EQ(st.model_version(), last_version);
}

TEST(Server, RetrainProgressCountsViewsAddedDuringTheBuild) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  // More views and a wider tree than the template's, so that the tree build (k-means with
  // K = 64) lasts longer than an AddView.
  constexpr int kMore = 30;
  ParallelFor(kMore, 2, [&](int i) {
    auto stub_i = v1::Odufinder::NewStub(server->channel());
    const Sample& s = Catalog()[i % Catalog().size()];
    v1::AddViewResponse resp;
    grpc::Status st = AddView(*stub_i, s.label, EncodeJpeg(RandomWarp(s.image, 60 + i), 90),
                              "more-" + std::to_string(i), &resp);
    EXPECT_TRUE(st.ok()) << st.error_message();
  });
  v1::RetrainRequest req;
  req.set_branching(64);
  req.set_levels(3);

  // A writer adds views from the start of the retrain until its index phase.
  std::atomic<bool> stop{false};
  std::atomic<int> added{0};
  std::vector<std::string> phases_after_add;
  std::thread writer([&] {
    auto w = v1::Odufinder::NewStub(server->NewChannel());
    for (int i = 0; !stop; ++i) {
      const Sample& s = Catalog()[i % Catalog().size()];
      v1::AddViewResponse resp;
      grpc::Status st = AddView(*w, s.label, s.query, "while-building-" + std::to_string(i), &resp);
      EXPECT_TRUE(st.ok()) << st.error_message();
      if (!st.ok()) return;
      ++added;
      phases_after_add.push_back(GetStats(*w).retrain_progress().phase());
    }
  });
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 600s);
  std::unique_ptr<grpc::ClientReader<v1::RetrainProgress>> reader = stub.Retrain(&ctx, req);
  std::vector<v1::RetrainProgress> progress;
  v1::RetrainProgress p;
  while (reader->Read(&p)) {
    progress.push_back(p);
    if (p.phase() == "index" || p.phase() == "calibration") stop = true;
  }
  stop = true;
  writer.join();
  grpc::Status end = reader->Finish();
  ASSERT_TRUE(end.ok()) << end.error_message();
  std::cout << added << " views added during the retrain, in phases";
  for (const std::string& phase : phases_after_add) std::cout << " " << phase;
  std::cout << ";" << Describe(progress) << "\n";
  EXPECT_GT(added, 0);
  EXPECT_TRUE(ValidProgress(progress, true));
  EXPECT_EQ(progress.back().model().views(), 10u + kMore + added)
      << "the added views are not all in the new model";
  EXPECT_EQ(GetStats(stub).views(), 10u + kMore + added);
}

TEST(Server, DeleteViewAndObject) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  v1::Odufinder::Stub& stub = server->stub();
  const Sample& gone = Catalog()[3];
  v1::RecognizeResponse r;
  ASSERT_TRUE(Recognize(stub, gone.query, &r).ok());
  ASSERT_EQ(FirstLabel(r), gone.label);
  const uint64_t view_id = r.detections(0).view_id();

  v1::DeleteViewRequest del;
  del.set_view_id(view_id);
  v1::DeleteViewResponse del_resp;
  std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
  grpc::Status s = stub.DeleteView(ctx.get(), del, &del_resp);
  ASSERT_TRUE(s.ok()) << s.error_message();
  EXPECT_TRUE(del_resp.object_deleted()) << "it was the object's only view";
  ctx = ContextWithTimeout(kCallTimeout);
  EXPECT_EQ(stub.DeleteView(ctx.get(), del, &del_resp).error_code(), grpc::NOT_FOUND);
  // Gone from the index at once, without a retrain.
  r.Clear();
  ASSERT_TRUE(Recognize(stub, gone.query, &r).ok());
  for (const v1::Detection& d : r.detections()) {
    EXPECT_NE(d.label(), gone.label);
    EXPECT_NE(d.view_id(), view_id);
  }

  // An object with two views: DeleteObject removes both.
  const Sample& kept = Catalog()[4];
  v1::AddViewResponse second;
  ASSERT_TRUE(AddView(stub, kept.label, kept.query, "second-view", &second).ok());
  v1::DeleteObjectRequest del_obj;
  del_obj.set_label(kept.label);
  v1::DeleteObjectResponse del_obj_resp;
  ctx = ContextWithTimeout(kCallTimeout);
  s = stub.DeleteObject(ctx.get(), del_obj, &del_obj_resp);
  ASSERT_TRUE(s.ok()) << s.error_message();
  EXPECT_EQ(del_obj_resp.views_deleted(), 2u);
  r.Clear();
  ASSERT_TRUE(Recognize(stub, kept.query, &r).ok());
  for (const v1::Detection& d : r.detections()) EXPECT_NE(d.label(), kept.label);

  v1::GetStatsResponse st = GetStats(stub);
  EXPECT_EQ(st.objects(), 8u);
  EXPECT_EQ(st.views(), 8u);
  // The rest is still recognized.
  int right = 0;
  for (size_t i = 5; i < Catalog().size(); ++i) {
    r.Clear();
    ASSERT_TRUE(Recognize(stub, Catalog()[i].query, &r).ok());
    if (FirstLabel(r) == Catalog()[i].label) ++right;
  }
  EXPECT_GE(right, 4);
}

// --- persistence -----------------------------------------------------------------------------

TEST(Server, RestartKeepsModelAndViews) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  std::vector<std::string> labels;
  for (const Sample& s : Catalog()) {
    v1::RecognizeResponse r;
    ASSERT_TRUE(Recognize(server->stub(), s.query, &r).ok());
    labels.push_back(FirstLabel(r));
  }
  const v1::GetStatsResponse before = GetStats(server->stub());
  EXPECT_EQ(before.model_version(), Trained().version);

  EXPECT_EQ(server->Stop(), 0);
  const std::string log = server->Log();
  EXPECT_TRUE(Contains(log, "SIGTERM: draining")) << log;
  EXPECT_TRUE(Contains(log, "stopped")) << log;
  ASSERT_TRUE(server->Start());

  const v1::GetStatsResponse after = GetStats(server->stub());
  EXPECT_EQ(after.model_version(), before.model_version());
  EXPECT_EQ(after.views(), before.views());
  EXPECT_EQ(after.objects(), before.objects());
  EXPECT_EQ(after.words(), before.words());
  for (size_t i = 0; i < Catalog().size(); ++i) {
    v1::RecognizeResponse r;
    ASSERT_TRUE(Recognize(server->stub(), Catalog()[i].query, &r).ok());
    EXPECT_EQ(FirstLabel(r), labels[i]) << Catalog()[i].label;
    EXPECT_EQ(r.model_version(), before.model_version());
  }
}

struct DbContents {
  std::string integrity;
  std::vector<std::string> request_ids;
  std::string error;
};

// Opens the database read-only (the server is not running) and reads what survived.
DbContents ReadDb(const std::string& path) {
  DbContents out;
  sqlite3* db = nullptr;
  if (sqlite3_open_v2(path.c_str(), &db, SQLITE_OPEN_READONLY, nullptr) != SQLITE_OK) {
    out.error = db ? sqlite3_errmsg(db) : "sqlite3_open_v2 failed";
    sqlite3_close(db);
    return out;
  }
  auto query = [&](const char* sql, const std::function<void(sqlite3_stmt*)>& row) {
    sqlite3_stmt* stmt = nullptr;
    if (sqlite3_prepare_v2(db, sql, -1, &stmt, nullptr) != SQLITE_OK) {
      out.error = std::string(sql) + ": " + sqlite3_errmsg(db);
      return;
    }
    int rc;
    while ((rc = sqlite3_step(stmt)) == SQLITE_ROW) row(stmt);
    if (rc != SQLITE_DONE) out.error = std::string(sql) + ": " + sqlite3_errmsg(db);
    sqlite3_finalize(stmt);
  };
  query("PRAGMA integrity_check", [&](sqlite3_stmt* s) {
    out.integrity += reinterpret_cast<const char*>(sqlite3_column_text(s, 0));
  });
  query("SELECT request_id FROM views", [&](sqlite3_stmt* s) {
    out.request_ids.emplace_back(reinterpret_cast<const char*>(sqlite3_column_text(s, 0)));
  });
  sqlite3_close(db);
  return out;
}

// A retrain interrupted by SIGTERM (cancelled) or SIGKILL (cut off) leaves the old model
// active and the database intact.
TEST(Server, InterruptedRetrainKeepsTheOldModel) {
  std::unique_ptr<ServerProcess> server =
      StartTrained({"--calibration-queries", "400", "--drain-seconds", "2"});
  ASSERT_NE(server, nullptr);
  for (const bool sigkill : {false, true}) {
    SCOPED_TRACE(sigkill ? "SIGKILL" : "SIGTERM");
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + 600s);
    std::unique_ptr<grpc::ClientReader<v1::RetrainProgress>> reader =
        server->stub().Retrain(&ctx, v1::RetrainRequest());
    v1::RetrainProgress p;
    ASSERT_TRUE(reader->Read(&p));
    // Into the calibration: the new tree and its words are stored, not yet activated.
    while (p.phase() != "calibration" && reader->Read(&p)) {
    }
    ASSERT_EQ(p.phase(), "calibration");
    const Clock::time_point t0 = Clock::now();
    if (sigkill) {
      server->Kill();
    } else {
      server->SignalTerm();
      const int code = server->Wait(20s);
      std::cout << "SIGTERM during a retrain: exit " << code << " after " << SecondsSince(t0)
                << " s\n";
      EXPECT_EQ(code, 0);
      EXPECT_LT(SecondsSince(t0), 2 + 5);
    }
    while (reader->Read(&p)) {
    }
    EXPECT_FALSE(reader->Finish().ok());
    const DbContents db = ReadDb(server->db_path());
    EXPECT_TRUE(db.error.empty()) << db.error;
    EXPECT_EQ(db.integrity, "ok");
    ASSERT_TRUE(server->Start());
    v1::GetStatsResponse st = GetStats(server->stub());
    EXPECT_EQ(st.model_version(), Trained().version);
    EXPECT_FALSE(st.retrain_running());
    EXPECT_EQ(st.views(), 10u);
    int64_t version = 0;
    EXPECT_GE(CountRecognized(server->stub(), &version), 9);
    EXPECT_EQ(version, Trained().version);
  }
}

TEST(Server, AcknowledgedViewsSurviveSigkill) {
  std::unique_ptr<ServerProcess> server = StartTrained();
  ASSERT_NE(server, nullptr);
  std::vector<std::string> images;
  // Not catalog images, so that the catalog is still recognized as itself at the end.
  for (size_t i = 0; i < ExtraSamples().size(); ++i) {
    images.push_back(MakeSample(ExtraSamples()[i], 300 + i).jpeg);
  }
  std::mt19937 rng(20240611);
  std::uniform_int_distribution<int> kill_after_ms(500, 2000);
  std::set<std::string> acknowledged;
  for (int round = 0; round < 3; ++round) {
    std::atomic<bool> stop{false};
    std::mutex mu;
    std::vector<std::string> acked;
    std::vector<std::thread> clients;
    for (int t = 0; t < 2; ++t) {
      clients.emplace_back([&, t] {
        auto stub = v1::Odufinder::NewStub(server->NewChannel());
        for (int i = 0; !stop; ++i) {
          const std::string id = "durable-r" + std::to_string(round) + "-t" + std::to_string(t) +
                                 "-" + std::to_string(i);
          v1::AddViewResponse resp;
          grpc::Status s = AddView(*stub, "durable-" + std::to_string(t),
                                   images[(i + t) % images.size()], id, &resp);
          if (s.ok()) {
            std::lock_guard<std::mutex> lock(mu);
            acked.push_back(id);
          } else if (!stop) {
            // Only the kill may fail a call.
            ADD_FAILURE() << id << ": " << s.error_code() << " " << s.error_message();
            return;
          }
        }
      });
    }
    // The clock starts at the first acknowledgement, so that a slow start (a loaded machine)
    // does not leave a round with nothing to check.
    const Clock::time_point t0 = Clock::now();
    for (;;) {
      {
        std::lock_guard<std::mutex> lock(mu);
        if (!acked.empty()) break;
      }
      if (SecondsSince(t0) > 60) break;
      std::this_thread::sleep_for(5ms);
    }
    const int ms = kill_after_ms(rng);
    std::this_thread::sleep_for(std::chrono::milliseconds(ms));
    {
      // stop is set with the kill so that a client failing from here on is expected.
      std::lock_guard<std::mutex> lock(mu);
      stop = true;
      server->Kill();
    }
    for (std::thread& c : clients) c.join();
    acknowledged.insert(acked.begin(), acked.end());
    std::cout << "round " << round << ": SIGKILL " << ms << " ms after the first acknowledgement, "
              << acked.size() << " views acknowledged\n";
    EXPECT_GT(acked.size(), 0u);

    const DbContents db = ReadDb(server->db_path());
    ASSERT_TRUE(db.error.empty()) << db.error;
    EXPECT_EQ(db.integrity, "ok");
    std::map<std::string, int> count;
    for (const std::string& id : db.request_ids) ++count[id];
    for (const std::string& id : acknowledged) {
      EXPECT_EQ(count[id], 1) << "acknowledged view " << id << " after SIGKILL";
    }

    ASSERT_TRUE(server->Start()) << "restart after SIGKILL";
    v1::GetStatsResponse st = GetStats(server->stub());
    EXPECT_EQ(st.views(), db.request_ids.size());
    EXPECT_EQ(st.model_version(), Trained().version);
    std::set<std::string> listed;
    for (int t = 0; t < 2; ++t) {
      v1::GetObjectRequest req;
      req.set_label("durable-" + std::to_string(t));
      v1::GetObjectResponse obj;
      std::unique_ptr<grpc::ClientContext> ctx = ContextWithTimeout(kCallTimeout);
      grpc::Status s = server->stub().GetObject(ctx.get(), req, &obj);
      ASSERT_TRUE(s.ok()) << s.error_message();
      for (const v1::ViewInfo& v : obj.views()) listed.insert(v.request_id());
    }
    for (const std::string& id : acknowledged) {
      EXPECT_TRUE(listed.count(id)) << id << " missing from GetObject after restart";
    }
  }
  EXPECT_GE(CountRecognized(server->stub()), 9) << "the model survived the kills";
}

// Two robots loop on Recognize; SIGTERM comes as soon as one call was answered, so that calls
// are running and others on their way, and a robot answered during the drain sends its next
// call at once. Each robot, like a well-behaved client, goes elsewhere (here: waits for the
// exit) after its first UNAVAILABLE, then tries once more. Every call of theirs ends OK
// (drained) or UNAVAILABLE: none gets CANCELLED, which gRPC 1.51 gives calls that reach it
// after Server::Shutdown (grpc/grpc#41785) and which this test saw before Service::Drain. A
// third robot keeps calling every 50 ms whatever it is told: it must not hold the exit (it may
// see that CANCELLED). The health watch ends with the server's own message, and the exit comes
// well before the 5 s drain deadline (which every exit took with gRPC's default health service
// and Server::Shutdown waiting for idle connections).
TEST(Server, ShutdownDrainsAndExitsZero) {
  std::unique_ptr<ServerProcess> server = StartTrained({"--drain-seconds", "5"});
  ASSERT_NE(server, nullptr);
  grpc::ClientContext watch_ctx;
  watch_ctx.set_deadline(std::chrono::system_clock::now() + 60s);
  std::unique_ptr<grpc::ClientReader<grpc::health::v1::HealthCheckResponse>> watch =
      server->health().Watch(&watch_ctx, grpc::health::v1::HealthCheckRequest());
  grpc::health::v1::HealthCheckResponse health;
  ASSERT_TRUE(watch->Read(&health));
  EXPECT_EQ(health.status(), grpc::health::v1::HealthCheckResponse::SERVING);

  std::atomic<bool> exited{false};
  std::mutex mu;
  std::map<grpc::StatusCode, int> codes;
  std::string unexpected;
  auto robot = [&](int r) {
    auto stub = v1::Odufinder::NewStub(server->NewChannel());
    bool refused = false;
    for (int i = r;; i += 2) {
      v1::RecognizeResponse resp;
      // Robot 1's big frames are still being recognized well after the last call came in.
      grpc::Status s =
          Recognize(*stub, r == 1 ? LargeQuery() : Catalog()[i % Catalog().size()].query, &resp);
      std::lock_guard<std::mutex> lock(mu);
      ++codes[s.error_code()];
      if (!s.ok() && s.error_code() != grpc::UNAVAILABLE && unexpected.empty()) {
        unexpected = std::to_string(s.error_code()) + " " + s.error_message();
      }
      if (s.error_code() != grpc::UNAVAILABLE) continue;
      if (refused) return;  // the call after the exit
      refused = true;
      mu.unlock();
      while (!exited) std::this_thread::sleep_for(5ms);
      mu.lock();
    }
  };
  std::map<grpc::StatusCode, int> persistent_codes;
  std::thread persistent([&] {
    auto stub = v1::Odufinder::NewStub(server->NewChannel());
    for (int i = 0; !exited; ++i) {
      v1::RecognizeResponse resp;
      grpc::Status s = Recognize(*stub, Catalog()[i % Catalog().size()].query, &resp);
      {
        std::lock_guard<std::mutex> lock(mu);
        ++persistent_codes[s.error_code()];
      }
      if (!s.ok()) std::this_thread::sleep_for(50ms);
    }
  });
  std::thread robot0(robot, 0), robot1(robot, 1);
  for (const Clock::time_point until = Clock::now() + 30s; Clock::now() < until;) {
    {
      std::lock_guard<std::mutex> lock(mu);
      if (codes[grpc::OK] > 0) break;
    }
    std::this_thread::sleep_for(1ms);
  }
  const Clock::time_point t0 = Clock::now();
  server->SignalTerm();
  bool saw_not_serving = false;
  while (watch->Read(&health)) {
    if (health.status() == grpc::health::v1::HealthCheckResponse::NOT_SERVING) {
      saw_not_serving = true;
    }
  }
  const grpc::Status watch_end = watch->Finish();
  const double watch_seconds = SecondsSince(t0);
  const int code = server->Wait(15s);
  const double exit_seconds = SecondsSince(t0);
  exited = true;
  robot0.join();
  robot1.join();
  persistent.join();

  std::cout << "exit " << code << " " << exit_seconds << " s after SIGTERM; health watch "
            << (saw_not_serving ? "saw NOT_SERVING" : "ended without NOT_SERVING") << ", ended "
            << watch_end.error_code() << " (" << watch_end.error_message() << ") after "
            << watch_seconds << " s; client codes:";
  for (const auto& [c, n] : codes) std::cout << " " << c << "x" << n;
  std::cout << "; the persistent robot's:";
  for (const auto& [c, n] : persistent_codes) std::cout << " " << c << "x" << n;
  std::cout << "\n";
  EXPECT_EQ(code, 0);
  EXPECT_LT(exit_seconds, 4) << "the exit waited for the drain deadline";
  EXPECT_TRUE(saw_not_serving);
  EXPECT_EQ(watch_end.error_code(), grpc::UNAVAILABLE);
  EXPECT_TRUE(Contains(watch_end.error_message(), "shutting down")) << watch_end.error_message();
  EXPECT_TRUE(unexpected.empty()) << "a call during shutdown failed with " << unexpected;
  for (const auto& [c, n] : persistent_codes) {
    EXPECT_TRUE(c == grpc::OK || c == grpc::UNAVAILABLE || c == grpc::CANCELLED) << c;
  }
  EXPECT_GE(persistent_codes[grpc::UNAVAILABLE], 2);
  EXPECT_GT(codes[grpc::OK], 0);
  EXPECT_GE(codes[grpc::UNAVAILABLE], 4);  // each robot: refused while draining, then after exit
  const std::string log = server->Log();
  EXPECT_TRUE(Contains(log, "SIGTERM: draining"));
  EXPECT_TRUE(Contains(log, "drained in"));
  EXPECT_TRUE(Contains(log, "stopped"));
}

// --- real data -------------------------------------------------------------------------------

struct ManifestEntry {
  std::string path;
  std::string label;
};

std::vector<ManifestEntry> ReadManifest(const std::string& path) {
  std::vector<ManifestEntry> out;
  std::ifstream in(path);
  EXPECT_TRUE(in.good()) << "cannot read " << path;
  const std::string dir = std::filesystem::path(path).parent_path().string();
  std::string line;
  std::getline(in, line);  // header
  while (std::getline(in, line)) {
    const size_t tab = line.find('\t');
    if (line.empty() || tab == std::string::npos) continue;
    out.push_back({dir + "/" + line.substr(0, tab), line.substr(tab + 1)});
  }
  return out;
}

TEST(ServerOnRealData, SmvsDvdRecallAt1) {
  std::optional<std::string> data = DataDir();
  if (!data) GTEST_SKIP() << "real datasets not found (../shared/data or $ODU_DATA)";
  const std::vector<ManifestEntry> catalog = ReadManifest(*data + "/smvs-dvd/catalog.tsv");
  const std::vector<ManifestEntry> queries = ReadManifest(*data + "/smvs-dvd/queries.tsv");
  ASSERT_EQ(catalog.size(), 100u);
  ASSERT_EQ(queries.size(), 100u);

  // The shipped defaults: K=10, L=6, 1500 keypoints, upsampling, 200 calibration queries.
  ServerOptions options;
  options.fast_settings = false;
  ServerProcess server(options);
  ASSERT_TRUE(server.Start());

  const Clock::time_point t0 = Clock::now();
  std::atomic<int> add_failures{0};
  ParallelFor(static_cast<int>(catalog.size()), 2, [&](int i) {
    auto stub = v1::Odufinder::NewStub(server.channel());
    v1::AddViewResponse resp;
    grpc::Status s = AddView(*stub, catalog[i].label, ReadBytes(catalog[i].path),
                             "smvs-" + std::to_string(i), &resp);
    if (!s.ok()) {
      ++add_failures;
      ADD_FAILURE() << catalog[i].path << ": " << s.error_message();
    }
  });
  ASSERT_EQ(add_failures, 0);
  const double add_seconds = SecondsSince(t0);

  RetrainRun run = Retrain(server.stub(), {}, 1800s);
  ASSERT_TRUE(run.status.ok()) << run.status.error_message();
  ASSERT_TRUE(ValidProgress(run.progress, true));
  EXPECT_EQ(run.model().branching(), 10);
  EXPECT_EQ(run.model().levels(), 6);
  EXPECT_EQ(run.model().views(), 100u);

  const Clock::time_point t2 = Clock::now();
  std::atomic<int> right{0}, failures{0};
  std::mutex mu;
  std::vector<std::string> wrong;
  ParallelFor(static_cast<int>(queries.size()), 2, [&](int i) {
    auto stub = v1::Odufinder::NewStub(server.channel());
    v1::RecognizeResponse r;
    grpc::Status s = Recognize(*stub, ReadBytes(queries[i].path), &r);
    if (!s.ok()) {
      ++failures;
      ADD_FAILURE() << queries[i].path << ": " << s.error_message();
      return;
    }
    if (FirstLabel(r) == queries[i].label) {
      ++right;
    } else {
      std::lock_guard<std::mutex> lock(mu);
      wrong.push_back(queries[i].label + " -> \"" + FirstLabel(r) + "\"");
    }
  });
  const double query_seconds = SecondsSince(t2);
  const double recall = static_cast<double>(right) / static_cast<double>(queries.size());
  std::cout << "smvs-dvd through odufinder-server (defaults): recall@1 " << recall << " (" << right
            << "/" << queries.size() << ")\n"
            << "  AddView x100: " << add_seconds << " s; Retrain: " << run.seconds
            << " s; Recognize x100: " << query_seconds << " s (2 client threads)\n"
            << "  model: " << run.model().ShortDebugString() << "\n";
  for (const std::string& w : wrong) std::cout << "  wrong: " << w << "\n";
  EXPECT_EQ(failures, 0);
  EXPECT_GE(recall, 0.97);
  EXPECT_EQ(server.Stop(), 0);
}

}  // namespace
}  // namespace odu::testing
