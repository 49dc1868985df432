// JPEG decoding: DecodeChecked (TurboJPEG, every libjpeg warning an error; input_check.h)
// against cv::imdecode on the same bytes, interleaved, for sizes a robot and a catalog send.
//
//   bench_decode [--rounds 7] [--iterations 20]
//
// Per size: the median over rounds of each decoder's mean time per image, and the ratio
// (ours / cv::imdecode; < 1 = faster). Inputs: opencv-doc's graf1.png scaled and encoded at
// quality 90.
#include <chrono>
#include <cstdio>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "bench_flags.h"
#include "bench_stats.h"
#include "input_check.h"
#include "test_support.h"

namespace {

using Clock = std::chrono::steady_clock;

double MsPerImage(int iterations, const std::function<void()>& decode) {
  const Clock::time_point t0 = Clock::now();
  for (int i = 0; i < iterations; ++i) decode();
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count() / iterations;
}

int Main(int argc, char** argv) {
  CLI::App app("JPEG decoding: DecodeChecked (TurboJPEG) against cv::imdecode");
  int rounds = 7, iterations = 20;
  app.add_option("--rounds", rounds, "repetitions (the median is reported)")
      ->check(CLI::Range(1, 1000));
  app.add_option("--iterations", iterations, "decodes per decoder per round")
      ->check(CLI::Range(1, 100000));
  if (const std::optional<int> code = odu::bench::ParseFlags(app, argc, argv)) return *code;

  const cv::Mat sample = odu::testing::LoadSample("graf1.png");
  std::printf("%-10s %10s %12s %12s %8s\n", "size", "bytes", "ours ms", "imdecode ms", "ratio");
  for (const cv::Size size :
       {cv::Size(160, 120), cv::Size(640, 480), cv::Size(1600, 1200), cv::Size(4000, 3000)}) {
    cv::Mat scaled;
    cv::resize(sample, scaled, size, 0, 0, cv::INTER_CUBIC);
    std::vector<uchar> buf;
    cv::imencode(".jpg", scaled, buf, {cv::IMWRITE_JPEG_QUALITY, 90});
    const std::string jpeg(buf.begin(), buf.end());
    const cv::Mat wrapped(1, static_cast<int>(buf.size()), CV_8UC1, buf.data());
    std::vector<double> ours, theirs, ratios;
    for (int r = 0; r < rounds; ++r) {
      const double a = MsPerImage(iterations, [&] {
        absl::StatusOr<cv::Mat> m = odu::server::DecodeChecked(jpeg, odu::server::ImageLimits{});
        if (!m.ok()) std::abort();
      });
      const double b = MsPerImage(iterations, [&] {
        const cv::Mat m = cv::imdecode(wrapped, cv::IMREAD_COLOR);
        if (m.empty()) std::abort();
      });
      ours.push_back(a);
      theirs.push_back(b);
      ratios.push_back(a / b);
    }
    std::printf("%4dx%-5d %10zu %12.3f %12.3f %8.3f\n", size.width, size.height, jpeg.size(),
                odu::bench::Median(ours), odu::bench::Median(theirs), odu::bench::Median(ratios));
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_decode", [&] { return Main(argc, argv); });
}
