#include "odu/core/calibration_queries.h"

#include <atomic>
#include <optional>

#include "absl/strings/str_cat.h"
#include "odu/core/calibration.h"
#include "odu/core/mutex.h"
#include "odu/core/thread_pool.h"

namespace odu::core {

absl::StatusOr<std::vector<Model::CalibrationQuery>> MakeCalibrationQueries(
    const std::vector<CalibrationSource>& views, const CalibrationSampling& sampling,
    const FeatureOptions& features,
    const std::function<absl::StatusOr<cv::Mat>(uint64_t view_id)>& load_image,
    const std::function<bool()>& cancelled,
    const std::function<void(size_t done, size_t total)>& progress) {
  if (sampling.queries < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("calibration queries is ", sampling.queries, ", must be >= 0"));
  }
  const size_t n = views.size();
  const size_t k = n == 0 ? 0 : static_cast<size_t>(sampling.queries);
  std::vector<std::optional<Model::CalibrationQuery>> made(k);
  std::vector<absl::Status> failed(k);
  std::atomic<bool> stop{false};
  Mutex progress_mu;
  size_t done = 0;
  ParallelFor(k, sampling.threads, [&](size_t j, int) {
    if (stop.load() || (cancelled && cancelled())) {
      stop = true;
      return;
    }
    const CalibrationSource& v = views[k <= n ? j * n / k : j % n];
    absl::StatusOr<cv::Mat> image = load_image(v.view_id);
    if (absl::IsNotFound(image.status())) {
      // gone: no query
    } else if (!image.ok()) {
      failed[j] = image.status();
      stop = true;
    } else {
      absl::StatusOr<Features> f =
          ExtractFeatures(MakeCalibrationImage(*image, sampling.seed + j), features);
      if (!f.ok()) {
        failed[j] = absl::Status(
            f.status().code(),
            absl::StrCat("calibration query from view ", v.view_id, ": ", f.status().message()));
        stop = true;
      } else {
        made[j] = Model::CalibrationQuery{v.label, *std::move(f), v.view_id};
      }
    }
    if (progress) {
      MutexLock l(&progress_mu);
      progress(++done, k);
    }
  });
  for (const absl::Status& s : failed) {
    if (!s.ok()) return s;  // the first query's error, in order of j
  }
  if (stop.load()) return absl::CancelledError("cancelled while making calibration queries");
  std::vector<Model::CalibrationQuery> queries;
  queries.reserve(k);
  for (std::optional<Model::CalibrationQuery>& q : made) {
    if (q) queries.push_back(*std::move(q));
  }
  return queries;
}

absl::StatusOr<CalibrationFit> FitCalibration(Model& model,
                                              const std::vector<Model::CalibrationQuery>& queries,
                                              const RecognizerOptions& options) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  absl::StatusOr<size_t> samples = model.Calibrate(queries, options);
  CalibrationFit fit;
  if (samples.ok()) {
    fit.samples = *samples;
    fit.fitted = true;
    return fit;
  }
  // With valid options, Calibrate's INVALID_ARGUMENT is ConfidenceModel::Fit's: too few samples
  // or a single outcome. The model is left as it was before the call: uncalibrated.
  if (!absl::IsInvalidArgument(samples.status())) return samples.status();
  model.SetCalibration(ConfidenceModel());
  fit.reason = std::string(samples.status().message());
  return fit;
}

}  // namespace odu::core
