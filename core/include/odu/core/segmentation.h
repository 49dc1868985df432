// Over-segmentation of keypoints in image space (ODUfinder paper, sec. IV-B and V-C): radius
// region growing groups keypoints into texture "islands", several per object on purpose; each
// island then queries the index on its own, so several objects in one crop and partly hidden
// objects are found.
#pragma once

#include <span>
#include <vector>

#include "absl/status/status.h"
#include "odu/core/features.h"

namespace odu::core {

enum class RadiusFormula {
  // The paper's eq. 1 as printed: r^2 = (r_max^2 - r_min^2) * K * (1 - logsig(x - A)) + r_min^2,
  // x = keypoints in the image, r_min/r_max in pixels.
  kPaperEq1,
  // What the original code computes (../shared/reference/anchors.md b.1): v = (1 - logsig((x - A) *
  // K)) *
  // (r_max - r_min) + r_min, passed to ANN as a *squared* radius, so r = sqrt(v).
  kOriginalCode,
};

struct ClusterOptions {
  RadiusFormula formula = RadiusFormula::kOriginalCode;
  double a = 800;      // A: keypoint count at the sigmoid's midpoint
  double k = 0.02;     // K: slope
  double r_min = 200;  // paper's r_min
  double r_max = 600;  // paper's r_max
  // The formula's radii hold for ~640x480 images ("valid for images of roughly similar
  // sizes"); the radius is scaled by (image diagonal / reference_diagonal). 0 = no scaling.
  double reference_diagonal = 800;
  // A keypoint grows its cluster only with at least this many neighbours within the radius
  // (the original code: more than 3 unassigned neighbours).
  int min_neighbors = 4;
  // S_cluster: smaller clusters are dropped (paper: 20-30).
  int min_cluster_size = 20;
  absl::Status Validate() const;
};

// Radius in pixels of an image with `num_keypoints` keypoints and the given diagonal.
double AdaptiveRadius(int num_keypoints, double image_diagonal, const ClusterOptions& options);

// Clusters of keypoint indices (each ascending), largest first; keypoints in no cluster of at
// least min_cluster_size are left out. O(n) expected with a uniform grid of cell = radius.
// Deterministic. Thread-safe.
std::vector<std::vector<int>> ClusterKeypoints(std::span<const Keypoint> keypoints, double radius,
                                               const ClusterOptions& options);

}  // namespace odu::core
