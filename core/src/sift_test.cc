// Our SIFT (sift.h) against cv::SIFT on the same images and options: the same keypoints
// (position, size, angle, response) and descriptors, to the tolerance of a different float
// summation order and OpenCV's approximate atan2 and exp.
#include "sift.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <opencv2/core/utility.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/imgproc.hpp>

#include "odu/core/features.h"
#include "odu/core/model_options.h"
#include "sift_agreement.h"
#include "test_support.h"

namespace odu::core::internal {
namespace {

using odu::testing::LoadSample;

cv::Mat Gray(const std::string& name) {
  cv::Mat img = LoadSample(name);
  cv::Mat gray;
  if (img.channels() == 3) {
    cv::cvtColor(img, gray, cv::COLOR_BGR2GRAY);
  } else {
    gray = img;
  }
  return gray;
}

struct Comparison {
  size_t ours = 0, theirs = 0;
  double matched = 0;           // of theirs, with a keypoint of ours at the same place
  double descriptor_error = 0;  // mean L2 distance of matched descriptors / 512
};

// sift_agreement.h's pairing, as fractions.
Comparison Compare(const cv::Mat& gray) {
  absl::StatusOr<odu::testing::SiftAgreement> a = odu::testing::CompareSiftWithOpenCv(gray);
  EXPECT_TRUE(a.ok()) << a.status();
  if (!a.ok()) return {};
  Comparison c;
  c.ours = a->ours;
  c.theirs = a->theirs;
  c.matched = c.theirs ? static_cast<double>(a->found) / static_cast<double>(c.theirs) : 0;
  c.descriptor_error = a->found ? a->descriptor_error : 1;
  return c;
}

TEST(SiftTest, FindsOpenCvsKeypointsAndDescriptors) {
  for (const char* name : {"graf1.png", "box.png", "box_in_scene.png"}) {
    const Comparison c = Compare(Gray(name));
    SCOPED_TRACE(name);
    std::printf(
        "%s: %zu keypoints ours, %zu OpenCV's; %.4f of OpenCV's found, descriptors %.4f "
        "apart\n",
        name, c.ours, c.theirs, c.matched, c.descriptor_error);
    EXPECT_GT(c.theirs, 300u);
    EXPECT_NEAR(static_cast<double>(c.ours), static_cast<double>(c.theirs), 0.01 * c.theirs);
    EXPECT_GE(c.matched, 0.99) << c.ours << " ours, " << c.theirs << " OpenCV's";
    EXPECT_LE(c.descriptor_error, 0.005);
  }
}

TEST(SiftTest, KeepingTheStrongestEqualsDescribingAllThenKeeping) {
  const cv::Mat gray = Gray("graf1.png");
  SiftOptions all;
  std::vector<cv::KeyPoint> ka, kb;
  cv::Mat da, db;
  ASSERT_TRUE(DetectAndComputeSift(gray, all, &ka, &da).ok());
  SiftOptions best = all;
  best.max_keypoints = 500;
  ASSERT_TRUE(DetectAndComputeSift(gray, best, &kb, &db).ok());
  ASSERT_GT(ka.size(), 500u);
  ASSERT_EQ(kb.size(), 500u);
  for (size_t i = 1; i < ka.size(); ++i) ASSERT_GE(ka[i - 1].response, ka[i].response) << i;
  for (int i = 0; i < 500; ++i) {
    EXPECT_EQ(ka[i].pt, kb[i].pt) << i;
    EXPECT_EQ(ka[i].angle, kb[i].angle) << i;
    EXPECT_EQ(cv::norm(da.row(i), db.row(i), cv::NORM_INF), 0) << i;
  }
}

TEST(SiftTest, RepeatedCallsAndOtherSizesGiveTheSameAnswer) {
  // The per-thread buffers carry nothing from one image to the next.
  const cv::Mat a = Gray("graf1.png"), b = Gray("box.png");
  SiftOptions o;
  std::vector<cv::KeyPoint> k1, k2, k3;
  cv::Mat d1, d2, d3;
  ASSERT_TRUE(DetectAndComputeSift(a, o, &k1, &d1).ok());
  ASSERT_TRUE(DetectAndComputeSift(b, o, &k2, &d2).ok());
  ASSERT_TRUE(DetectAndComputeSift(a, o, &k3, &d3).ok());
  ASSERT_EQ(k1.size(), k3.size());
  EXPECT_EQ(cv::norm(d1, d3, cv::NORM_INF), 0);
}

TEST(SiftTest, TheAnswerDoesNotDependOnTheNumberOfThreads) {
  // cv::setNumThreads decides how many threads work on one image (sift.cc, ParallelFor).
  const cv::Mat gray = Gray("graf1.png");
  const int before = cv::getNumThreads();
  std::vector<cv::KeyPoint> k1, k4;
  cv::Mat d1, d4;
  cv::setNumThreads(1);
  ASSERT_TRUE(DetectAndComputeSift(gray, SiftOptions(), &k1, &d1).ok());
  cv::setNumThreads(4);
  ASSERT_TRUE(DetectAndComputeSift(gray, SiftOptions(), &k4, &d4).ok());
  cv::setNumThreads(before);
  ASSERT_EQ(k1.size(), k4.size());
  for (size_t i = 0; i < k1.size(); ++i) {
    ASSERT_EQ(k1[i].pt, k4[i].pt) << i;
    ASSERT_EQ(k1[i].angle, k4[i].angle) << i;
    ASSERT_EQ(k1[i].response, k4[i].response) << i;
  }
  EXPECT_EQ(cv::norm(d1, d4, cv::NORM_INF), 0);
}

TEST(SiftTest, TinyAndWrongImagesAreHandled) {
  SiftOptions o;
  std::vector<cv::KeyPoint> k;
  cv::Mat d;
  EXPECT_EQ(DetectAndComputeSift(cv::Mat(), o, &k, &d).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(DetectAndComputeSift(cv::Mat(8, 8, CV_8UC3), o, &k, &d).code(),
            absl::StatusCode::kInvalidArgument);
  for (int side : {1, 2, 7, 16, 33}) {
    cv::Mat tiny(side, side + 3, CV_8UC1);
    cv::randu(tiny, 0, 255);
    EXPECT_TRUE(DetectAndComputeSift(tiny, o, &k, &d).ok()) << side;
    EXPECT_EQ(static_cast<int>(k.size()), d.rows);
  }
}

TEST(SiftTest, TheExtractorOptionSelectsItAndIsPartOfTheFeatureHash) {
  FeatureOptions opencv, ours;
  ours.extractor = kExtractorOurs;
  EXPECT_NE(opencv.Hash(), ours.Hash());
  const cv::Mat img = LoadSample("graf1.png");
  absl::StatusOr<Features> a = ExtractFeatures(img, opencv);
  absl::StatusOr<Features> b = ExtractFeatures(img, ours);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->size(), 1500u);
  EXPECT_EQ(b->size(), 1500u);
  // The same strongest keypoints, in the same order, give or take ties at the cut.
  size_t same = 0;
  for (size_t i = 0; i < a->size(); ++i) {
    const Keypoint &p = a->keypoints[i], &q = b->keypoints[i];
    same += std::fabs(p.x - q.x) < 0.05f && std::fabs(p.y - q.y) < 0.05f;
  }
  EXPECT_GE(same, 1400u);
  ours.extractor = 2;
  EXPECT_EQ(ExtractFeatures(img, ours).status().code(), absl::StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace odu::core::internal
