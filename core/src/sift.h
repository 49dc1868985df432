// Our own SIFT (Lowe 2004) with OpenCV 4.6's semantics, so that thresholds mean the same and a
// model's options keep their meaning (issue 16, docs/SIFT.md): a doubled first octave by
// bilinear upsampling, 3 scales an octave plus 3 (sigma 1.6, 0.5 assumed in the input), DoG
// extrema over 26 neighbours, sub-pixel refinement (at most 5 steps), contrast and edge tests,
// a 36-bin orientation histogram with peaks >= 0.8 of the highest, a 4x4x8 descriptor with
// trilinear voting, clipped at 0.2, scaled to 512 and rounded as OpenCV does.
//
// Where it differs from cv::SIFT, by design:
//   - with max_keypoints, only the strongest candidates get orientations and descriptors (the
//     same keypoints as describing all and keeping the strongest: the orientations of a
//     candidate share its response);
//   - the pyramid's buffers are kept per thread and reused across calls;
//   - the hot loops (blur, DoG, extrema scan, gradient batches) are compiled for SSE2, AVX2 and
//     AVX-512 and picked at run time (sift.cc).
#pragma once

#include <opencv2/core.hpp>
#include <vector>

#include "absl/status/status.h"

namespace odu::core::internal {

struct SiftOptions {
  double contrast_threshold = 0.04;
  double edge_threshold = 10;
  double sigma = 1.6;
  bool upsample = true;   // the doubled first octave
  int max_keypoints = 0;  // the strongest (response, then y, then x); 0 = all
};

// `gray`: CV_8UC1. Keypoints as cv::SIFT reports them (pixel coordinates of `gray`, size,
// angle in degrees, response, octave packed as OpenCV packs it), strongest first;
// `descriptors`: one CV_32F row of 128 per keypoint, values 0..255 as OpenCV's.
absl::Status DetectAndComputeSift(const cv::Mat& gray, const SiftOptions& options,
                                  std::vector<cv::KeyPoint>* keypoints, cv::Mat* descriptors);

// The SIMD level the kernels were dispatched to on this machine ("avx512f", "avx2" or
// "default"), for benchmarks' reports.
const char* SiftKernelTarget();

}  // namespace odu::core::internal
