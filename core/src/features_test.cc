#include "odu/core/features.h"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <thread>

#include "test_support.h"

namespace odu::core {
namespace {

TEST(FeaturesTest, ExtractsSortedKeypointsAndByteDescriptors) {
  cv::Mat img = testing::LoadSample("graf1.png");
  FeatureOptions o;
  o.max_keypoints = 500;
  absl::StatusOr<Features> f = ExtractFeatures(img, o);
  ASSERT_TRUE(f.ok()) << f.status();
  ASSERT_EQ(f->size(), 500u);
  EXPECT_EQ(f->descriptors.rows, 500);
  EXPECT_EQ(f->descriptors.cols, kDescriptorSize);
  EXPECT_EQ(f->descriptors.type(), CV_8UC1);
  EXPECT_EQ(f->image_width, img.cols);
  for (size_t i = 1; i < f->size(); ++i) {
    EXPECT_GE(f->keypoints[i - 1].response, f->keypoints[i].response);
  }
  for (const Keypoint& k : f->keypoints) {
    EXPECT_GE(k.x, -1);
    EXPECT_LT(k.x, img.cols + 1);
    EXPECT_GE(k.y, -1);
    EXPECT_LT(k.y, img.rows + 1);
  }
}

TEST(FeaturesTest, RootSiftRowsHaveNorm255) {
  cv::Mat img = testing::LoadSample("box.png");
  absl::StatusOr<Features> f = ExtractFeatures(img, FeatureOptions{});
  ASSERT_TRUE(f.ok());
  ASSERT_GT(f->size(), 50u);
  for (int i = 0; i < f->descriptors.rows; ++i) {
    const double n = cv::norm(f->descriptors.row(i), cv::NORM_L2);
    EXPECT_NEAR(n, 255.0, 12.0) << "row " << i;
  }
}

// Keypoints found on a downscaled copy are reported in the original image's pixels.
TEST(FeaturesTest, DownscaledKeypointsMapBackToOriginalPixels) {
  cv::Mat img = testing::LoadSample("graf1.png");  // 800x640
  FeatureOptions full;
  full.max_image_side = 0;
  full.max_keypoints = 300;
  FeatureOptions half = full;
  half.max_image_side = 400;
  absl::StatusOr<Features> a = ExtractFeatures(img, full);
  absl::StatusOr<Features> b = ExtractFeatures(img, half);
  ASSERT_TRUE(a.ok() && b.ok());
  // Most keypoints of the half-size run have a full-size keypoint within 3 px.
  int close = 0;
  for (const Keypoint& kb : b->keypoints) {
    double best = 1e9;
    for (const Keypoint& ka : a->keypoints)
      best = std::min<double>(best, std::hypot(ka.x - kb.x, ka.y - kb.y));
    close += best < 3.0 ? 1 : 0;
  }
  EXPECT_GT(close, static_cast<int>(b->size()) / 2);
}

TEST(FeaturesTest, SmallImagesAreUpscaledForMoreKeypoints) {
  cv::Mat img = testing::LoadSample("box.png"), small;
  cv::resize(img, small, cv::Size(), 0.5, 0.5, cv::INTER_AREA);
  FeatureOptions no_up;
  no_up.min_image_side = 0;
  FeatureOptions up;
  up.min_image_side = 400;
  absl::StatusOr<Features> a = ExtractFeatures(small, no_up);
  absl::StatusOr<Features> b = ExtractFeatures(small, up);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_GT(b->size(), a->size());
  EXPECT_EQ(b->image_width, small.cols);
}

TEST(FeaturesTest, NoUpsampleIsFasterPathWithFewerKeypoints) {
  cv::Mat img = testing::LoadSample("graf1.png");
  FeatureOptions on;
  on.max_keypoints = 0;
  FeatureOptions off = on;
  off.upsample_first_octave = false;
  absl::StatusOr<Features> a = ExtractFeatures(img, on);
  absl::StatusOr<Features> b = ExtractFeatures(img, off);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_LT(b->size(), a->size());
  EXPECT_GT(b->size(), 100u);
}

TEST(FeaturesTest, HashCoversEveryOption) {
  FeatureOptions base;
  std::vector<FeatureOptions> variants(7, base);
  variants[0].max_image_side = 800;
  variants[1].min_image_side = 0;
  variants[2].upsample_first_octave = false;
  variants[3].contrast_threshold = 0.03;
  variants[4].edge_threshold = 12;
  variants[5].max_keypoints = 999;
  variants[6].root_sift = false;
  for (const FeatureOptions& v : variants) EXPECT_NE(v.Hash(), base.Hash());
  EXPECT_EQ(FeatureOptions{}.Hash(), base.Hash());
}

TEST(FeaturesTest, BadInputsAreRejectedWithTheValue) {
  FeatureOptions o;
  o.contrast_threshold = -1;
  absl::Status s = o.Validate();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("-1"), std::string::npos) << s;
  EXPECT_EQ(ExtractFeatures(cv::Mat(), FeatureOptions{}).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ExtractFeatures(cv::Mat(10, 10, CV_32FC1), FeatureOptions{}).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(DecodeImage({1, 2, 3, 4}).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(DecodeImage({}).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(FeaturesTest, DecodesJpeg) {
  std::vector<uint8_t> jpeg;
  ASSERT_TRUE(cv::imencode(".jpg", testing::LoadSample("box.png"), jpeg));
  absl::StatusOr<cv::Mat> img = DecodeImage(jpeg);
  ASSERT_TRUE(img.ok());
  EXPECT_EQ(img->channels(), 3);
}

TEST(FeaturesTest, CancellableExtractionGivesTheSameFeaturesOrStopsWhenCancelled) {
  const cv::Mat img = testing::LoadSample("graf1.png");
  FeatureOptions o;
  absl::StatusOr<Features> plain = ExtractFeatures(img, o);
  std::thread abandoned;
  absl::StatusOr<Features> same = ExtractFeaturesCancellable(
      img, o, [] { return false; }, &abandoned);
  ASSERT_TRUE(plain.ok() && same.ok());
  EXPECT_EQ(same->size(), plain->size());
  EXPECT_EQ(cv::norm(same->descriptors, plain->descriptors, cv::NORM_L1), 0);
  EXPECT_FALSE(abandoned.joinable()) << "nothing to abandon when it ran to the end";
  EXPECT_EQ(ExtractFeaturesCancellable(
                img, o, [] { return true; }, &abandoned)
                .status()
                .code(),
            absl::StatusCode::kCancelled);
  ASSERT_TRUE(abandoned.joinable());
  abandoned.join();
  // Cancelled while SIFT runs on a large image: CANCELLED, not the features (the helper is
  // handed over and finishes alone; the image it holds stays valid after this scope).
  std::atomic<bool> stop{false};
  std::thread canceller([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(30));
    stop = true;
  });
  {
    cv::Mat big;
    cv::resize(img, big, cv::Size(4000, 3000));
    o.max_image_side = 2048;
    o.max_keypoints = 20000;
    o.upsample_first_octave = true;
    absl::StatusOr<Features> r = ExtractFeaturesCancellable(
        big, o, [&stop] { return stop.load(); }, &abandoned);
    EXPECT_EQ(r.status().code(), absl::StatusCode::kCancelled);
  }
  canceller.join();
  ASSERT_TRUE(abandoned.joinable());
  abandoned.join();  // the helper finishes on its own, on its own copy of the image
}

TEST(FeaturesTest, UntexturedImageGivesNoKeypoints) {
  cv::Mat flat(200, 200, CV_8UC3, cv::Scalar(90, 90, 90));
  absl::StatusOr<Features> f = ExtractFeatures(flat, FeatureOptions{});
  ASSERT_TRUE(f.ok());
  EXPECT_EQ(f->size(), 0u);
  EXPECT_EQ(f->descriptors.rows, 0);
}

}  // namespace
}  // namespace odu::core
