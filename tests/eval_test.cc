// Accuracy on the real datasets (../shared/data or $ODU_DATA), with the shipped defaults.
// Each test skips with a message when the data is absent. The bounds are regression guards a
// little below what docs/EVALUATION.md reports, not the targets themselves.
#include "eval.h"

#include <gtest/gtest.h>

#include "catalog.h"
#include "model_file.h"
#include "test_support.h"

namespace odu::cli {
namespace {

// --annotate (model_file.h): labels inside the picture and clear of each other, however the
// objects crowd; the evidence drawn where the keypoints are.
TEST(Annotate, LabelsStayInsideThePictureAndDoNotOverlap) {
  const cv::Size image(320, 240);
  // Five objects with the same top left (stacked views), one at the right edge, one at the
  // bottom edge, one above the top.
  std::vector<cv::Rect> anchors(5, cv::Rect(40, 60, 100, 80));
  anchors.emplace_back(300, 100, 60, 60);
  anchors.emplace_back(10, 235, 50, 50);
  anchors.emplace_back(100, -30, 50, 50);
  const std::vector<cv::Size> sizes(anchors.size(), cv::Size(90, 18));
  const std::vector<cv::Rect> at = PlaceLabels(anchors, sizes, image);
  ASSERT_EQ(at.size(), anchors.size());
  for (size_t i = 0; i < at.size(); ++i) {
    EXPECT_EQ(at[i].size(), sizes[i]);
    EXPECT_EQ(at[i] & cv::Rect(cv::Point(0, 0), image), at[i]) << i << " leaves the picture";
    for (size_t j = 0; j < i; ++j) EXPECT_EQ((at[i] & at[j]).area(), 0) << i << " overlaps " << j;
  }
  // Room above the anchor: just above it.
  EXPECT_EQ(PlaceLabels({cv::Rect(50, 100, 10, 10)}, {cv::Size(30, 10)}, image)[0],
            cv::Rect(50, 86, 30, 10));
}

TEST(Annotate, DrawsClustersMatchedKeypointsOutlineAndUnknown) {
  client::Recognition r;
  r.unknown = false;
  client::Evidence& e = r.evidence.emplace();
  e.keypoints = {{20, 20, 8}, {60, 60, 8}, {100, 100, 8}};
  e.clusters = {{0}};
  client::Detection& d = r.detections.emplace_back();
  d.label = "box";
  d.accepted = true;
  d.confidence = 0.9;
  d.box = client::Box{50, 50, 60, 60};
  d.outline = {{45, 45}, {115, 45}, {115, 115}, {45, 115}};
  d.matched_keypoints = {1, 7};  // 7 is out of range: ignored, not a crash
  cv::Mat img(160, 160, CV_8UC3, cv::Scalar(0, 0, 0));
  DrawRecognition(&img, r);
  EXPECT_EQ(img.at<cv::Vec3b>(60, 60), cv::Vec3b(0, 255, 0)) << "matched keypoint, filled green";
  EXPECT_EQ(img.at<cv::Vec3b>(80, 45)[1], 255) << "the outline's left edge, green";
  EXPECT_NE(img.at<cv::Vec3b>(20, 24), cv::Vec3b(0, 0, 0)) << "cluster 0's circle";
  EXPECT_GT(cv::countNonZero(img(cv::Rect(97, 97, 7, 7)).reshape(1)), 0)
      << "a keypoint in no cluster, a small grey ring";
  cv::Mat unknown(160, 160, CV_8UC3, cv::Scalar(0, 0, 0));
  DrawRecognition(&unknown, client::Recognition{});
  EXPECT_GT(cv::countNonZero(unknown.reshape(1)), 0) << "\"unknown\" written";
}

EvalReport BuildAndEval(const std::string& catalog, const std::string& queries, bool ukbench) {
  absl::StatusOr<std::vector<ManifestEntry>> c = ReadManifest(catalog);
  EXPECT_TRUE(c.ok()) << c.status();
  absl::StatusOr<std::vector<ManifestEntry>> q = ReadManifest(queries);
  EXPECT_TRUE(q.ok()) << q.status();
  if (!c.ok() || !q.ok()) return {};
  BuildSettings settings;
  absl::StatusOr<std::unique_ptr<core::Model>> model = BuildFromManifest(*c, settings);
  EXPECT_TRUE(model.ok()) << model.status();
  if (!model.ok()) return {};
  EvalOptions options;
  options.recognizer = settings.recognizer;
  options.ukbench = ukbench;
  options.threads = 2;
  absl::StatusOr<EvalReport> report = Evaluate(**model, *q, options);
  EXPECT_TRUE(report.ok()) << report.status();
  if (!report.ok()) return {};
  std::cout << catalog << " -> " << queries << "\n" << report->ToTable();
  return *report;
}

#define REQUIRE_DATA(dir)                                   \
  std::optional<std::string> dir = odu::testing::DataDir(); \
  if (!dir) GTEST_SKIP() << "real datasets not found (../shared/data or $ODU_DATA)"

TEST(EvalOnRealData, SmvsDvdClosedSet) {
  REQUIRE_DATA(data);
  EvalReport r =
      BuildAndEval(*data + "/smvs-dvd/catalog.tsv", *data + "/smvs-dvd/queries.tsv", false);
  EXPECT_EQ(r.queries, 100);
  EXPECT_GE(r.recall_at_1, 0.95);
}

TEST(EvalOnRealData, SmvsDvdOpenSet) {
  REQUIRE_DATA(data);
  EvalReport r = BuildAndEval(*data + "/smvs-dvd/catalog-open.tsv",
                              *data + "/smvs-dvd/queries-open.tsv", false);
  EXPECT_EQ(r.unknown, 20);
  EXPECT_LE(r.false_accept_rate,
            0.05);  // the target: FAR <= 5 % at FRR <= 5 % (measured 0 / 1.25 %)
  EXPECT_LE(r.false_reject_rate, 0.05);
}

TEST(EvalOnRealData, GroceryIconicCatalog) {
  REQUIRE_DATA(data);
  EvalReport r = BuildAndEval(*data + "/grocery-packages/catalog-iconic.tsv",
                              *data + "/grocery-packages/queries-test.tsv", false);
  EXPECT_GT(r.queries, 100);
  EXPECT_GE(r.ranking_recall_at_1, 0.75);  // measured 0.786
  EXPECT_GE(r.recall_at_1, 0.74);          // accepted; measured 0.766 (brute force by count 0.752)
}

TEST(EvalOnRealData, UkbenchSample) {
  REQUIRE_DATA(data);
  EvalReport r = BuildAndEval(*data + "/ukbench-sample/catalog.tsv",
                              *data + "/ukbench-sample/queries.tsv", true);
  EXPECT_EQ(r.queries, 56);
  EXPECT_GE(r.ukbench_score, 3.7);
}

}  // namespace
}  // namespace odu::cli
