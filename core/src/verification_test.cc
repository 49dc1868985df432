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

// A small crop (few features) is matched exhaustively: the same result as match_depth 0, and
// a query one feature above the limit keeps the grouped matching.
TEST_F(VerificationTest, SmallQueriesMatchExhaustively) {
  VerificationOptions o;
  EXPECT_TRUE(MatchesExhaustively(o.exhaustive_query_features, o));
  EXPECT_FALSE(MatchesExhaustively(o.exhaustive_query_features + 1, o));
  o.match_depth = 0;
  EXPECT_TRUE(MatchesExhaustively(100'000, o));
  o = VerificationOptions{};
  o.exhaustive_query_features = 0;
  EXPECT_FALSE(MatchesExhaustively(1, o));

  cv::Mat scene = testing::LoadSample("box_in_scene.png"), small;
  cv::resize(scene, small, cv::Size(), 0.45, 0.45, cv::INTER_AREA);
  Side view = Make(testing::LoadSample("box.png"));
  Side query = Make(small);
  ASSERT_LE(query.f.size(), static_cast<size_t>(VerificationOptions{}.exhaustive_query_features));
  VerificationOptions exhaustive;
  exhaustive.match_depth = 0;
  VerificationOptions grouped;
  grouped.exhaustive_query_features = 0;
  const VerificationResult d = VerifyView(query.set(), {}, view.set(), model_->tree(), {});
  const VerificationResult e = VerifyView(query.set(), {}, view.set(), model_->tree(), exhaustive);
  const VerificationResult g = VerifyView(query.set(), {}, view.set(), model_->tree(), grouped);
  EXPECT_EQ(d.matches, e.matches);
  EXPECT_EQ(d.inliers, e.inliers);
  EXPECT_GT(e.matches, g.matches);  // the grouping loses matches of the small, blurred copy
}

// Eight exact matches related by a similarity (scale 0.3, rotation 30 degrees), too few for a
// homography (min_inliers 12), among unrelated features: the similarity fallback verifies
// them and maps the view's outline where the similarity puts it; with the fallback off they
// stay unverified.
TEST_F(VerificationTest, SimilarityVerifiesTooFewMatchesForAHomography) {
  cv::RNG rng(3);
  const double s = 0.3, a = 30 * CV_PI / 180, tx = 40, ty = 25;
  auto map = [&](double x, double y) {
    return cv::Point2f(static_cast<float>(s * (std::cos(a) * x - std::sin(a) * y) + tx),
                       static_cast<float>(s * (std::sin(a) * x + std::cos(a) * y) + ty));
  };
  Side view, query;
  view.f.image_width = 400;
  view.f.image_height = 300;
  query.f.image_width = 160;
  query.f.image_height = 120;
  const int n_match = 8, n_other = 30;
  view.f.descriptors.create(n_match + n_other, 128, CV_8UC1);
  query.f.descriptors.create(n_match + n_other, 128, CV_8UC1);
  rng.fill(view.f.descriptors, cv::RNG::UNIFORM, 0, 256);
  rng.fill(query.f.descriptors, cv::RNG::UNIFORM, 0, 256);
  for (int i = 0; i < n_match + n_other; ++i) {
    const float x = static_cast<float>(rng.uniform(20.0, 380.0));
    const float y = static_cast<float>(rng.uniform(20.0, 280.0));
    view.f.keypoints.push_back({x, y, 4, 10, 1});
    if (i < n_match) {
      view.f.descriptors.row(i).copyTo(query.f.descriptors.row(i));
      const cv::Point2f q = map(x, y);
      query.f.keypoints.push_back({q.x, q.y, 1.2f, 40, 1});
    } else {
      query.f.keypoints.push_back({static_cast<float>(rng.uniform(0.0, 160.0)),
                                   static_cast<float>(rng.uniform(0.0, 120.0)), 1.2f,
                                   static_cast<float>(rng.uniform(0.0, 360.0)), 1});
    }
  }
  view.words.assign(view.f.size(), 0);
  query.words.assign(query.f.size(), 0);
  VerificationOptions o;
  o.match_depth = 0;
  const VerificationResult r = VerifyView(query.set(), {}, view.set(), model_->tree(), o);
  EXPECT_TRUE(r.verified);
  EXPECT_TRUE(r.similarity);
  EXPECT_EQ(r.inliers, n_match);
  const cv::Point2f corner = map(400, 300);
  EXPECT_LT(std::hypot(r.corners[2].x - corner.x, r.corners[2].y - corner.y), 1.0);
  o.similarity_min_matches = 0;
  const VerificationResult off = VerifyView(query.set(), {}, view.set(), model_->tree(), o);
  EXPECT_FALSE(off.verified);
  EXPECT_EQ(off.inliers, 0);
  EXPECT_EQ(off.matches, r.matches);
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
  o = VerificationOptions{};
  o.similarity_min_matches = 2;
  EXPECT_NE(o.Validate().message().find("similarity_min_matches"), std::string::npos);
  o = VerificationOptions{};
  o.exhaustive_query_features = -1;
  EXPECT_NE(o.Validate().message().find("exhaustive_query_features"), std::string::npos);
}

}  // namespace
}  // namespace odu::core
