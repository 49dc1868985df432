// Reading and writing model files and images for the offline CLI.
#pragma once

#include <atomic>
#include <functional>
#include <memory>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "catalog.h"
#include "odu/core/recognizer.h"

namespace odu::cli {

// Writes through a temporary file and rename, so a crash never leaves half a model.
absl::Status SaveModel(const core::Model& model, const std::string& path);
absl::StatusOr<std::unique_ptr<core::Model>> LoadModel(const std::string& path);

// imread with a clear error naming the path.
absl::StatusOr<cv::Mat> ReadImage(const std::string& path);

// An --annotate path checked before any work: INVALID_ARGUMENT naming it when OpenCV has no
// writer for its extension, NOT_FOUND when its folder does not exist.
absl::Status CheckAnnotatePath(const std::string& path);
// Line thickness for drawing on `image`: 1 up to a 600-pixel diagonal, more on larger images.
int AnnotationThickness(const cv::Mat& image);
// One accepted object on an --annotate picture (offline and online draw alike): its outline
// (the view's corners through the verified homography; may be empty) in green, the box of its
// matched keypoints thin in orange, and `text` above the outline, kept inside the picture.
void DrawObject(cv::Mat* image, const std::vector<cv::Point>& outline, const cv::Rect& box,
                const std::string& text);
// "unknown" in red at the top left.
void DrawUnknown(cv::Mat* image);
// cv::imwrite with the errors it can raise (a cv::Exception, or false) as a status naming `path`.
absl::Status WriteImage(const std::string& path, const cv::Mat& image);

// Features of every entry's image, in order, with `threads` workers; progress(done, total).
absl::StatusOr<std::vector<core::Features>> ExtractAll(
    const std::vector<ManifestEntry>& entries, const core::FeatureOptions& options, int threads,
    const std::function<void(size_t, size_t)>& progress = nullptr);

struct BuildSettings {
  core::ModelOptions model;
  core::RecognizerOptions recognizer;
  int threads = 2;
  // Warped catalog images for calibration (MakeCalibrationImage), spread evenly over the
  // catalog (several per view when it is small); 0 = no calibration.
  int calibration_queries = 200;
  uint64_t calibration_seed = 7;
};

// Extracts, trains the tree, indexes the catalog and calibrates the confidence model.
// progress(phase, done, total).
absl::StatusOr<std::unique_ptr<core::Model>> BuildFromManifest(
    const std::vector<ManifestEntry>& catalog, const BuildSettings& settings,
    const std::function<void(const std::string&, uint64_t, uint64_t)>& progress = nullptr);

// A steady-clock Clock for recognition timings.
class SteadyClock : public core::Clock {
 public:
  double NowMs() const override;
};

}  // namespace odu::cli
