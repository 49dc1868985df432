#include "odu/core/calibration.h"

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "byte_io.h"

namespace odu::core {

namespace {
constexpr uint32_t kCalibrationVersion = 1;
double Sigmoid(double z) { return 1.0 / (1.0 + std::exp(-z)); }
}  // namespace

ConfidenceModel::ConfidenceModel() {
  // 0.5 at 15 inliers, about 0.94 at 40: a prior, not a calibration.
  w_ = {-3.0 * std::log1p(15.0), 3.0, 0.0};
}

std::array<double, ConfidenceModel::kNumFeatures> ConfidenceModel::Features(
    const CandidateEvidence& e) {
  const double ratio = e.matches > 0 ? static_cast<double>(e.inliers) / e.matches : 0.0;
  return {1.0, std::log1p(std::max(0, e.inliers)), ratio};
}

double ConfidenceModel::Predict(const CandidateEvidence& e) const {
  const auto x = Features(e);
  double z = 0;
  for (int i = 0; i < kNumFeatures; ++i) z += w_[i] * x[i];
  return Sigmoid(z);
}

absl::StatusOr<ConfidenceModel> ConfidenceModel::Fit(std::span<const Sample> samples, double l2) {
  if (samples.size() < 10) {
    return absl::InvalidArgumentError(
        absl::StrCat("calibration needs at least 10 samples, got ", samples.size()));
  }
  size_t positives = 0;
  for (const Sample& s : samples) positives += s.correct ? 1 : 0;
  if (positives == 0 || positives == samples.size()) {
    return absl::InvalidArgumentError(absl::StrCat("calibration needs both outcomes; got ",
                                                   positives, " correct of ", samples.size()));
  }
  const int n = static_cast<int>(samples.size());
  Eigen::MatrixXd x(n, kNumFeatures);
  Eigen::VectorXd y(n);
  for (int i = 0; i < n; ++i) {
    const auto f = Features(samples[i].evidence);
    for (int j = 0; j < kNumFeatures; ++j) x(i, j) = f[j];
    y(i) = samples[i].correct ? 1.0 : 0.0;
  }
  Eigen::VectorXd w = Eigen::VectorXd::Zero(kNumFeatures);
  for (int iter = 0; iter < 50; ++iter) {
    Eigen::VectorXd p = (x * w).unaryExpr([](double z) { return Sigmoid(z); });
    Eigen::VectorXd grad = x.transpose() * (p - y);
    Eigen::MatrixXd hess = x.transpose() * (p.array() * (1 - p.array())).matrix().asDiagonal() * x;
    // The bias is not regularized.
    for (int j = 1; j < kNumFeatures; ++j) {
      grad(j) += l2 * n * w(j);
      hess(j, j) += l2 * n;
    }
    hess.diagonal().array() += 1e-9;
    Eigen::VectorXd step = hess.ldlt().solve(grad);
    w -= step;
    if (step.norm() < 1e-9) break;
  }
  ConfidenceModel m;
  for (int j = 0; j < kNumFeatures; ++j) m.w_[j] = w(j);
  m.calibrated_ = true;
  return m;
}

std::string ConfidenceModel::Serialize() const {
  internal::ByteWriter out;
  out.U32(kCalibrationVersion);
  out.U8(calibrated_ ? 1 : 0);
  for (double v : w_) out.F64(v);
  return out.data();
}

absl::StatusOr<ConfidenceModel> ConfidenceModel::Deserialize(std::string_view bytes) {
  internal::ByteReader in(bytes);
  const uint32_t version = in.U32();
  if (in.ok() && version != kCalibrationVersion) {
    return absl::DataLossError(absl::StrCat("calibration format version ", version,
                                            " is not supported (expected ", kCalibrationVersion,
                                            ")"));
  }
  ConfidenceModel m;
  m.calibrated_ = in.U8() != 0;
  for (double& v : m.w_) v = in.F64();
  if (!in.ok() || in.remaining() != 0) {
    return absl::DataLossError(absl::StrCat("calibration block is ", bytes.size(),
                                            " bytes, expected ", 4 + 1 + 8 * kNumFeatures));
  }
  for (double v : m.w_) {
    if (!std::isfinite(v)) return absl::DataLossError("calibration weight is not finite");
  }
  return m;
}

Reliability MeasureReliability(std::span<const double> confidence, std::span<const char> correct,
                               int bins) {
  Reliability r;
  r.bins.resize(std::max(1, bins));
  const size_t n = std::min(confidence.size(), correct.size());
  if (n == 0) return r;
  std::vector<double> sum_conf(r.bins.size(), 0), sum_acc(r.bins.size(), 0);
  for (size_t i = 0; i < n; ++i) {
    const double p = std::clamp(confidence[i], 0.0, 1.0);
    const int b =
        std::min(static_cast<int>(p * r.bins.size()), static_cast<int>(r.bins.size()) - 1);
    sum_conf[b] += p;
    sum_acc[b] += correct[i] ? 1 : 0;
    r.bins[b].count++;
    r.brier += (p - (correct[i] ? 1 : 0)) * (p - (correct[i] ? 1 : 0));
  }
  r.brier /= static_cast<double>(n);
  for (size_t b = 0; b < r.bins.size(); ++b) {
    if (r.bins[b].count == 0) continue;
    r.bins[b].mean_confidence = sum_conf[b] / r.bins[b].count;
    r.bins[b].accuracy = sum_acc[b] / r.bins[b].count;
    r.ece += static_cast<double>(r.bins[b].count) / n *
             std::abs(r.bins[b].accuracy - r.bins[b].mean_confidence);
  }
  return r;
}

}  // namespace odu::core

