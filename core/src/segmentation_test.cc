#include "odu/core/segmentation.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>

namespace odu::core {
namespace {

ClusterOptions Unscaled(RadiusFormula f) {
  ClusterOptions o;
  o.formula = f;
  o.reference_diagonal = 0;
  return o;
}

TEST(AdaptiveRadiusTest, OriginalCodeFormula) {
  const ClusterOptions o = Unscaled(RadiusFormula::kOriginalCode);
  // At N = A the sigmoid is 1/2: v = (200 + 600) / 2 = 400, r = 20.
  EXPECT_NEAR(AdaptiveRadius(800, 0, o), 20.0, 1e-9);
  // Few keypoints: the largest radius, sqrt(600); many: sqrt(200) (../shared/reference/anchors.md
  // b.1: 14-24.5).
  EXPECT_NEAR(AdaptiveRadius(0, 0, o), std::sqrt(600.0), 0.01);
  EXPECT_NEAR(AdaptiveRadius(5000, 0, o), std::sqrt(200.0), 0.01);
  EXPECT_GT(AdaptiveRadius(500, 0, o), AdaptiveRadius(1000, 0, o));
}

TEST(AdaptiveRadiusTest, PaperEquationOne) {
  const ClusterOptions o = Unscaled(RadiusFormula::kPaperEq1);
  // r^2 = (600^2 - 200^2) * 0.02 * (1 - 1/2) + 200^2 = 43200 at N = A.
  EXPECT_NEAR(AdaptiveRadius(800, 0, o), std::sqrt(43200.0), 1e-6);
  EXPECT_NEAR(AdaptiveRadius(5000, 0, o), 200.0, 1e-6);
  EXPECT_NEAR(AdaptiveRadius(0, 0, o), std::sqrt(46400.0), 1e-6);
}

TEST(AdaptiveRadiusTest, ScalesWithImageDiagonal) {
  ClusterOptions o;
  o.reference_diagonal = 800;
  EXPECT_NEAR(AdaptiveRadius(800, 1600, o), 40.0, 1e-9);
  EXPECT_NEAR(AdaptiveRadius(800, 800, o), 20.0, 1e-9);
}

std::vector<Keypoint> Blob(float cx, float cy, int n, float spread, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> d(0, spread);
  std::vector<Keypoint> out;
  for (int i = 0; i < n; ++i) out.push_back({cx + d(rng), cy + d(rng), 2, 0, 1});
  return out;
}

TEST(ClusterKeypointsTest, SeparatesTwoBlobsAndDropsStragglers) {
  std::vector<Keypoint> kps = Blob(100, 100, 60, 10, 1);
  std::vector<Keypoint> b = Blob(400, 300, 40, 10, 2);
  kps.insert(kps.end(), b.begin(), b.end());
  kps.push_back({700, 50, 2, 0, 1});  // an isolated keypoint
  ClusterOptions o;
  o.min_cluster_size = 20;
  auto clusters = ClusterKeypoints(kps, 20, o);
  ASSERT_EQ(clusters.size(), 2u);
  EXPECT_GE(clusters[0].size(), clusters[1].size());
  for (int i : clusters[0]) EXPECT_LT(i, 60);
  for (int i : clusters[1]) {
    EXPECT_GE(i, 60);
    EXPECT_LT(i, 100);
  }
  EXPECT_GT(clusters[0].size(), 50u);
}

TEST(ClusterKeypointsTest, MinClusterSizeFilters) {
  std::vector<Keypoint> kps = Blob(100, 100, 15, 5, 3);
  ClusterOptions o;
  o.min_cluster_size = 20;
  EXPECT_TRUE(ClusterKeypoints(kps, 20, o).empty());
  o.min_cluster_size = 10;
  EXPECT_EQ(ClusterKeypoints(kps, 20, o).size(), 1u);
}

TEST(ClusterKeypointsTest, RadiusControlsMerging) {
  std::vector<Keypoint> kps = Blob(100, 100, 40, 6, 4);
  std::vector<Keypoint> b = Blob(160, 100, 40, 6, 5);  // 60 px apart
  kps.insert(kps.end(), b.begin(), b.end());
  ClusterOptions o;
  EXPECT_EQ(ClusterKeypoints(kps, 10, o).size(), 2u);
  EXPECT_EQ(ClusterKeypoints(kps, 80, o).size(), 1u);
}

TEST(ClusterKeypointsTest, DeterministicAndHandlesEmpty) {
  std::vector<Keypoint> kps = Blob(50, 50, 200, 30, 6);
  ClusterOptions o;
  EXPECT_EQ(ClusterKeypoints(kps, 12, o), ClusterKeypoints(kps, 12, o));
  EXPECT_TRUE(ClusterKeypoints({}, 12, o).empty());
  EXPECT_TRUE(ClusterKeypoints(kps, 0, o).empty());
}

TEST(ClusterOptionsTest, ValidateNamesTheValue) {
  ClusterOptions o;
  o.min_cluster_size = 0;
  absl::Status s = o.Validate();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("0"), std::string::npos);
  o = ClusterOptions{};
  o.r_max = 100;  // below r_min
  EXPECT_FALSE(o.Validate().ok());
}

}  // namespace
}  // namespace odu::core
