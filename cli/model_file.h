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
#include "odu/client/client.h"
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
// The file an --annotate picture of image `index` of `count` goes to: `base` for one image,
// else STEM-N.EXT (N from 1; ".jpg" when `base` has no extension).
std::string AnnotationPath(const std::string& base, size_t index, size_t count);
// Where the labels of an --annotate picture go: one rectangle of `sizes[i]` per anchor (the
// object's outline or box bounds), above the anchor where there is room, else inside its top,
// each entirely inside `image` (when it fits) and overlapping no other label (moved down, then
// up, in steps of its height until it does not; a label with no free place left keeps its
// first place). Same order as the anchors.
std::vector<cv::Rect> PlaceLabels(const std::vector<cv::Rect>& anchors,
                                  const std::vector<cv::Size>& sizes, cv::Size image);
// The --annotate picture of a recognition, offline and online alike: with evidence, each
// cluster's keypoints as circles in a hue of their own (the paper's figs. 4 and 7), keypoints
// in no cluster as small grey dots and each accepted object's matched keypoints as filled
// green dots; each accepted object's outline (the view's corners through the verified model)
// in green, the box of its matched keypoints thin in orange, its label and confidence where
// PlaceLabels puts it; "unknown" in red at the top left.
void DrawRecognition(cv::Mat* image, const client::Recognition& r);
// An offline recognition in the client's types, so that a model file's answers are drawn and
// written as JSON like a server's (docs/CLI.md). With `evidence`, its keypoints and clusters.
client::Recognition ToClientRecognition(const core::Recognition& r, bool evidence);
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
