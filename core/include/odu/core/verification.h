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
  // Matching is exhaustive (depth 0) when the query has at most this many features (a small
  // crop): there a degraded descriptor often falls under another tree node than its match, and
  // the matching costs little (at most this many times the view's features distances, ~1 ms for
  // 600 x 1500). Larger queries keep the grouped matching: measured on smvs and UKBench, making
  // them exhaustive let wrong views gain inliers. 0 = never. Chosen on a development set of small
  // crops (docs/EVALUATION.md, "Small crops").
  int exhaustive_query_features = 600;
  // RANSAC reprojection threshold as a fraction of the query image's diagonal.
  double ransac_threshold = 0.006;
  int ransac_iterations = 1000;
  // Keep only matches whose orientation difference is within +-15 degrees of the dominant one
  // (in-plane rotation is common to one rigid object).
  bool orientation_filter = true;
  int min_inliers = 12;  // fewer inliers: the view is not verified
  // When the homography finds fewer than min_inliers inliers (or none) but there are at least
  // this many consistent matches, a similarity (4 degrees of freedom: rotation, scale,
  // translation; cv::estimateAffinePartial2D, 2-point RANSAC) is fitted too, and its inliers
  // count when they are more. A small, distant crop of a planar package is close to a
  // similarity of its catalog view, and a 2-point model finds a consistent set among few
  // matches where a 4-point homography fits noise. Its inliers feed the confidence like a
  // homography's. 0 = off.
  int similarity_min_matches = 6;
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
  int matches = 0;  // ratio-test matches that agree with the dominant rotation
  // RANSAC inliers of the model with more of them whose outline is plausible: the homography, or
  // the similarity fallback (VerificationOptions::similarity_min_matches); 0 when neither.
  int inliers = 0;
  bool similarity = false;  // the inliers are the similarity's
  // inliers >= min_inliers for a homography, >= similarity_min_matches for a similarity.
  bool verified = false;
  cv::Matx33d homography = cv::Matx33d::eye();  // view pixels -> query pixels (either model)
  std::array<cv::Point2f, 4> corners{};         // view outline in query pixels
  cv::Rect box;                                 // bounding box of the inliers' query points
  std::vector<int> inlier_query_indices;        // indices into the query's keypoints
};

// Whether VerifyView matches `query_features` query features exhaustively
// (options.exhaustive_query_features, or match_depth 0).
bool MatchesExhaustively(size_t query_features, const VerificationOptions& options);

// Verifies one catalog view against the query. `query_subset`, when not empty, restricts the
// query features used (indices into query.keypoints). Thread-safe.
VerificationResult VerifyView(const FeatureSet& query, std::span<const int> query_subset,
                              const FeatureSet& view, const VocabularyTree& tree,
                              const VerificationOptions& options);

}  // namespace odu::core
