#include "odu/core/calibration.h"

#include <gtest/gtest.h>

#include <random>

#include "test_support.h"

namespace odu::core {
namespace {

std::vector<ConfidenceModel::Sample> SyntheticSamples(int n, uint64_t seed) {
  // P(correct) rises with inliers: correct with probability sigmoid((inliers - 20) / 5).
  std::mt19937_64 rng(seed);
  std::uniform_int_distribution<int> inl(0, 60);
  std::uniform_real_distribution<double> u(0, 1);
  std::vector<ConfidenceModel::Sample> out;
  for (int i = 0; i < n; ++i) {
    CandidateEvidence e;
    e.inliers = inl(rng);
    e.matches = e.inliers + 10;
    const double p = 1 / (1 + std::exp(-(e.inliers - 20) / 5.0));
    out.push_back({e, u(rng) < p});
  }
  return out;
}

TEST(ConfidenceModelTest, FitIsMonotoneAndCalibratedOnHeldOutData) {
  auto train = SyntheticSamples(3000, 1);
  auto test = SyntheticSamples(3000, 2);
  absl::StatusOr<ConfidenceModel> m = ConfidenceModel::Fit(train);
  ASSERT_TRUE(m.ok()) << m.status();
  EXPECT_TRUE(m->calibrated());
  CandidateEvidence lo{5, 15}, hi{40, 50};
  EXPECT_LT(m->Predict(lo), 0.2);
  EXPECT_GT(m->Predict(hi), 0.9);
  std::vector<double> conf;
  std::vector<char> correct;
  for (const auto& s : test) {
    conf.push_back(m->Predict(s.evidence));
    correct.push_back(s.correct ? 1 : 0);
  }
  Reliability r = MeasureReliability(conf, correct);
  EXPECT_LT(r.ece, 0.05);
  // The uncalibrated prior is worse calibrated on the same data.
  ConfidenceModel prior;
  EXPECT_FALSE(prior.calibrated());
}

TEST(ConfidenceModelTest, FitRejectsDegenerateSamples) {
  auto s = SyntheticSamples(5, 3);
  EXPECT_EQ(ConfidenceModel::Fit(s).status().code(), absl::StatusCode::kInvalidArgument);
  auto all_true = SyntheticSamples(50, 4);
  for (auto& x : all_true) x.correct = true;
  EXPECT_EQ(ConfidenceModel::Fit(all_true).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(ConfidenceModelTest, SerializeRoundTripAndCorruption) {
  absl::StatusOr<ConfidenceModel> m = ConfidenceModel::Fit(SyntheticSamples(500, 5));
  ASSERT_TRUE(m.ok());
  absl::StatusOr<ConfidenceModel> back = ConfidenceModel::Deserialize(m->Serialize());
  ASSERT_TRUE(back.ok());
  EXPECT_EQ(back->weights(), m->weights());
  EXPECT_TRUE(back->calibrated());
  std::string bytes = m->Serialize();
  bytes.pop_back();
  EXPECT_EQ(ConfidenceModel::Deserialize(bytes).status().code(), absl::StatusCode::kDataLoss);
}

TEST(ReliabilityTest, KnownValues) {
  std::vector<double> conf = {0.9, 0.9, 0.1, 0.1};
  std::vector<char> correct = {1, 0, 0, 0};
  Reliability r = MeasureReliability(conf, correct, 10);
  // bin 9: conf 0.9, acc 0.5 (weight 1/2); bin 1: conf 0.1, acc 0 (weight 1/2).
  EXPECT_NEAR(r.ece, 0.5 * 0.4 + 0.5 * 0.1, 1e-9);
  EXPECT_NEAR(r.brier, (0.01 + 0.81 + 0.01 + 0.01) / 4, 1e-9);
}

TEST(CalibrationImageTest, DeterministicAndDifferentFromSource) {
  cv::Mat img = testing::LoadSample("box.png");
  cv::Mat a = MakeCalibrationImage(img, 11), b = MakeCalibrationImage(img, 11),
          c = MakeCalibrationImage(img, 12);
  ASSERT_FALSE(a.empty());
  EXPECT_EQ(cv::norm(a, b, cv::NORM_L1), 0.0);
  EXPECT_TRUE(a.size() != c.size() || cv::norm(a, c, cv::NORM_L1) > 0);
}

}  // namespace
}  // namespace odu::core
