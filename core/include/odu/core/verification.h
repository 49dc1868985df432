// Geometric verification (beyond the paper; cf. Philbin et al. 2007, Pastec, find-object):
// descriptor matches between the query and one catalog view with Lowe's ratio test, then a
// RANSAC homography. The inlier count re-ranks candidates and gates "unknown"; the view's
// outline projected into the query is the object's box.
//
// Matching is restricted by the vocabulary tree: a query feature is compared only with the
// view's features under the same tree node at `match_depth` (K^depth groups), so verifying one
// view costs about N_query * N_view / K^depth distance computations instead of N_query * N_view.
#pragma once

#include <array>
#include <opencv2/core.hpp>
#include <span>
#include <vector>

#include "absl/status/status.h"
#include "odu/core/features.h"
#include "odu/core/vocabulary_tree.h"

namespace odu::core {

struct VerificationOptions {
  double ratio = 0.85;  // Lowe's ratio (distance best / second best)
  // A lone candidate in its tree node (no second best) is kept when its distance is below
  // this, in descriptor units (RootSIFT and SIFT bytes both have norm ~255..512).
  double max_lone_distance = 110;
  int match_depth = 2;  // tree depth of the candidate groups (clamped to the tree)
  // RANSAC reprojection threshold as a fraction of the query image's diagonal.
  double ransac_threshold = 0.006;
  int ransac_iterations = 1000;
  // Keep only matches whose orientation difference is within +-15 degrees of the dominant one
  // (in-plane rotation is common to one rigid object).
  bool orientation_filter = true;
  int min_inliers = 12;  // fewer inliers: the view is not verified
  absl::Status Validate() const;
};

// Features and words of one side of a verification.
struct FeatureSet {
  std::span<const Keypoint> keypoints;
  const cv::Mat* descriptors = nullptr;  // keypoints.size() x 128, CV_8UC1
  std::span<const uint32_t> words;       // tree words, one per keypoint
  int image_width = 0;
  int image_height = 0;
};

struct VerificationResult {
  int matches = 0;        // ratio-test matches that agree with the dominant rotation
  int inliers = 0;        // RANSAC inliers of a non-degenerate homography; 0 otherwise
  bool verified = false;  // inliers >= min_inliers
  cv::Matx33d homography = cv::Matx33d::eye();  // view pixels -> query pixels
  std::array<cv::Point2f, 4> corners{};         // view outline in query pixels
  cv::Rect box;                                 // bounding box of the inliers' query points
  std::vector<int> inlier_query_indices;        // indices into the query's keypoints
};

// Verifies one catalog view against the query. `query_subset`, when not empty, restricts the
// query features used (indices into query.keypoints). Thread-safe.
VerificationResult VerifyView(const FeatureSet& query, std::span<const int> query_subset,
                              const FeatureSet& view, const VocabularyTree& tree,
                              const VerificationOptions& options);

}  // namespace odu::core
