// Confidence calibration: the paper's "probabilistic comparison" made measurable. A logistic
// model (Platt 1999) maps a candidate's evidence to P(the candidate is the right object),
// fitted on samples the model library makes of itself (cross-validation over catalog views,
// see Model::Calibrate), so that a caller can read 0.9 as "right about 9 times in 10".
#pragma once

#include <array>
#include <opencv2/core.hpp>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"

namespace odu::core {

// What a candidate object is judged on: the geometric evidence of its best view. The
// retrieval score is not used: its scale shifts between clean catalog views and cluttered
// photos (measured: calibration on warped views then overrated it), while the inlier count and
// ratio carry over.
struct CandidateEvidence {
  int inliers = 0;  // RANSAC inliers of its best verified view (0 when unverified)
  int matches = 0;  // orientation-consistent ratio-test matches of that view
};

class ConfidenceModel {
 public:
  static constexpr int kNumFeatures = 3;  // bias, log1p(inliers), inliers / matches
  struct Sample {
    CandidateEvidence evidence;
    bool correct = false;
  };
  // An uncalibrated default: a fixed prior on inliers alone (logistic in log1p(inliers),
  // 0.5 at 15 inliers). Used until Fit has run; Model reports whether it is calibrated.
  ConfidenceModel();

  // L2-regularized logistic regression by Newton's method. INVALID_ARGUMENT with fewer than
  // 10 samples or when all samples have the same outcome.
  static absl::StatusOr<ConfidenceModel> Fit(std::span<const Sample> samples, double l2 = 1e-4);

  // P(correct) in [0, 1].
  double Predict(const CandidateEvidence& e) const;
  bool calibrated() const { return calibrated_; }
  const std::array<double, kNumFeatures>& weights() const { return w_; }

  std::string Serialize() const;
  static absl::StatusOr<ConfidenceModel> Deserialize(std::string_view bytes);

 private:
  static std::array<double, kNumFeatures> Features(const CandidateEvidence& e);
  std::array<double, kNumFeatures> w_{};
  bool calibrated_ = false;
};

// Reliability of probabilities against outcomes (correct[i] != 0 when right): expected calibration
// error over `bins` equal-width bins, and the per-bin mean prediction / accuracy / count.
struct ReliabilityBin {
  double mean_confidence = 0;
  double accuracy = 0;
  int count = 0;
};
struct Reliability {
  double ece = 0;    // sum_b (n_b / n) |acc_b - conf_b|
  double brier = 0;  // mean (p - y)^2
  std::vector<ReliabilityBin> bins;
};
Reliability MeasureReliability(std::span<const double> confidence, std::span<const char> correct,
                               int bins = 10);

}  // namespace odu::core

namespace odu::core {
// A held-out stand-in for a real photo of a catalog image: the image, perspective-warped
// (corners moved by up to 20 %) and scaled 0.4-1.1, placed in a larger frame of random clutter,
// half the time partly occluded, sometimes with a specular highlight, then changed in
// brightness and contrast, reduced in resolution (x0.3-1), blurred (focus or motion), noised
// and JPEG-encoded at quality 30-85. Deterministic for
// a seed. For calibration only, never as a test of accuracy.
cv::Mat MakeCalibrationImage(const cv::Mat& image, uint64_t seed);
}  // namespace odu::core
