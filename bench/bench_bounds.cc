// One view's feature extraction at the edges of what a retrain may ask for
// (server/library/include/odu/library/library.h, RetrainBounds; docs/SECURITY.md): a retrain
// checks for cancellation before each view's features, so the longest single extraction is how
// late a cancel can take effect in that phase. Each row: the options, the median seconds of
// `--repeats` extractions of a 4000x3000 photo-like image (an opencv-doc sample scaled up), and
// the process's peak RSS growth over the row. Then the cancel latency: a library of three such
// views (SQLite in --dir), a retrain whose feature options are at the bounds (so every view is
// re-extracted), CancelRetrain 0.5 s into its features phase, and the time from the cancel to
// the retrain's end, median of --repeats.
//
// Usage: bench_bounds [--repeats=3] [--image=baboon.jpg] [--dir=/tmp]
#include <sys/resource.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <opencv2/core/utility.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <thread>
#include <vector>

#include "bench_flags.h"
#include "bench_stats.h"
#include "odu/core/features.h"
#include "odu/library/library.h"
#include "odu/storage/sqlite_store.h"
#include "test_support.h"

namespace {

long PeakRssKb() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss;
}

int Main(int argc, char** argv) {
  int repeats = 3;
  std::string image = "baboon.jpg";
  std::string dir = "/tmp";
  CLI::App app{"bench_bounds: one view's SIFT at the retrain bounds"};
  app.add_option("--repeats", repeats)->capture_default_str();
  app.add_option("--image", image, "opencv-doc sample, scaled to 4000x3000")->capture_default_str();
  app.add_option("--dir", dir, "temporary folder for the cancel-latency library")
      ->capture_default_str();
  if (std::optional<int> exit = odu::bench::ParseFlags(app, argc, argv)) return *exit;
  cv::setNumThreads(1);  // a retrain's extraction runs on one thread per view
  cv::Mat big;
  cv::resize(odu::testing::LoadSample(image), big, cv::Size(4000, 3000), 0, 0, cv::INTER_CUBIC);
  cv::Mat small;
  cv::resize(big, small, cv::Size(160, 120), 0, 0, cv::INTER_AREA);
  using B = odu::library::RetrainBounds;
  struct Row {
    const char* what;
    const cv::Mat* img;
    int max_side, min_side, keypoints;
    bool upsample;
  };
  const odu::core::FeatureOptions defaults;
  const std::vector<Row> rows = {
      {"defaults, 4000x3000 view", &big, defaults.max_image_side, defaults.min_image_side,
       defaults.max_keypoints, defaults.upsample_first_octave},
      {"max_image_side at the bound, upsampled", &big, B::kMaxImageSide, 0, B::kMaxKeypoints, true},
      {"min_image_side at the bound, 160x120 view", &small, B::kMaxImageSide, B::kMaxMinImageSide,
       B::kMaxKeypoints, true},
  };
  std::printf("bench_bounds: %d repeats, OpenCV 1 thread\n", repeats);
  for (const Row& r : rows) {
    odu::core::FeatureOptions o;
    o.max_image_side = r.max_side;
    o.min_image_side = r.min_side;
    o.max_keypoints = r.keypoints;
    o.upsample_first_octave = r.upsample;
    const long rss0 = PeakRssKb();
    std::vector<double> s;
    int n = 0;
    for (int i = 0; i < repeats; ++i) {
      const auto t0 = std::chrono::steady_clock::now();
      absl::StatusOr<odu::core::Features> f = odu::core::ExtractFeatures(*r.img, o);
      s.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
      if (f.ok()) n = f->size();
    }
    std::printf(
        "%-44s max %d min %d keypoints %d upsample %d: %.2f s, %d features, peak RSS "
        "+%ld MB\n",
        r.what, r.max_side, r.min_side, r.keypoints, r.upsample ? 1 : 0, odu::bench::Median(s), n,
        (PeakRssKb() - rss0) / 1024);
  }

  // Cancel latency.
  const std::string db_dir = dir + "/bench_bounds_" + std::to_string(getpid());
  std::filesystem::create_directories(db_dir);
  absl::StatusOr<std::unique_ptr<odu::storage::Store>> store =
      odu::storage::OpenSqliteStore(db_dir + "/library.db");
  if (!store.ok()) return std::fprintf(stderr, "%s\n", store.status().ToString().c_str()), 1;
  odu::library::LibraryOptions lo;
  lo.calibration_queries = 0;
  absl::StatusOr<std::unique_ptr<odu::library::Library>> lib =
      odu::library::Library::Open(*std::move(store), lo, nullptr);
  if (!lib.ok()) return std::fprintf(stderr, "%s\n", lib.status().ToString().c_str()), 1;
  std::vector<uint8_t> jpeg;
  cv::imencode(".jpg", big, jpeg, {cv::IMWRITE_JPEG_QUALITY, 90});
  for (int i = 0; i < 3; ++i) {
    odu::library::AddViewParams p;
    p.label = "view" + std::to_string(i);
    p.request_id = "r" + std::to_string(i);
    p.image_bytes = std::string(jpeg.begin(), jpeg.end());
    p.image = big;
    if (!(*lib)->AddView(p).ok()) return 1;
  }
  std::vector<double> latency;
  for (int i = 0; i < repeats; ++i) {
    odu::library::RetrainParams rp;
    rp.change = [i](odu::core::ModelOptions& o) {
      o.features.max_image_side = B::kMaxImageSide;
      o.features.max_keypoints = B::kMaxKeypoints - i;  // a new feature hash every round
      o.features.upsample_first_octave = true;
      return absl::OkStatus();
    };
    absl::StatusOr<std::shared_ptr<odu::library::RetrainJob>> job = (*lib)->StartRetrain(rp);
    if (!job.ok()) return std::fprintf(stderr, "%s\n", job.status().ToString().c_str()), 1;
    std::this_thread::sleep_for(std::chrono::milliseconds(500));
    const std::string phase = (*job)->status().phase;
    const auto t0 = std::chrono::steady_clock::now();
    (*lib)->CancelRetrain();
    while (!(*job)->status().finished) std::this_thread::sleep_for(std::chrono::milliseconds(1));
    latency.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    if (phase != odu::library::kPhaseFeatures) {
      std::printf("(cancel came in phase %s, not features)\n", phase.c_str());
    }
  }
  std::printf(
      "cancel 0.5 s into the features phase at the bounds: the retrain ended %.3f s "
      "after CancelRetrain (median of %d)\n",
      odu::bench::Median(latency), repeats);
  lib->reset();
  std::filesystem::remove_all(db_dir);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_bounds", [&] { return Main(argc, argv); });
}
