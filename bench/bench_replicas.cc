// Replicas on PostgreSQL against one server on SQLite (docs/BENCHMARKS.md, "Replicas"), with
// odu::library::Library in this process (what odufinder-server runs under its gRPC layer) on
// a real PostgreSQL 15 started here (odu_pg_testing) and on SQLite in a temporary folder:
//   (a) AddView latency, SQLite vs PostgreSQL: new views (warped catalog images, the same
//       bytes for both) added alternately to each library; p50 / p99 and the ratio of medians.
//   (b) Recognize latency, SQLite vs PostgreSQL: the same queries alternately; p50 / p99.
//   (c) convergence across 3 libraries on one PostgreSQL database (three replicas' followers):
//       an AddView on one, round-robin, and the time until both others applied it (their
//       applied_change() reaches the add's change); p50 / p99 / max.
//   (d) Recognize calls/s: one library with 2 calling threads vs two libraries on the same
//       PostgreSQL database with one thread each (2 replicas, one machine): the ratio says what
//       replication costs a replica; the gain of N machines is reasoned in the doc.
//   (f) a retrain on one of the 3 libraries of (c): the time from its swap until the other two
//       serve the new model (their followers load it from the database and swap).
//   (e) start-up: Library::Open of the same library (the catalog plus --startup-views copies
//       of its views, written through the Store API) from SQLite and from PostgreSQL, median of
//       --opens.
// Everything on one machine: the database shares the cores with the libraries.
//
// Usage: bench_replicas [--adds=40] [--queries=40] [--converge=60] [--calls=80]
//                       [--startup-views=2000] [--opens=3]
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "bench_flags.h"
#include "odu/library/library.h"
#include "odu/storage/pg_test_server.h"
#include "odu/storage/postgres_store.h"
#include "odu/storage/sqlite_store.h"
#include "test_support.h"

namespace {

using odu::library::Library;
using Clock = std::chrono::steady_clock;

double MsSince(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

// GuardedMain prints it and exits 1, after the stack (and the PostgreSQL server) unwound.
[[noreturn]] void Die(const std::string& message) { throw std::runtime_error(message); }

std::string Jpeg(const cv::Mat& image, int quality) {
  std::vector<uint8_t> buf;
  cv::imencode(".jpg", image, buf, {cv::IMWRITE_JPEG_QUALITY, quality});
  return std::string(buf.begin(), buf.end());
}

std::string Stem(const std::string& name) { return name.substr(0, name.find('.')); }

double Quantile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, static_cast<size_t>(q * static_cast<double>(v.size())))];
}

struct View {
  std::string label;
  std::string jpeg;
  cv::Mat image;
};

odu::library::AddViewParams Params(const View& v, const std::string& request_id) {
  odu::library::AddViewParams p;
  p.label = v.label;
  p.request_id = request_id;
  p.source = "bench";
  p.image_bytes = v.jpeg;
  p.image = v.image;
  return p;
}

std::unique_ptr<odu::storage::Store> OpenStore(const std::string& db) {
  absl::StatusOr<std::unique_ptr<odu::storage::Store>> s = odu::storage::IsPostgresUri(db)
                                                               ? odu::storage::OpenPostgresStore(db)
                                                               : odu::storage::OpenSqliteStore(db);
  if (!s.ok()) Die("open " + db + ": " + std::string(s.status().message()));
  return *std::move(s);
}

std::unique_ptr<Library> OpenLibrary(const std::string& db,
                                     const odu::library::LibraryOptions& options) {
  absl::StatusOr<std::unique_ptr<Library>> lib = Library::Open(OpenStore(db), options, nullptr);
  if (!lib.ok()) Die("Library::Open " + db + ": " + std::string(lib.status().message()));
  return *std::move(lib);
}

// The catalog added to `lib` and one retrain.
void Seed(Library& lib, const std::vector<View>& catalog) {
  for (size_t i = 0; i < catalog.size(); ++i) {
    absl::StatusOr<odu::library::AddViewResult> r =
        lib.AddView(Params(catalog[i], "seed-" + std::to_string(i)));
    if (!r.ok()) Die("seed AddView: " + std::string(r.status().message()));
  }
  absl::StatusOr<std::shared_ptr<odu::library::RetrainJob>> job = lib.StartRetrain({});
  if (!job.ok()) Die("retrain: " + std::string(job.status().message()));
  odu::library::RetrainStatus st;
  while (!(st = (*job)->status()).finished)
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  if (!st.status.ok()) Die("retrain: " + std::string(st.status.message()));
}

