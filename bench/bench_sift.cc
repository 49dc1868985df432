// Our SIFT (core/src/sift.h) against cv::SIFT on the same images and options (first-octave
// upsampling on, the 1500 strongest keypoints, contrast 0.04, edge 10): speed as ratios
// measured side by side in one run, the order alternating, the median over rounds and
// images; and quality on pairs with known homographies.
//
//   bench_sift [--rounds 7] [--iterations 3] [--json OUT] [--profile N] [--compare IMAGE...]
//
// Speed: speedup = cv::SIFT's time / ours on the same image, at 640x480 and 1024x768 (opencv-
// doc's graf1, graf3, box_in_scene, scaled), cv::SIFT on 1 thread (cv::setNumThreads(1)); and
// at 640x480 with OpenCV on 2 threads. Quality on graf1 -> graf3 (H1to3p.xml) and on 6
// perspective warps of graf1 and box_in_scene made here: repeatability (of the keypoints of the
// first image that land inside the second, the fraction with a keypoint of the second within
// 1.5 px of where H puts them, over the smaller of the two counts) and matching score (the
// fraction whose nearest descriptor in the second image, passing Lowe's 0.8 ratio, lies within
// 3 px of there).
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/core/utility.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <string>
#include <vector>

#include "bench_flags.h"
#include "bench_stats.h"
#include "sift.h"
#include "sift_agreement.h"
#include "test_support.h"