namespace odu::core {

cv::Mat MakeCalibrationImage(const cv::Mat& image, uint64_t seed) {
  // SplitMix64: the same sequence on every platform, unlike std:: distributions.
  uint64_t state = seed;
  auto next = [&state]() {
    uint64_t z = (state += 0x9e3779b97f4a7c15ULL);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
  };
  auto uniform = [&](double lo, double hi) {
    return lo + (hi - lo) * (static_cast<double>(next() >> 11) * 0x1.0p-53);
  };
  cv::Mat src_img;
  if (image.channels() == 1) {
    cv::cvtColor(image, src_img, cv::COLOR_GRAY2BGR);
  } else {
    src_img = image;
  }
  const float w = static_cast<float>(src_img.cols), h = static_cast<float>(src_img.rows);
  // The object fills part of a larger frame, as in a photo taken of it.
  const double frame = uniform(1.1, 1.7);
  const double s = uniform(0.4, 1.1);
  const cv::Size size(std::max(32, static_cast<int>(w * s * frame)),
                      std::max(32, static_cast<int>(h * s * frame)));
  const double ox = uniform(0.0, size.width - w * s), oy = uniform(0.0, size.height - h * s);
  const cv::Point2f src[4] = {{0, 0}, {w, 0}, {w, h}, {0, h}};
  cv::Point2f dst[4];
  for (int i = 0; i < 4; ++i) {
    dst[i] = cv::Point2f(static_cast<float>(ox + (src[i].x + uniform(-0.2, 0.2) * w) * s),
                         static_cast<float>(oy + (src[i].y + uniform(-0.2, 0.2) * h) * s));
  }
  // Clutter around it: random shapes with their own keypoints.
  cv::Mat out(size, CV_8UC3, cv::Scalar(uniform(0, 255), uniform(0, 255), uniform(0, 255)));
  auto random_shapes = [&](cv::Mat& canvas, cv::Rect area, int count) {
    for (int i = 0; i < count; ++i) {
      const cv::Point c(area.x + static_cast<int>(uniform(0, area.width)),
                        area.y + static_cast<int>(uniform(0, area.height)));
      const cv::Scalar col(uniform(0, 255), uniform(0, 255), uniform(0, 255));
      const int r = static_cast<int>(uniform(2, 0.08 * (area.width + area.height)));
      if (next() % 2 == 0) {
        cv::circle(canvas, c, r, col, cv::FILLED);
      } else {
        cv::rectangle(canvas, c, c + cv::Point(r, static_cast<int>(uniform(2, r + 3))), col,
                      cv::FILLED);
      }
    }
  };
  random_shapes(out, cv::Rect(0, 0, size.width, size.height), 60);
  cv::Mat mask(src_img.size(), CV_8UC1, cv::Scalar(255)), warped, warped_mask;
  const cv::Mat hom = cv::getPerspectiveTransform(src, dst);
  cv::warpPerspective(src_img, warped, hom, size, cv::INTER_LINEAR);
  cv::warpPerspective(mask, warped_mask, hom, size, cv::INTER_NEAREST);
  warped.copyTo(out, warped_mask);
  // Occlusion of up to a quarter of the object.
  if (next() % 2 == 0) {
    const cv::Rect box = cv::boundingRect(std::vector<cv::Point2f>(dst, dst + 4)) &
                         cv::Rect(0, 0, size.width, size.height);
    const int ow = static_cast<int>(box.width * uniform(0.2, 0.5));
    const int oh = static_cast<int>(box.height * uniform(0.2, 0.5));
    const cv::Rect occ(box.x + static_cast<int>(uniform(0, box.width - ow)),
                       box.y + static_cast<int>(uniform(0, box.height - oh)), ow, oh);
    out(occ).setTo(cv::Scalar(uniform(0, 255), uniform(0, 255), uniform(0, 255)));
    random_shapes(out, occ, 5);
  }
  // Specular glare: a bright blurred ellipse.
  if (next() % 3 == 0) {
    cv::Mat glare(size, CV_8UC3, cv::Scalar::all(0));
    cv::ellipse(glare,
                cv::Point(static_cast<int>(uniform(0, size.width)),
                          static_cast<int>(uniform(0, size.height))),
                cv::Size(static_cast<int>(uniform(10, size.width / 4.0)),
                         static_cast<int>(uniform(10, size.height / 4.0))),
                uniform(0, 180), 0, 360, cv::Scalar::all(uniform(120, 255)), cv::FILLED);
    cv::GaussianBlur(glare, glare, cv::Size(0, 0), 8);
    cv::add(out, glare, out);
  }
  out.convertTo(out, -1, uniform(0.6, 1.3), uniform(-40, 40));
  // Resolution loss (a small, distant object in a phone photo), then focus or motion blur.
  const double detail = uniform(0.3, 1.0);
  if (detail < 0.9) {
    cv::Mat low;
    cv::resize(out, low, cv::Size(), detail, detail, cv::INTER_AREA);
    cv::resize(low, out, size, 0, 0, cv::INTER_LINEAR);
  }
  if (next() % 3 == 0) {
    const int len = 3 + static_cast<int>(next() % 7);
    cv::Mat kernel = cv::Mat::zeros(len, len, CV_32F);
    cv::line(kernel, cv::Point(0, static_cast<int>(next() % len)),
             cv::Point(len - 1, static_cast<int>(next() % len)), cv::Scalar(1.0));
    kernel /= cv::sum(kernel)[0];
    cv::filter2D(out, out, -1, kernel);
  } else {
    const double sigma = uniform(0.0, 2.0);
    if (sigma > 0.3) cv::GaussianBlur(out, out, cv::Size(0, 0), sigma);
  }
  cv::Mat noise(size, CV_16SC3);
  cv::RNG rng(next());
  rng.fill(noise, cv::RNG::NORMAL, 0, uniform(0, 8));
  cv::Mat out16;
  out.convertTo(out16, CV_16SC3);
  out16 += noise;
  out16.convertTo(out, CV_8UC3);
  std::vector<uint8_t> jpeg;
  cv::imencode(".jpg", out, jpeg, {cv::IMWRITE_JPEG_QUALITY, static_cast<int>(uniform(30, 85))});
  return cv::imdecode(jpeg, cv::IMREAD_COLOR);
}

}  // namespace odu::core
