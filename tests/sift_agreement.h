// Our SIFT (core/src/sift.h) against cv::SIFT on one image, all keypoints of each with the
// first octave doubled: each of OpenCV's keypoints paired with ours at the same position
// (0.05 px), size (1 %) and angle (1 degree), and the descriptors of the pairs compared. For
// sift_test and bench_sift --compare (header only: both include core/src).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <numeric>
#include <opencv2/core.hpp>
#include <opencv2/features2d.hpp>
#include <vector>

#include "absl/status/statusor.h"
#include "sift.h"

namespace odu::testing {

struct SiftAgreement {
  size_t ours = 0, theirs = 0;
  size_t found = 0;             // of theirs, with a keypoint of ours at the same place
  double descriptor_error = 0;  // mean L2 distance of the found pairs' descriptors / 512
};

inline absl::StatusOr<SiftAgreement> CompareSiftWithOpenCv(const cv::Mat& gray) {
  std::vector<cv::KeyPoint> theirs, ours;
  cv::Mat dt, dours;
  cv::SIFT::create(0, 3, 0.04, 10, 1.6)->detectAndCompute(gray, cv::noArray(), theirs, dt);
  if (absl::Status s =
          core::internal::DetectAndComputeSift(gray, core::internal::SiftOptions(), &ours, &dours);
      !s.ok()) {
    return s;
  }
  SiftAgreement a;
  a.ours = ours.size();
  a.theirs = theirs.size();
  std::vector<int> order(ours.size());
  std::iota(order.begin(), order.end(), 0);
  std::sort(order.begin(), order.end(), [&](int x, int y) { return ours[x].pt.x < ours[y].pt.x; });
  double err = 0;
  for (size_t i = 0; i < theirs.size(); ++i) {
    const cv::KeyPoint& t = theirs[i];
    auto lo = std::lower_bound(order.begin(), order.end(), t.pt.x - 0.05f,
                               [&](int k, float x) { return ours[k].pt.x < x; });
    for (auto it = lo; it != order.end() && ours[*it].pt.x <= t.pt.x + 0.05f; ++it) {
      const cv::KeyPoint& k = ours[*it];
      double da = std::fabs(k.angle - t.angle);
      da = std::min(da, 360 - da);
      if (std::fabs(k.pt.y - t.pt.y) <= 0.05f && std::fabs(k.size - t.size) <= 0.01f * t.size &&
          da <= 1.0) {
        ++a.found;
        err += cv::norm(dt.row(static_cast<int>(i)), dours.row(*it), cv::NORM_L2) / 512;
        break;
      }
    }
  }
  a.descriptor_error = a.found ? err / static_cast<double>(a.found) : 0;
  return a;
}

}  // namespace odu::testing