namespace {

using Clock = std::chrono::steady_clock;
namespace sift = odu::core::internal;

constexpr int kKeypoints = 1500;

struct Extracted {
  std::vector<cv::KeyPoint> keypoints;
  cv::Mat descriptors;  // CV_32F
};

Extracted Ours(const cv::Mat& gray) {
  Extracted e;
  sift::SiftOptions o;
  o.max_keypoints = kKeypoints;
  if (!sift::DetectAndComputeSift(gray, o, &e.keypoints, &e.descriptors).ok()) std::abort();
  return e;
}

Extracted Theirs(const cv::Mat& gray) {
  Extracted e;
  cv::SIFT::create(kKeypoints, 3, 0.04, 10, 1.6)
      ->detectAndCompute(gray, cv::noArray(), e.keypoints, e.descriptors);
  return e;
}

double MsPerImage(int iterations, const cv::Mat& gray, Extracted (*extract)(const cv::Mat&)) {
  const Clock::time_point t0 = Clock::now();
  size_t n = 0;
  for (int i = 0; i < iterations; ++i) n += extract(gray).keypoints.size();
  if (n == 0) std::abort();
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count() / iterations;
}

cv::Mat Gray(const std::string& name) {
  cv::Mat img = odu::testing::LoadSample(name), gray;
  if (img.channels() == 1) return img;
  cv::cvtColor(img, gray, cv::COLOR_BGR2GRAY);
  return gray;
}

struct Speed {
  double ours_ms, theirs_ms, speedup;
};

// Median over rounds and images of theirs / ours, each round's order swapped.
Speed Measure(const std::vector<cv::Mat>& images, cv::Size size, int rounds, int iterations) {
  std::vector<double> ours, theirs, ratios;
  for (const cv::Mat& img : images) {
    cv::Mat scaled;
    cv::resize(img, scaled, size, 0, 0, cv::INTER_AREA);
    (void)Ours(scaled);  // warm both (buffers, pages)
    (void)Theirs(scaled);
    for (int r = 0; r < rounds; ++r) {
      double a, b;
      if (r % 2 == 0) {
        a = MsPerImage(iterations, scaled, Ours);
        b = MsPerImage(iterations, scaled, Theirs);
      } else {
        b = MsPerImage(iterations, scaled, Theirs);
        a = MsPerImage(iterations, scaled, Ours);
      }
      ours.push_back(a);
      theirs.push_back(b);
      ratios.push_back(b / a);
    }
  }
  return {odu::bench::Median(ours), odu::bench::Median(theirs), odu::bench::Median(ratios)};
}

cv::Point2f Project(const cv::Matx33d& H, cv::Point2f p) {
  const cv::Vec3d q = H * cv::Vec3d(p.x, p.y, 1);
  return {static_cast<float>(q[0] / q[2]), static_cast<float>(q[1] / q[2])};
}

bool Inside(cv::Point2f p, cv::Size s) {
  return p.x >= 0 && p.y >= 0 && p.x < static_cast<float>(s.width) &&
         p.y < static_cast<float>(s.height);
}

struct Quality {
  double repeatability, matching_score;
};

Quality Score(const Extracted& a, cv::Size size_a, const Extracted& b, cv::Size size_b,
              const cv::Matx33d& H) {
  const cv::Matx33d Hinv = H.inv();
  std::vector<int> common_a;
  size_t common_b = 0;
  for (size_t i = 0; i < a.keypoints.size(); ++i) {
    if (Inside(Project(H, a.keypoints[i].pt), size_b)) common_a.push_back(static_cast<int>(i));
  }
  for (const cv::KeyPoint& k : b.keypoints) common_b += Inside(Project(Hinv, k.pt), size_a);
  const double denom = static_cast<double>(std::min(common_a.size(), common_b));
  if (denom == 0) return {0, 0};
  size_t repeated = 0, correct = 0;
  for (int i : common_a) {
    const cv::Point2f p = Project(H, a.keypoints[i].pt);
    double nearest = 1e30;
    for (const cv::KeyPoint& k : b.keypoints) {
      nearest = std::min(nearest, static_cast<double>(cv::norm(k.pt - p)));
    }
    repeated += nearest <= 1.5;
    double d1 = 1e30, d2 = 1e30;
    int best = -1;
    for (int j = 0; j < b.descriptors.rows; ++j) {
      const double d = cv::norm(a.descriptors.row(i), b.descriptors.row(j), cv::NORM_L2SQR);
      if (d < d1) {
        d2 = d1;
        d1 = d;
        best = j;
      } else if (d < d2) {
        d2 = d;
      }
    }
    if (best >= 0 && d1 < 0.64 * d2 && cv::norm(b.keypoints[best].pt - p) <= 3.0) ++correct;
  }
  return {static_cast<double>(repeated) / denom, static_cast<double>(correct) / denom};
}

struct Pair {
  std::string name;
  cv::Mat a, b;
  cv::Matx33d H;  // a -> b
};

std::vector<Pair> Pairs() {
  std::vector<Pair> pairs;
  cv::Mat H13;
  cv::FileStorage fs(odu::testing::OpenCvSamplesDir() + "/H1to3p.xml", cv::FileStorage::READ);
  fs["H13"] >> H13;
  if (H13.empty()) std::abort();
  pairs.push_back({"graf1->graf3", Gray("graf1.png"), Gray("graf3.png"), cv::Matx33d(H13)});
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> u(-0.15, 0.15);
  for (const char* name : {"graf1.png", "box_in_scene.png"}) {
    const cv::Mat img = Gray(name);
    for (int w = 0; w < 3; ++w) {
      const float cw = static_cast<float>(img.cols), ch = static_cast<float>(img.rows);
      const cv::Point2f src[4] = {{0, 0}, {cw, 0}, {cw, ch}, {0, ch}};
      cv::Point2f dst[4];
      for (int i = 0; i < 4; ++i) {
        dst[i] =
            src[i] + cv::Point2f(static_cast<float>(u(rng) * cw), static_cast<float>(u(rng) * ch));
      }
      const cv::Mat H = cv::getPerspectiveTransform(src, dst);
      cv::Mat warped;
      cv::warpPerspective(img, warped, H, img.size(), cv::INTER_LINEAR, cv::BORDER_CONSTANT);
      pairs.push_back(
          {std::string(name) + " warp " + std::to_string(w), img, warped, cv::Matx33d(H)});
    }
  }
  return pairs;
}

// Per image: our keypoints against cv::SIFT's on it (both all keypoints, upsampling on): the
// counts, the fraction of OpenCV's found by ours at the same place (0.05 px), size (1 %) and
// angle (1 degree), and the mean distance of the paired descriptors / 512.
int Compare(const std::vector<std::string>& paths) {
  std::printf("%8s %8s %8s %8s  %s\n", "ours", "opencv", "found", "desc", "image");
  for (const std::string& path : paths) {
    const cv::Mat gray = cv::imread(path, cv::IMREAD_GRAYSCALE);
    if (gray.empty()) {
      std::fprintf(stderr, "bench_sift: cannot read %s\n", path.c_str());
      return 1;
    }
    const absl::StatusOr<odu::testing::SiftAgreement> a = odu::testing::CompareSiftWithOpenCv(gray);
    if (!a.ok()) {
      std::fprintf(stderr, "bench_sift: %s\n", std::string(a.status().message()).c_str());
      return 1;
    }
    std::printf(
        "%8zu %8zu %8.4f %8.4f  %s %dx%d\n", a->ours, a->theirs,
        a->theirs == 0 ? 1.0 : static_cast<double>(a->found) / static_cast<double>(a->theirs),
        a->descriptor_error, path.c_str(), gray.cols, gray.rows);
  }
  return 0;
}

int Main(int argc, char** argv) {
  CLI::App app("Our SIFT against cv::SIFT: speed (ratios in one run) and quality");
  int rounds = 7, iterations = 3;
  std::string json_out;
  app.add_option("--rounds", rounds, "repetitions per image (the median is reported)")
      ->check(CLI::Range(1, 1000));
  app.add_option("--iterations", iterations, "extractions per extractor per round")
      ->check(CLI::Range(1, 1000));
  app.add_option("--json", json_out, "also write the figures to this JSON file");
  int profile = 0;
  app.add_option("--profile", profile,
                 "only run our SIFT this many times on graf1 at 640x480, one thread (for perf "
                 "record)")
      ->check(CLI::Range(0, 100000));
  std::vector<std::string> compare;
  app.add_option("--compare", compare,
                 "only compare our keypoints and descriptors with cv::SIFT's on these images");
  if (const std::optional<int> code = odu::bench::ParseFlags(app, argc, argv)) return *code;
  if (!compare.empty()) return Compare(compare);
  if (profile > 0) {
    cv::setNumThreads(1);  // one thread, as the speedups without "2threads" are measured
    cv::Mat scaled;
    cv::resize(Gray("graf1.png"), scaled, cv::Size(640, 480), 0, 0, cv::INTER_AREA);
    std::printf("%.2f ms per image\n", MsPerImage(profile, scaled, Ours));
    return 0;
  }

  std::printf("our kernels: %s\n", sift::SiftKernelTarget());
  const std::vector<cv::Mat> images = {Gray("graf1.png"), Gray("graf3.png"),
                                       Gray("box_in_scene.png")};
  nlohmann::json out;
  std::printf("%-22s %10s %12s %9s\n", "size, OpenCV threads", "ours ms", "cv::SIFT ms", "speedup");
  for (const auto& [size, threads, key] :
       {std::tuple{cv::Size(640, 480), 1, "speedup_640"},
        std::tuple{cv::Size(1024, 768), 1, "speedup_1024"},
        std::tuple{cv::Size(640, 480), 2, "speedup_640_2threads"}}) {
    cv::setNumThreads(threads);
    const Speed s = Measure(images, size, rounds, iterations);
    std::printf("%4dx%-4d %d %12s %10.2f %12.2f %9.2f\n", size.width, size.height, threads, "",
                s.ours_ms, s.theirs_ms, s.speedup);
    out[key] = s.speedup;
  }
  cv::setNumThreads(1);
  std::printf("\n%-24s %12s %12s %12s %12s\n", "pair", "repeat ours", "repeat cv", "match ours",
              "match cv");
  double rep_ours = 0, rep_cv = 0, ms_ours = 0, ms_cv = 0;
  const std::vector<Pair> pairs = Pairs();
  for (const Pair& p : pairs) {
    const Quality q1 = Score(Ours(p.a), p.a.size(), Ours(p.b), p.b.size(), p.H);
    const Quality q2 = Score(Theirs(p.a), p.a.size(), Theirs(p.b), p.b.size(), p.H);
    std::printf("%-24s %12.3f %12.3f %12.3f %12.3f\n", p.name.c_str(), q1.repeatability,
                q2.repeatability, q1.matching_score, q2.matching_score);
    rep_ours += q1.repeatability / static_cast<double>(pairs.size());
    rep_cv += q2.repeatability / static_cast<double>(pairs.size());
    ms_ours += q1.matching_score / static_cast<double>(pairs.size());
    ms_cv += q2.matching_score / static_cast<double>(pairs.size());
  }
  std::printf("%-24s %12.3f %12.3f %12.3f %12.3f\n", "mean", rep_ours, rep_cv, ms_ours, ms_cv);
  out["repeatability_ours"] = rep_ours;
  out["repeatability_opencv"] = rep_cv;
  out["matching_score_ours"] = ms_ours;
  out["matching_score_opencv"] = ms_cv;
  out["kernels"] = sift::SiftKernelTarget();
  if (!json_out.empty()) {
    std::ofstream f(json_out);
    f << out.dump(2) << "\n";
    if (!f) {
      std::fprintf(stderr, "bench_sift: cannot write %s\n", json_out.c_str());
      return 1;
    }
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_sift", [&] { return Main(argc, argv); });
}
