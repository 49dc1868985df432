#include "odu/core/verification.h"

#include <gtest/gtest.h>

#include <cmath>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgproc.hpp>

#include "test_support.h"

namespace odu::core {
namespace {

class VerificationTest : public ::testing::Test {
 protected:
  void SetUp() override {
    options_ = testing::SmallModelOptions();
    model_ = testing::BuildSampleModel(testing::SampleCatalog(), options_);
    ASSERT_NE(model_, nullptr);
  }
  struct Side {
    Features f;
    std::vector<uint32_t> words;
    FeatureSet set() const {
      return {f.keypoints, &f.descriptors, words, f.image_width, f.image_height};
    }
  };
  Side Make(const cv::Mat& img) {
    Side s;
    absl::StatusOr<Features> f = ExtractFeatures(img, options_.features);
    EXPECT_TRUE(f.ok());
    s.f = *std::move(f);
    s.words = model_->tree().QuantizeAll(s.f.descriptors);
    return s;
  }
  ModelOptions options_;
  std::unique_ptr<Model> model_;
};

// The real photo box_in_scene.png shows box.png in clutter: verified, and the box is where
// the object is (its projected outline lies inside the scene around x 100-300, y 100-350).
TEST_F(VerificationTest, FindsTheBoxInARealScene) {
  Side view = Make(testing::LoadSample("box.png"));
  Side scene = Make(testing::LoadSample("box_in_scene.png"));
  VerificationResult r = VerifyView(scene.set(), {}, view.set(), model_->tree(), {});
  EXPECT_TRUE(r.verified);
  EXPECT_GE(r.inliers, 15);
  EXPECT_FALSE(r.box.empty());
  const cv::Point2f centre = (r.corners[0] + r.corners[2]) * 0.5f;
  EXPECT_GT(centre.x, 100);
  EXPECT_LT(centre.x, 300);
  EXPECT_GT(centre.y, 100);
  EXPECT_LT(centre.y, 350);
}

// A synthetic warp with a known homography: the estimated one maps the corners within a few px.
TEST_F(VerificationTest, RecoversAKnownHomography) {
  cv::Mat img = testing::LoadSample("graf1.png");
  const float w = static_cast<float>(img.cols), h = static_cast<float>(img.rows);
  cv::Point2f src[4] = {{0, 0}, {w, 0}, {w, h}, {0, h}};
  cv::Point2f dst[4] = {{40, 30}, {w - 80, 10}, {w - 20, h - 60}, {20, h - 20}};
  cv::Mat H = cv::getPerspectiveTransform(src, dst), warped;
  cv::warpPerspective(img, warped, H, img.size());
  Side view = Make(img);
  Side query = Make(warped);
  VerificationResult r = VerifyView(query.set(), {}, view.set(), model_->tree(), {});
  ASSERT_TRUE(r.verified);
  for (int i = 0; i < 4; ++i) {
    EXPECT_LT(std::hypot(r.corners[i].x - dst[i].x, r.corners[i].y - dst[i].y), 8.0)
        << "corner " << i;
  }
}

TEST_F(VerificationTest, UnrelatedViewIsNotVerified) {
  Side view = Make(testing::LoadSample("baboon.jpg"));
  Side scene = Make(testing::LoadSample("box_in_scene.png"));
  VerificationResult r = VerifyView(scene.set(), {}, view.set(), model_->tree(), {});
  EXPECT_FALSE(r.verified);
  EXPECT_LT(r.inliers, 12);
}

TEST_F(VerificationTest, QuerySubsetRestrictsMatches) {
  Side view = Make(testing::LoadSample("box.png"));
  Side scene = Make(testing::LoadSample("box_in_scene.png"));
  std::vector<int> none_near;  // keypoints far from the box only
  for (size_t i = 0; i < scene.f.size(); ++i) {
    if (scene.f.keypoints[i].x > 350) none_near.push_back(static_cast<int>(i));
  }
  ASSERT_FALSE(none_near.empty());
  VerificationResult r = VerifyView(scene.set(), none_near, view.set(), model_->tree(), {});
  EXPECT_FALSE(r.verified);
}

TEST(VerificationOptionsTest, ValidateNamesTheValue) {
  VerificationOptions o;
  o.ratio = 1.5;
  absl::Status s = o.Validate();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("1.5"), std::string::npos);
  o = VerificationOptions{};
  o.min_inliers = 2;
  EXPECT_FALSE(o.Validate().ok());
}

}  // namespace
}  // namespace odu::core
