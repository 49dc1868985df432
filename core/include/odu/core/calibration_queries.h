// The queries a model's confidence is fitted on (Model::Calibrate), made the same way by the
// offline build (`odufinder build`) and the service's retrain: perspective warps of catalog
// images (MakeCalibrationImage), drawn evenly from the views in their canonical order
// (training_sample.h), so that a library calibrates the same whatever order its views came in.
#pragma once

#include <cstdint>
#include <functional>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "odu/core/recognizer.h"

namespace odu::core {

struct CalibrationSource {
  std::string label;
  uint64_t view_id = 0;  // the model's id of the view the image belongs to
};

struct CalibrationSampling {
  int queries = 200;  // k, the number of warped queries (0: none)
  uint64_t seed = 7;  // query j is warped with seed + j
  int threads = 1;    // threads extracting the queries' features
};

// Query j (0 <= j < k) warps the image of views[j * n / k] when k <= n (each view at most
// once, evenly spread), else views[j % n] (several warps of each view, so that a small catalog
// still gives enough samples); `views` are in canonical order, n = views.size().
// `load_image(view_id)` gives a view's image: NOT_FOUND means the view is gone (deleted while a
// retrain ran) and skips its query; any other error fails the call. `cancelled`, polled before
// each query, makes it CANCELLED. `progress(done, k)` is called after each query (serialized).
// The queries come back in order of j, the skipped ones left out.
absl::StatusOr<std::vector<Model::CalibrationQuery>> MakeCalibrationQueries(
    const std::vector<CalibrationSource>& views, const CalibrationSampling& sampling,
    const FeatureOptions& features,
    const std::function<absl::StatusOr<cv::Mat>(uint64_t view_id)>& load_image,
    const std::function<bool()>& cancelled = nullptr,
    const std::function<void(size_t done, size_t total)>& progress = nullptr);

struct CalibrationFit {
  size_t samples = 0;  // of the fit (Model::Calibrate's count)
  bool fitted = false;
  std::string reason;  // when not fitted: why the uncalibrated prior stays
};

// Fits `model`'s confidence on `queries`. INVALID_ARGUMENT for invalid options. When the queries
// cannot give a fit (fewer than 10 samples, or one outcome only, as with a one-object library)
// the model keeps the uncalibrated prior and the result says why; other errors are returned.
absl::StatusOr<CalibrationFit> FitCalibration(Model& model,
                                              const std::vector<Model::CalibrationQuery>& queries,
                                              const RecognizerOptions& options);

}  // namespace odu::core
