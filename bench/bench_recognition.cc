// Whole recognition of a 640x480 photo divided by SIFT extraction alone, on the same image and
// threads, measured side by side (interleaved), median of the repetitions.
// Usage: bench_recognition [IMAGE] [REPETITIONS] [--extractor opencv|ours]
//   default image: opencv-doc box_in_scene.png resized to 640x480; catalog: opencv-doc samples.
//   --extractor: the model's SIFT (docs/SIFT.md); "SIFT alone" is always cv::SIFT's, so with
//   ours the ratio is whole recognition with our SIFT / cv::SIFT alone (issue 16: <= 0.4).
#include <malloc.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <string>
#include <vector>

#include "bench_flags.h"
#include "odu/core/recognizer.h"
#include "test_support.h"

namespace {

double NowMs() {
  return std::chrono::duration<double, std::milli>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

}  // namespace

int Main(int argc, char** argv) {
  CLI::App app{"bench_recognition: whole recognition / SIFT alone on one photo"};
  std::string image_path;
  int reps = 9;
  app.add_option("image", image_path,
                 "the photo (default: opencv-doc box_in_scene.png resized to 640x480)");
  app.add_option("repetitions", reps, "repetitions after one warm-up (fewer count as 3)")
      ->capture_default_str();
  std::string extractor = "opencv";
  app.add_option("--extractor", extractor, "the model's SIFT: opencv or ours")
      ->check(CLI::IsMember({"opencv", "ours"}))
      ->capture_default_str();
  if (const std::optional<int> exit_code = odu::bench::ParseFlags(app, argc, argv)) {
    return *exit_code;
  }
  reps = std::max(3, reps);
  // Before any thread starts: mallopt's MT-unsafety does not apply.
  mallopt(M_MMAP_THRESHOLD, 32 << 20);   // NOLINT(concurrency-mt-unsafe)
  mallopt(M_TRIM_THRESHOLD, 256 << 20);  // NOLINT(concurrency-mt-unsafe)
  cv::Mat image;
  if (!image_path.empty()) {
    image = cv::imread(image_path, cv::IMREAD_COLOR);
  } else {
    image = cv::imread(odu::testing::OpenCvSamplesDir() + "/box_in_scene.png", cv::IMREAD_COLOR);
    if (!image.empty()) cv::resize(image, image, cv::Size(640, 480), 0, 0, cv::INTER_CUBIC);
  }
  if (image.empty()) {
    std::fprintf(stderr, "cannot read the image\n");
    return 2;
  }
  odu::core::ModelOptions options;  // the shipped defaults
  options.features.extractor =
      extractor == "ours" ? odu::core::kExtractorOurs : odu::core::kExtractorOpenCv;
  odu::core::FeatureOptions opencv_sift = options.features;
  opencv_sift.extractor = odu::core::kExtractorOpenCv;
  std::unique_ptr<odu::core::Model> model =
      odu::testing::BuildSampleModel(odu::testing::SampleCatalog(), options);
  if (model == nullptr) return 2;
  odu::core::RecognizerOptions ropts;
  std::vector<double> sift, whole, ratio, stages[5];
  for (int i = 0; i < reps + 1; ++i) {
    const double t0 = NowMs();
    absl::StatusOr<odu::core::Features> f = odu::core::ExtractFeatures(image, opencv_sift);
    const double t1 = NowMs();
    absl::StatusOr<odu::core::Recognition> r = model->Recognize(image, ropts);
    const double t2 = NowMs();
    if (!f.ok() || !r.ok()) return 1;
    if (i == 0) continue;  // warm-up
    sift.push_back(t1 - t0);
    whole.push_back(t2 - t1);
    ratio.push_back((t2 - t1) / (t1 - t0));
  }
  std::printf("image %dx%d, %d repetitions (after 1 warm-up), catalog %zu views, %u words\n",
              image.cols, image.rows, reps, model->views().size(), model->tree().NumWords());
  std::printf("cv::SIFT alone        median %8.2f ms\n", Median(sift));
  std::printf("whole recognition     median %8.2f ms  (the model's SIFT: %s)\n", Median(whole),
              extractor.c_str());
  std::printf("ratio whole / cv::SIFT median %7.3f  (target <= %s)\n", Median(ratio),
              extractor == "ours" ? "0.4" : "1.15");
  return 0;
}

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_recognition", [&] { return Main(argc, argv); });
}
