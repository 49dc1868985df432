// SIFT feature extraction (Lowe 2004) through OpenCV, with the knobs that matter for speed and
// for small catalog thumbnails. Descriptors are 128 x uint8 rows: plain SIFT as OpenCV rounds
// it, or RootSIFT (Arandjelovic & Zisserman 2012) scaled by 255, so that every later stage
// (vocabulary tree, verification, storage) works on one compact type.
#pragma once

#include <cstdint>
#include <functional>
#include <opencv2/core.hpp>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"

namespace odu::core {

inline constexpr int kDescriptorSize = 128;
inline constexpr int kExtractorOpenCv = 0;  // FeatureOptions::extractor
inline constexpr int kExtractorOurs = 1;

struct Keypoint {
  float x = 0;  // pixels in the image given to Extract (full resolution)
  float y = 0;
  float scale = 0;     // keypoint diameter in the same pixels (cv::KeyPoint::size)
  float angle = 0;     // degrees in [0, 360)
  float response = 0;  // DoG response; higher is stronger
};

struct Features {
  std::vector<Keypoint> keypoints;
  // keypoints.size() x 128, CV_8UC1, row i belongs to keypoints[i].
  cv::Mat descriptors;
  int image_width = 0;  // size of the image given to Extract
  int image_height = 0;
  size_t size() const { return keypoints.size(); }
};

struct FeatureOptions {
  // Longer image side after downscaling, in pixels (0 = never downscale). Phone photos come at
  // 1600x1200 to 3648x2736 and SIFT time grows with pixels; keypoints are reported in the
  // coordinates of the original image.
  int max_image_side = 1024;
  // Smaller images are upscaled (cubic) until their longer side reaches this (0 = never).
  // Web thumbnails (~200 px) give too few keypoints otherwise
  // (../shared/reference/performance-notes.md).
  int min_image_side = 400;
  // OpenCV always doubles the image for the first octave; turning this off runs SIFT on a
  // half-size copy instead, which yields the same octaves but the doubled one (about 4x faster).
  bool upsample_first_octave = true;
  double contrast_threshold = 0.04;  // cv::SIFT contrastThreshold (default 0.04)
  double edge_threshold = 10;        // cv::SIFT edgeThreshold (default 10)
  int max_keypoints = 1500;          // strongest by response; 0 = all
  bool root_sift = true;             // RootSIFT instead of plain SIFT
  // Which SIFT: kExtractorOpenCv (cv::SIFT) or kExtractorOurs (core/src/sift.cc, docs/SIFT.md),
  // the same keypoints and descriptors by the same definitions, made faster.
  int extractor = 0;

  absl::Status Validate() const;
  // A stable 64-bit hash of every field above (FNV-1a over a canonical encoding). Models store
  // it so that descriptors made with other settings are refused.
  uint64_t Hash() const;
};

// Extracts SIFT keypoints and descriptors from an 8-bit grayscale or BGR image.
// Thread safety: safe to call concurrently (no shared state).
absl::StatusOr<Features> ExtractFeatures(const cv::Mat& image, const FeatureOptions& options);

// ExtractFeatures on a thread of its own while the calling thread polls `cancelled` every
// 20 ms: CANCELLED within that once it returns true, however long SIFT takes on the image (a
// retrain's cancel must not wait for the view in hand: 2.65 s at the retrain bounds, docs/
// BENCHMARKS.md). The helper is then handed over in `*abandoned` (which must not be null): it
// finishes on its own (it holds its own reference to the image and owns its result), and the
// caller joins it before the process or anything it outlives ends. RESOURCE_EXHAUSTED when no
// thread can be started.
absl::StatusOr<Features> ExtractFeaturesCancellable(const cv::Mat& image,
                                                    const FeatureOptions& options,
                                                    const std::function<bool()>& cancelled,
                                                    std::thread* abandoned);

// Decodes an encoded image (JPEG, PNG, ...) to 8-bit BGR; INVALID_ARGUMENT when it is not one.
absl::StatusOr<cv::Mat> DecodeImage(const std::vector<uint8_t>& bytes);

}  // namespace odu::core