double RecognizeMs(const Library& lib, const cv::Mat& query) {
  const Clock::time_point t0 = Clock::now();
  absl::StatusOr<odu::library::RecognizeResult> r = lib.Recognize(query, {}, nullptr);
  if (!r.ok()) Die("Recognize: " + std::string(r.status().message()));
  return MsSince(t0);
}

int Main(int argc, char** argv) {
  CLI::App app{"Replicas on PostgreSQL against SQLite, side by side"};
  int adds = 40, queries = 40, converge = 60, calls = 80, startup_views = 2000, opens = 3;
  app.add_option("--adds", adds, "AddViews per store in (a)")->check(odu::bench::Positive());
  app.add_option("--queries", queries, "Recognizes per store in (b)")
      ->check(odu::bench::Positive());
  app.add_option("--converge", converge, "AddViews timed in (c)")->check(odu::bench::Positive());
  app.add_option("--calls", calls, "Recognizes per configuration in (d)")
      ->check(odu::bench::Positive());
  app.add_option("--startup-views", startup_views, "views added for (e)")
      ->check(odu::bench::Positive());
  app.add_option("--opens", opens, "Library::Open runs per store in (e)")
      ->check(odu::bench::Positive());
  if (const std::optional<int> exit_code = odu::bench::ParseFlags(app, argc, argv)) {
    return *exit_code;
  }

  absl::StatusOr<std::unique_ptr<odu::storage::PostgresTestServer>> pg =
      odu::storage::PostgresTestServer::Start();
  if (!pg.ok()) Die(std::string(pg.status().message()));
  const std::filesystem::path dir =
      std::filesystem::temp_directory_path() / ("odu_bench_replicas_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const std::string sqlite_db = (dir / "library.db").string();
  absl::StatusOr<std::string> pg_db = (*pg)->CreateDatabase();
  if (!pg_db.ok()) Die(std::string(pg_db.status().message()));

  std::vector<View> catalog;
  std::vector<cv::Mat> query_images;
  for (const std::string& name : odu::testing::SampleCatalog()) {
    cv::Mat img = odu::testing::LoadSample(name);
    if (img.empty()) Die("missing sample " + name + " (install opencv-doc)");
    catalog.push_back({Stem(name), Jpeg(img, 95), img});
    query_images.push_back(odu::testing::RandomWarp(img, 4242 + catalog.size()));
  }
  // Views to add in (a) and (c): warped catalog images, as robots add them.
  std::vector<View> extra;
  for (int k = 0; k < std::max(adds, converge); ++k) {
    const View& base = catalog[static_cast<size_t>(k) % catalog.size()];
    cv::Mat w = odu::testing::RandomWarp(base.image, 7000 + k);
    extra.push_back({base.label, Jpeg(w, 90), w});
  }

  odu::library::LibraryOptions options;  // the server's defaults
  options.model = odu::testing::SmallModelOptions();
  options.calibration_queries = 40;
  options.follow_poll_ms = 500;
  std::printf("model: K=%d L=%d, %d keypoints; %zu catalog views; PostgreSQL 15 on 127.0.0.1\n",
              options.model.tree.branching, options.model.tree.levels,
              options.model.features.max_keypoints, catalog.size());

  std::unique_ptr<Library> lite = OpenLibrary(sqlite_db, options);
  std::unique_ptr<Library> post = OpenLibrary(*pg_db, options);
  Seed(*lite, catalog);
  Seed(*post, catalog);

  // (a) AddView, alternating which store goes first.
  std::vector<double> add_lite, add_post;
  for (int k = 0; k < adds; ++k) {
    for (int side = 0; side < 2; ++side) {
      const bool pg_side = (k + side) % 2 == 0;
      Library& lib = pg_side ? *post : *lite;
      const Clock::time_point t0 = Clock::now();
      absl::StatusOr<odu::library::AddViewResult> r =
          lib.AddView(Params(extra[static_cast<size_t>(k)], "a-" + std::to_string(k)));
      if (!r.ok()) Die("AddView: " + std::string(r.status().message()));
      (pg_side ? add_post : add_lite).push_back(MsSince(t0));
    }
  }
  std::printf(
      "(a) AddView ms   SQLite p50 %.1f p99 %.1f | PostgreSQL p50 %.1f p99 %.1f | "
      "ratio of medians %.2f\n",
      Quantile(add_lite, 0.5), Quantile(add_lite, 0.99), Quantile(add_post, 0.5),
      Quantile(add_post, 0.99), Quantile(add_post, 0.5) / Quantile(add_lite, 0.5));

  // (b) Recognize, alternating.
  std::vector<double> rec_lite, rec_post;
  for (int k = 0; k < queries; ++k) {
    const cv::Mat& q = query_images[static_cast<size_t>(k) % query_images.size()];
    if (k % 2 == 0) {
      rec_post.push_back(RecognizeMs(*post, q));
      rec_lite.push_back(RecognizeMs(*lite, q));
    } else {
      rec_lite.push_back(RecognizeMs(*lite, q));
      rec_post.push_back(RecognizeMs(*post, q));
    }
  }
  std::printf(
      "(b) Recognize ms SQLite p50 %.1f p99 %.1f | PostgreSQL p50 %.1f p99 %.1f | "
      "ratio of medians %.2f\n",
      Quantile(rec_lite, 0.5), Quantile(rec_lite, 0.99), Quantile(rec_post, 0.5),
      Quantile(rec_post, 0.99), Quantile(rec_post, 0.5) / Quantile(rec_lite, 0.5));

  // (c) Convergence over 3 replicas of the PostgreSQL library.
  std::vector<std::unique_ptr<Library>> replicas;
  replicas.push_back(std::move(post));
  replicas.push_back(OpenLibrary(*pg_db, options));
  replicas.push_back(OpenLibrary(*pg_db, options));
  std::unique_ptr<odu::storage::Store> log_reader = OpenStore(*pg_db);
  std::vector<double> converged;
  for (int k = 0; k < converge; ++k) {
    Library& writer = *replicas[static_cast<size_t>(k) % 3];
    absl::StatusOr<odu::library::AddViewResult> r =
        writer.AddView(Params(extra[static_cast<size_t>(k)], "c-" + std::to_string(k)));
    const Clock::time_point acked = Clock::now();
    if (!r.ok()) Die("AddView: " + std::string(r.status().message()));
    absl::StatusOr<int64_t> seq = log_reader->LastChange();
    if (!seq.ok()) Die(std::string(seq.status().message()));
    for (;;) {
      bool all = true;
      for (const auto& rep : replicas) all = all && rep->applied_change() >= *seq;
      if (all) break;
      if (MsSince(acked) > 10000) Die("a view did not reach every replica in 10 s");
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
    converged.push_back(MsSince(acked));
    std::this_thread::sleep_for(std::chrono::milliseconds(20));  // spread the adds out
  }
  std::printf(
      "(c) convergence over 3 replicas (AddView acknowledged -> applied by the other "
      "two), ms: p50 %.1f p99 %.1f max %.1f (%d adds)\n",
      Quantile(converged, 0.5), Quantile(converged, 0.99),
      *std::max_element(converged.begin(), converged.end()), converge);

  // (d) calls/s: 1 replica x 2 threads vs 2 replicas x 1 thread.
  auto throughput = [&](const std::vector<Library*>& per_thread) {
    std::atomic<int> next{0};
    const Clock::time_point t0 = Clock::now();
    std::vector<std::thread> threads;
    threads.reserve(per_thread.size());
    for (Library* lib : per_thread) {
      threads.emplace_back([&, lib] {
        for (int k; (k = next++) < calls;) {
          RecognizeMs(*lib, query_images[static_cast<size_t>(k) % query_images.size()]);
        }
      });
    }
    for (std::thread& t : threads) t.join();
    return calls / (MsSince(t0) / 1000);
  };
  std::vector<double> one, two;
  for (int round = 0; round < 3; ++round) {
    one.push_back(throughput({replicas[0].get(), replicas[0].get()}));
    two.push_back(throughput({replicas[0].get(), replicas[1].get()}));
  }
  std::printf(
      "(d) Recognize calls/s on this machine (2 threads): 1 replica %.1f | 2 replicas "
      "%.1f | ratio %.2f (medians of 3 rounds)\n",
      Quantile(one, 0.5), Quantile(two, 0.5), Quantile(two, 0.5) / Quantile(one, 0.5));

  // (f) a retrain on one replica: from its swap until the other two serve the new model.
  {
    const int64_t old_version = replicas[0]->model_version();
    absl::StatusOr<std::shared_ptr<odu::library::RetrainJob>> job = replicas[0]->StartRetrain({});
    if (!job.ok()) Die("retrain: " + std::string(job.status().message()));
    while (replicas[0]->model_version() == old_version) {
      if ((*job)->status().finished && !(*job)->status().status.ok()) {
        Die("retrain: " + std::string((*job)->status().status.message()));
      }
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
    const Clock::time_point swapped = Clock::now();
    const int64_t version = replicas[0]->model_version();
    std::vector<double> lag(3, -1);
    for (bool all = false; !all;) {
      all = true;
      for (size_t r = 1; r < 3; ++r) {
        if (lag[r] < 0 && replicas[r]->model_version() == version) lag[r] = MsSince(swapped);
        all = all && lag[r] >= 0;
      }
      if (MsSince(swapped) > 60000) Die("the new model did not reach every replica in 60 s");
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
    while (!(*job)->status().finished) std::this_thread::sleep_for(std::chrono::milliseconds(5));
    std::printf(
        "(f) retrain on one replica (%llu views): the other two serve model %lld %.1f and %.1f "
        "ms after its swap\n",
        static_cast<unsigned long long>((*job)->status().model.views),
        static_cast<long long>(version), lag[1], lag[2]);
  }
  replicas.clear();

  // (e) start-up with more views, written through the Store API (features and words copied from
  // the seeded views, new request ids), then Library::Open from each store.
  for (const std::string& db : {sqlite_db, *pg_db}) {
    std::unique_ptr<odu::storage::Store> store = OpenStore(db);
    absl::StatusOr<std::optional<odu::storage::ModelRecord>> active = store->LoadActiveModel();
    if (!active.ok() || !active->has_value()) Die("no active model in " + db);
    absl::StatusOr<std::vector<odu::storage::ObjectRecord>> objects = store->ListObjects();
    if (!objects.ok()) Die(std::string(objects.status().message()));
    std::vector<odu::storage::NewView> templates;
    const uint64_t hash = options.model.features.Hash();
    for (const odu::storage::ObjectRecord& o : *objects) {
      absl::StatusOr<std::vector<odu::storage::ViewRecord>> views = store->ListViews(o.id);
      if (!views.ok() || views->empty()) continue;
      const odu::storage::ViewRecord& v = views->front();
      absl::StatusOr<odu::core::Features> f = store->LoadFeatures(v.id, hash);
      absl::StatusOr<std::vector<uint32_t>> w = store->LoadWords((*active)->id, v.id);
      if (!f.ok() || !w.ok()) continue;
      odu::storage::NewView nv;
      nv.label = v.label;
      nv.source = "bench";
      nv.image = "not read at start-up";
      nv.feature_hash = hash;
      nv.features = *std::move(f);
      nv.model_id = (*active)->id;
      nv.words = *std::move(w);
      templates.push_back(std::move(nv));
    }
    if (templates.empty()) Die("no view to copy in " + db);
    for (int k = 0; k < startup_views; ++k) {
      odu::storage::NewView nv = templates[static_cast<size_t>(k) % templates.size()];
      nv.request_id = "e-" + std::to_string(k);
      if (absl::StatusOr<odu::storage::AddViewResult> r = store->AddView(nv); !r.ok()) {
        Die("AddView: " + std::string(r.status().message()));
      }
    }
  }
  // The same number of views in both (the PostgreSQL one also got (c)'s adds).
  {
    std::unique_ptr<odu::storage::Store> a = OpenStore(sqlite_db);
    std::unique_ptr<odu::storage::Store> b = OpenStore(*pg_db);
    const uint64_t na = *a->CountViews();
    const uint64_t nb = *b->CountViews();
    for (uint64_t k = std::min(na, nb); k < std::max(na, nb); ++k) {
      odu::storage::Store& fewer = na < nb ? *a : *b;
      odu::storage::NewView nv;
      nv.label = "filler";
      nv.request_id = "f-" + std::to_string(k);
      nv.source = "bench";
      nv.feature_hash = options.model.features.Hash();
      nv.features.image_width = 1;
      nv.features.image_height = 1;
      if (absl::StatusOr<odu::storage::AddViewResult> r = fewer.AddView(nv); !r.ok()) {
        Die("AddView: " + std::string(r.status().message()));
      }
    }
  }
  std::vector<double> open_lite, open_post;
  for (int k = 0; k < opens; ++k) {
    for (const bool pg_side : {k % 2 == 0, k % 2 != 0}) {
      const Clock::time_point t0 = Clock::now();
      std::unique_ptr<Library> lib = OpenLibrary(pg_side ? *pg_db : sqlite_db, options);
      (pg_side ? open_post : open_lite).push_back(MsSince(t0));
    }
  }
  std::printf(
      "(e) start-up (Library::Open) with %llu views each, ms: SQLite %.0f | PostgreSQL "
      "%.0f | ratio %.2f (medians of %d)\n",
      static_cast<unsigned long long>(*OpenStore(*pg_db)->CountViews()), Quantile(open_lite, 0.5),
      Quantile(open_post, 0.5), Quantile(open_post, 0.5) / Quantile(open_lite, 0.5), opens);
  lite.reset();
  std::error_code ec;
  std::filesystem::remove_all(dir, ec);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_replicas", [&] { return Main(argc, argv); });
}
