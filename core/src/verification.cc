#include "odu/core/verification.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <numeric>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "l2_distance.h"

namespace odu::core {

absl::Status VerificationOptions::Validate() const {
  if (!(ratio > 0 && ratio <= 1)) {
    return absl::InvalidArgumentError(absl::StrCat("ratio must be in (0, 1], got ", ratio));
  }
  if (!(max_lone_distance >= 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_lone_distance must be >= 0, got ", max_lone_distance));
  }
  if (match_depth < 0) {
    return absl::InvalidArgumentError(absl::StrCat("match_depth must be >= 0, got ", match_depth));
  }
  if (!(ransac_threshold > 0 && ransac_threshold < 0.2)) {
    return absl::InvalidArgumentError(
        absl::StrCat("ransac_threshold must be in (0, 0.2), got ", ransac_threshold));
  }
  if (ransac_iterations < 10) {
    return absl::InvalidArgumentError(
        absl::StrCat("ransac_iterations must be >= 10, got ", ransac_iterations));
  }
  if (exhaustive_query_features < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("exhaustive_query_features must be >= 0, got ", exhaustive_query_features));
  }
  if (similarity_min_matches != 0 && similarity_min_matches < 3) {
    return absl::InvalidArgumentError(absl::StrCat(
        "similarity_min_matches must be 0 (off) or >= 3, got ", similarity_min_matches));
  }
  if (min_inliers < 4) {
    return absl::InvalidArgumentError(absl::StrCat("min_inliers must be >= 4, got ", min_inliers));
  }
  return absl::OkStatus();
}

namespace {

// A homography that keeps the view's outline a convex, non-flipped quadrilateral of
// reasonable size; RANSAC on few points often returns folded or collapsed ones.
bool PlausibleOutline(const std::array<cv::Point2f, 4>& c, double query_diag) {
  double sign = 0;
  for (int i = 0; i < 4; ++i) {
    const cv::Point2f a = c[i], b = c[(i + 1) % 4], d = c[(i + 2) % 4];
    const double cross = (b.x - a.x) * (d.y - b.y) - (b.y - a.y) * (d.x - b.x);
    if (cross == 0) return false;
    if (sign == 0) sign = cross;
    if ((cross > 0) != (sign > 0)) return false;
  }
  std::vector<cv::Point2f> poly(c.begin(), c.end());
  const double area = std::abs(cv::contourArea(poly));
  const double min_side = 0.02 * query_diag;
  if (area < min_side * min_side) return false;
  for (int i = 0; i < 4; ++i) {
    const cv::Point2f e = c[(i + 1) % 4] - c[i];
    if (std::hypot(e.x, e.y) < min_side) return false;
    if (std::hypot(e.x, e.y) > 20 * query_diag) return false;
  }
  return true;
}

// For each view feature, the query feature that matches it best (squared distance, query
// index; index -1 for none). A query feature is compared only with the view features under its
// ancestor node at match_depth, and matches when it passes the ratio test (or, alone under that
// node, is within max_lone_distance); a view feature keeps the closest query feature that
// matched it, so matches are one-to-one.
std::vector<std::pair<int, int>> MatchUnderAncestors(const FeatureSet& query,
                                                     std::span<const int> query_subset,
                                                     const FeatureSet& view,
                                                     const VocabularyTree& tree,
                                                     const VerificationOptions& options) {
  const size_t query_features = query_subset.empty() ? query.keypoints.size() : query_subset.size();
  const int depth = MatchesExhaustively(query_features, options)
                        ? 0
                        : std::min(options.match_depth, tree.levels());
  // View features grouped by their ancestor node: sorted (node, index) pairs.
  std::vector<std::pair<uint32_t, int>> groups(view.keypoints.size());
  for (size_t i = 0; i < view.keypoints.size(); ++i) {
    groups[i] = {tree.AncestorAt(view.words[i], depth), static_cast<int>(i)};
  }
  std::sort(groups.begin(), groups.end());

  std::vector<int> all;
  if (query_subset.empty()) {
    all.resize(query.keypoints.size());
    std::iota(all.begin(), all.end(), 0);
    query_subset = all;
  }
  const double ratio2 = options.ratio * options.ratio;
  const double lone2 = options.max_lone_distance * options.max_lone_distance;
  const auto l2sq = internal::BestL2Kernels().l2sq;
  std::vector<std::pair<int, int>> best_for_view(view.keypoints.size(),
                                                 {std::numeric_limits<int>::max(), -1});
  for (int qi : query_subset) {
    const uint32_t node = tree.AncestorAt(query.words[qi], depth);
    auto lo = std::lower_bound(groups.begin(), groups.end(), std::make_pair(node, -1));
    int best = std::numeric_limits<int>::max(), second = std::numeric_limits<int>::max();
    int best_idx = -1;
    const uint8_t* qd = query.descriptors->ptr<uint8_t>(qi);
    for (auto it = lo; it != groups.end() && it->first == node; ++it) {
      // Exact integers (at most 128 * 255^2), so the run-time-chosen SIMD kernel gives the
      // same distances, and matches, as the scalar loop on every CPU.
      const int d = static_cast<int>(l2sq(qd, view.descriptors->ptr<uint8_t>(it->second)));
      if (d < best) {
        second = best;
        best = d;
        best_idx = it->second;
      } else if (d < second) {
        second = d;
      }
    }
    if (best_idx < 0) continue;
    const bool ok = second == std::numeric_limits<int>::max()
                        ? best <= lone2
                        : static_cast<double>(best) <= ratio2 * second;
    if (!ok) continue;
    if (best < best_for_view[best_idx].first) best_for_view[best_idx] = {best, qi};
  }
  return best_for_view;
}

// The matches that RANSAC gets: point pairs in view order, with the query feature of each.
struct Correspondences {
  std::vector<cv::Point2f> view_points;
  std::vector<cv::Point2f> query_points;
  std::vector<int> query_indices;
};

// The matches of `best_for_view` (MatchUnderAncestors), without those whose orientation change
// disagrees with the dominant one when options.orientation_filter is set. Matches of one rigid
// object agree on the rotation between view and query; a histogram of orientation differences
// (Pastec; ../shared/reference/anchors.md b.8) drops most false matches before RANSAC, which
// otherwise runs all its iterations on every wrong candidate.
Correspondences ConsistentMatches(const std::vector<std::pair<int, int>>& best_for_view,
                                  const FeatureSet& query, const FeatureSet& view,
                                  const VerificationOptions& options) {
  struct Match {
    int view;
    int query;
    int bin;
  };
  std::vector<Match> raw;
  constexpr int kAngleBins = 36;
  std::array<int, kAngleBins> hist{};
  for (size_t vi = 0; vi < best_for_view.size(); ++vi) {
    const int qi = best_for_view[vi].second;
    if (qi < 0) continue;
    double d = query.keypoints[qi].angle - view.keypoints[vi].angle;
    d = std::fmod(d + 720.0, 360.0);
    const int bin = std::min(kAngleBins - 1, static_cast<int>(d / (360.0 / kAngleBins)));
    raw.push_back({static_cast<int>(vi), qi, bin});
    hist[bin]++;
  }
  int peak = 0, peak_votes = -1;
  for (int b = 0; b < kAngleBins; ++b) {
    const int votes =
        hist[(b + kAngleBins - 1) % kAngleBins] + hist[b] + hist[(b + 1) % kAngleBins];
    if (votes > peak_votes) {
      peak_votes = votes;
      peak = b;
    }
  }
  Correspondences out;
  for (const Match& m : raw) {
    const int off = (m.bin - peak + kAngleBins) % kAngleBins;
    if (options.orientation_filter && off > 1 && off < kAngleBins - 1) continue;
    const Keypoint& a = view.keypoints[m.view];
    const Keypoint& b = query.keypoints[m.query];
    out.view_points.emplace_back(a.x, a.y);
    out.query_points.emplace_back(b.x, b.y);
    out.query_indices.push_back(m.query);
  }
  return out;
}

// RANSAC homography from view to query points (empty when OpenCV finds none or throws), with
// the inlier mask in *mask. `diag` is the query's diagonal in pixels.
cv::Mat FitHomography(const Correspondences& c, double diag, const VerificationOptions& options,
                      std::vector<uchar>* mask) {
  try {
    // A fixed RNG state keeps RANSAC, and so every result, reproducible.
    cv::theRNG().state = 0x5eed;
    // A view verifies only with an inlier ratio of at least min_inliers / matches; RANSAC
    // needs no more iterations than it takes to find such a set with 99.5 % confidence.
    const double w = static_cast<double>(options.min_inliers) / c.view_points.size();
    const double needed = std::log(0.005) / std::log(std::max(1e-12, 1.0 - w * w * w * w));
    const int iterations = static_cast<int>(
        std::clamp(std::ceil(needed), 10.0, static_cast<double>(options.ransac_iterations)));
    return cv::findHomography(c.view_points, c.query_points, cv::RANSAC,
                              options.ransac_threshold * diag, *mask, iterations, 0.995);
  } catch (const cv::Exception&) {
    return cv::Mat();
  }
}

// Similarity (rotation, uniform scale, translation) from view to query points by 2-point
// RANSAC; empty when OpenCV finds none or throws.
cv::Mat FitSimilarity(const Correspondences& c, double diag, const VerificationOptions& options,
                      std::vector<uchar>* mask) {
  try {
    cv::theRNG().state = 0x5eed;
    return cv::estimateAffinePartial2D(c.view_points, c.query_points, *mask, cv::RANSAC,
                                       options.ransac_threshold * diag,
                                       static_cast<size_t>(options.ransac_iterations), 0.995, 0);
  } catch (const cv::Exception&) {
    return cv::Mat();
  }
}

// Takes the transform `hm` (view -> query) with its inlier mask when its outline is plausible
// and it has more inliers than `out` holds.
void Accept(const Correspondences& c, const cv::Matx33d& hm, const std::vector<uchar>& mask,
            const FeatureSet& view, const FeatureSet& query, double diag, bool similarity,
            VerificationResult* out) {
  std::vector<cv::Point2f> outline = {
      {0, 0},
      {static_cast<float>(view.image_width), 0},
      {static_cast<float>(view.image_width), static_cast<float>(view.image_height)},
      {0, static_cast<float>(view.image_height)}};
  std::vector<cv::Point2f> projected;
  cv::perspectiveTransform(outline, projected, cv::Mat(hm));
  std::array<cv::Point2f, 4> corners{projected[0], projected[1], projected[2], projected[3]};
  if (!PlausibleOutline(corners, diag)) return;
  const int inliers =
      static_cast<int>(std::count_if(mask.begin(), mask.end(), [](uchar m) { return m != 0; }));
  if (inliers <= out->inliers) return;
  out->inlier_query_indices.clear();
  std::vector<cv::Point2f> inlier_pts;
  for (size_t i = 0; i < mask.size(); ++i) {
    if (mask[i] == 0) continue;
    out->inlier_query_indices.push_back(c.query_indices[i]);
    inlier_pts.push_back(c.query_points[i]);
  }
  out->homography = hm;
  out->corners = corners;
  out->inliers = inliers;
  out->similarity = similarity;
  out->box = cv::boundingRect(inlier_pts) & cv::Rect(0, 0, query.image_width, query.image_height);
}

}  // namespace

bool MatchesExhaustively(size_t query_features, const VerificationOptions& options) {
  return options.match_depth == 0 ||
         query_features <= static_cast<size_t>(options.exhaustive_query_features);
}

VerificationResult VerifyView(const FeatureSet& query, std::span<const int> query_subset,
                              const FeatureSet& view, const VocabularyTree& tree,
                              const VerificationOptions& options) {
  VerificationResult out;
  const Correspondences c = ConsistentMatches(
      MatchUnderAncestors(query, query_subset, view, tree, options), query, view, options);
  out.matches = static_cast<int>(c.view_points.size());
  const double diag = std::hypot(query.image_width, query.image_height);
  // Fewer consistent matches than min_inliers cannot verify a homography: skip its RANSAC.
  if (out.matches >= std::max(4, options.min_inliers)) {
    std::vector<uchar> mask;
    cv::Mat h = FitHomography(c, diag, options, &mask);
    if (!h.empty()) {
      h.convertTo(h, CV_64F);
      Accept(c, cv::Matx33d(h.ptr<double>()), mask, view, query, diag, false, &out);
    }
  }
  if (options.similarity_min_matches > 0 && out.inliers < options.min_inliers &&
      out.matches >= options.similarity_min_matches) {
    std::vector<uchar> mask;
    cv::Mat a = FitSimilarity(c, diag, options, &mask);
    if (!a.empty()) {
      a.convertTo(a, CV_64F);
      const cv::Matx33d hm(a.at<double>(0, 0), a.at<double>(0, 1), a.at<double>(0, 2),
                           a.at<double>(1, 0), a.at<double>(1, 1), a.at<double>(1, 2), 0, 0, 1);
      Accept(c, hm, mask, view, query, diag, true, &out);
    }
  }
  out.verified =
      out.inliers >= (out.similarity ? options.similarity_min_matches : options.min_inliers);
  return out;
}

}  // namespace odu::core
