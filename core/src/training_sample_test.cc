#include "odu/core/training_sample.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <numeric>
#include <random>
#include <vector>

#include "odu/core/recognizer.h"
#include "test_support.h"

namespace odu::core {
namespace {

std::vector<cv::Mat> RandomViews(int n, uint64_t seed) {
  std::mt19937 rng(static_cast<uint32_t>(seed));
  std::vector<cv::Mat> views;
  for (int i = 0; i < n; ++i) {
    const int rows = static_cast<int>(rng() % 300);  // some views have none
    views.push_back(testing::RandomDescriptors(rows, 20, seed * 1000 + i));
  }
  return views;
}

cv::Mat Sample(const std::vector<cv::Mat>& views, const std::vector<size_t>& feed, size_t cap) {
  std::vector<uint64_t> keys;
  std::vector<int> rows;
  for (const cv::Mat& v : views) {
    keys.push_back(DescriptorKey(v));
    rows.push_back(v.rows);
  }
  absl::StatusOr<TrainingSample> s = TrainingSample::Create(keys, rows, cap);
  EXPECT_TRUE(s.ok()) << s.status();
  for (size_t i : feed) EXPECT_TRUE(s->Take(i, views[i]).ok());
  return s->Finish();
}

bool Equal(const cv::Mat& a, const cv::Mat& b) {
  return a.rows == b.rows && a.cols == b.cols && (a.rows == 0 || cv::countNonZero(a != b) == 0);
}

TEST(TrainingSampleTest, KeyDependsOnContentOnly) {
  const cv::Mat a = testing::RandomDescriptors(50, 5, 1);
  EXPECT_EQ(DescriptorKey(a), DescriptorKey(a.clone()));
  cv::Mat b = a.clone();
  b.at<uint8_t>(49, 127) ^= 1;
  EXPECT_NE(DescriptorKey(a), DescriptorKey(b));
  EXPECT_NE(DescriptorKey(a), DescriptorKey(a.rowRange(0, 49)));
  EXPECT_NE(DescriptorKey(cv::Mat()), DescriptorKey(a.rowRange(0, 1)));
}

// The same views, fed in another order and listed in another order, give the same matrix.
TEST(TrainingSampleTest, SameViewsInAnyOrderGiveTheSameMatrix) {
  const std::vector<cv::Mat> views = RandomViews(40, 3);
  std::vector<size_t> feed(views.size());
  std::iota(feed.begin(), feed.end(), size_t{0});
  for (size_t cap : {size_t{100}, size_t{1777}, size_t{1} << 30}) {
    const cv::Mat reference = Sample(views, feed, cap);
    size_t total = 0;
    for (const cv::Mat& v : views) total += static_cast<size_t>(v.rows);
    EXPECT_EQ(static_cast<size_t>(reference.rows), std::min(cap, total));
    std::mt19937 rng(9);
    for (int round = 0; round < 3; ++round) {
      // Another listing order of the views...
      std::vector<size_t> perm = feed;
      std::shuffle(perm.begin(), perm.end(), rng);
      std::vector<cv::Mat> listed;
      for (size_t i : perm) listed.push_back(views[i]);
      // ... fed in yet another order.
      std::vector<size_t> order = feed;
      std::shuffle(order.begin(), order.end(), rng);
      EXPECT_TRUE(Equal(Sample(listed, order, cap), reference)) << "cap " << cap;
    }
  }
}

// Every view is represented in proportion to its rows (an even subsample).
TEST(TrainingSampleTest, EvenSubsample) {
  std::vector<cv::Mat> views = {testing::RandomDescriptors(1000, 5, 1),
                                testing::RandomDescriptors(3000, 5, 2)};
  const cv::Mat m = Sample(views, {0, 1}, 400);
  ASSERT_EQ(m.rows, 400);
  int from_first = 0;
  for (int r = 0; r < m.rows; ++r) {
    for (int k = 0; k < views[0].rows; ++k) {
      if (cv::countNonZero(m.row(r) != views[0].row(k)) == 0) {
        ++from_first;
        break;
      }
    }
  }
  EXPECT_NEAR(from_first, 100, 1);
}

// A view never taken leaves its rows out; the others' rows stay, in order (also subsampled).
TEST(TrainingSampleTest, ViewsNeverTakenAreLeftOut) {
  std::vector<cv::Mat> views;
  for (int i = 0; i < 6; ++i) views.push_back(testing::RandomDescriptors(100 + 10 * i, 5, 40 + i));
  for (size_t cap : {size_t{300}, size_t{1} << 20}) {
    const cv::Mat all = Sample(views, {0, 1, 2, 3, 4, 5}, cap);
    const cv::Mat some = Sample(views, {0, 1, 2, 4, 5}, cap);
    // The rows of `all` that are not view 3's, in order, are exactly `some`.
    std::vector<int> kept;
    for (int r = 0; r < all.rows; ++r) {
      bool from_3 = false;
      for (int k = 0; k < views[3].rows && !from_3; ++k) {
        from_3 = cv::countNonZero(all.row(r) != views[3].row(k)) == 0;
      }
      if (!from_3) kept.push_back(r);
    }
    ASSERT_LT(kept.size(), static_cast<size_t>(all.rows)) << "cap " << cap;
    ASSERT_EQ(static_cast<size_t>(some.rows), kept.size()) << "cap " << cap;
    for (size_t i = 0; i < kept.size(); ++i) {
      EXPECT_EQ(cv::countNonZero(some.row(static_cast<int>(i)) != all.row(kept[i])), 0) << i;
    }
  }
}

TEST(TrainingSampleTest, BadInputIsInvalidArgument) {
  const std::vector<uint64_t> keys = {1, 2};
  const std::vector<int> rows = {3};
  EXPECT_EQ(TrainingSample::Create(keys, rows, 10).status().code(),
            absl::StatusCode::kInvalidArgument);
  const std::vector<int> rows2 = {3, 4};
  EXPECT_EQ(TrainingSample::Create(keys, rows2, 0).status().code(),
            absl::StatusCode::kInvalidArgument);
  absl::StatusOr<TrainingSample> s = TrainingSample::Create(keys, rows2, 10);
  ASSERT_TRUE(s.ok());
  EXPECT_EQ(s->Take(0, testing::RandomDescriptors(4, 2, 1)).code(),
            absl::StatusCode::kInvalidArgument);  // 4 rows, 3 announced
  EXPECT_EQ(s->Take(2, testing::RandomDescriptors(3, 2, 1)).code(),
            absl::StatusCode::kInvalidArgument);  // no view 2
  EXPECT_TRUE(s->Take(0, testing::RandomDescriptors(3, 2, 1)).ok());
  EXPECT_EQ(s->Take(0, testing::RandomDescriptors(3, 2, 1)).code(),
            absl::StatusCode::kInvalidArgument);  // twice
}

// Model::Build on a reordered catalog trains a bit-identical tree.
TEST(TrainingSampleTest, ModelBuildDoesNotDependOnTheCatalogOrder) {
  ModelOptions o = testing::SmallModelOptions();
  o.max_training_descriptors = 1500;  // subsampled
  const std::vector<std::string>& names = testing::SampleCatalog();
  std::vector<std::string> reversed(names.rbegin(), names.rend());
  std::unique_ptr<Model> a = testing::BuildSampleModel(names, o);
  std::unique_ptr<Model> b = testing::BuildSampleModel(reversed, o);
  ASSERT_TRUE(a && b);
  EXPECT_EQ(a->tree().Serialize(), b->tree().Serialize());
}

}  // namespace
}  // namespace odu::core
