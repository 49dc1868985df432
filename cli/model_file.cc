#include "model_file.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "absl/strings/str_cat.h"
#include "odu/core/calibration_queries.h"
#include "odu/core/model_io.h"
#include "odu/core/mutex.h"
#include "odu/core/thread_pool.h"
#include "odu/core/training_sample.h"

namespace odu::cli {

double SteadyClock::NowMs() const {
  return std::chrono::duration<double, std::milli>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

absl::Status SaveModel(const core::Model& model, const std::string& path) {
  const std::string bytes = core::SerializeModel(model);
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    if (!out) return absl::PermissionDeniedError(absl::StrCat("cannot write ", tmp));
    out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    out.flush();
    if (!out) return absl::DataLossError(absl::StrCat("writing ", tmp, " failed (disk full?)"));
  }
  std::error_code ec;
  std::filesystem::rename(tmp, path, ec);
  if (ec)
    return absl::InternalError(
        absl::StrCat("cannot rename ", tmp, " to ", path, ": ", ec.message()));
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<core::Model>> LoadModel(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open model ", path));
  std::ostringstream buf;
  buf << in.rdbuf();
  absl::StatusOr<std::unique_ptr<core::Model>> model = core::DeserializeModel(buf.str());
  if (!model.ok()) {
    return absl::Status(model.status().code(), absl::StrCat(path, ": ", model.status().message()));
  }
  return model;
}

absl::StatusOr<cv::Mat> ReadImage(const std::string& path) {
  if (!std::filesystem::exists(path))
    return absl::NotFoundError(absl::StrCat("no such image: ", path));
  cv::Mat img;
  try {
    img = cv::imread(path, cv::IMREAD_COLOR);
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat("cannot decode ", path, ": ", e.what()));
  }
  if (img.empty()) return absl::InvalidArgumentError(absl::StrCat("cannot decode image ", path));
  return img;
}

absl::Status CheckAnnotatePath(const std::string& path) {
  const std::filesystem::path p(path);
  const std::string ext = p.extension().string();
  bool writer = false;
  try {
    writer = !ext.empty() && cv::haveImageWriter(path);
  } catch (const cv::Exception&) {
    writer = false;
  }
  if (!writer) {
    return absl::InvalidArgumentError(absl::StrCat("--annotate ", path,
                                                   ": no image format for the extension '", ext,
                                                   "' (use .jpg, .png, .bmp, .tif or .webp)"));
  }
  const std::filesystem::path dir = p.has_parent_path() ? p.parent_path() : ".";
  std::error_code ec;
  if (!std::filesystem::is_directory(dir, ec)) {
    return absl::NotFoundError(
        absl::StrCat("--annotate ", path, ": no such folder ", dir.string()));
  }
  return absl::OkStatus();
}

int AnnotationThickness(const cv::Mat& image) {
  return std::max(1, static_cast<int>(std::hypot(image.cols, image.rows) / 600));
}

void DrawObject(cv::Mat* image, const std::vector<cv::Point>& outline, const cv::Rect& box,
                const std::string& text) {
  const int thick = AnnotationThickness(*image);
  cv::Rect anchor = box;  // the label goes above the outline (or the box)
  if (!outline.empty()) {
    cv::polylines(*image, outline, /*isClosed=*/true, cv::Scalar(0, 255, 0), 2 * thick,
                  cv::LINE_AA);
    anchor = cv::boundingRect(outline);
  }
  cv::rectangle(*image, box, cv::Scalar(0, 200, 255), thick);
  const double scale = 0.5 * thick;
  int baseline = 0;
  const cv::Size ts = cv::getTextSize(text, cv::FONT_HERSHEY_SIMPLEX, scale, 3 * thick, &baseline);
  const cv::Point at(
      std::clamp(anchor.x, 0, std::max(0, image->cols - ts.width)),
      std::clamp(anchor.y - 5, ts.height + 2, std::max(ts.height + 2, image->rows - 2)));
  cv::putText(*image, text, at, cv::FONT_HERSHEY_SIMPLEX, scale, cv::Scalar(0, 0, 0), 3 * thick);
  cv::putText(*image, text, at, cv::FONT_HERSHEY_SIMPLEX, scale, cv::Scalar(255, 255, 255), thick);
}

void DrawUnknown(cv::Mat* image) {
  const int thick = AnnotationThickness(*image);
  cv::putText(*image, "unknown", cv::Point(10, 30), cv::FONT_HERSHEY_SIMPLEX, 0.8 * thick,
              cv::Scalar(0, 0, 255), 2 * thick);
}

absl::Status WriteImage(const std::string& path, const cv::Mat& image) {
  bool ok = false;
  try {
    ok = cv::imwrite(path, image);
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat("cannot write ", path, ": ", e.what()));
  }
  if (!ok) return absl::PermissionDeniedError(absl::StrCat("cannot write ", path));
  return absl::OkStatus();
}

absl::StatusOr<std::vector<core::Features>> ExtractAll(
    const std::vector<ManifestEntry>& entries, const core::FeatureOptions& options, int threads,
    const std::function<void(size_t, size_t)>& progress) {
  std::vector<core::Features> out(entries.size());
  std::vector<absl::Status> status(entries.size());
  core::Mutex progress_mu;
  size_t done = 0;
  core::ParallelFor(entries.size(), threads, [&](size_t i, int) {
    absl::StatusOr<cv::Mat> img = ReadImage(entries[i].path);
    if (!img.ok()) {
      status[i] = img.status();
    } else {
      absl::StatusOr<core::Features> f = core::ExtractFeatures(*img, options);
      if (f.ok()) {
        out[i] = *std::move(f);
      } else {
        status[i] = absl::Status(f.status().code(),
                                 absl::StrCat(entries[i].path, ": ", f.status().message()));
      }
    }
    if (progress) {
      core::MutexLock lock(&progress_mu);
      progress(++done, entries.size());
    }
  });
  for (const absl::Status& s : status) {
    if (!s.ok()) return s;
  }
  return out;
}

absl::StatusOr<std::unique_ptr<core::Model>> BuildFromManifest(
    const std::vector<ManifestEntry>& catalog, const BuildSettings& settings,
    const std::function<void(const std::string&, uint64_t, uint64_t)>& progress) {
  if (catalog.empty()) return absl::InvalidArgumentError("the catalog lists no views");
  absl::StatusOr<std::vector<core::Features>> features =
      ExtractAll(catalog, settings.model.features, settings.threads, [&](size_t d, size_t t) {
        if (progress) progress("features", d, t);
      });
  if (!features.ok()) return features.status();
  std::vector<uint64_t> keys;  // the views' canonical order, for the calibration sample
  for (const core::Features& f : *features) keys.push_back(core::DescriptorKey(f.descriptors));
  const std::vector<size_t> canonical = core::CanonicalOrder(keys);
  std::vector<core::Model::LabelledFeatures> views;
  views.reserve(catalog.size());
  for (size_t i = 0; i < catalog.size(); ++i) {
    views.push_back({catalog[i].label, std::move((*features)[i])});
  }
  absl::StatusOr<std::unique_ptr<core::Model>> model =
      core::Model::Build(std::move(views), settings.model, progress);
  if (!model.ok()) return model.status();
  if (settings.calibration_queries <= 0) return model;

  // Calibration as a retrain of the service does it (core/calibration_queries.h): warps of the
  // catalog's images in canonical order; the model's view ids are the rows + 1.
  std::vector<core::CalibrationSource> sources;
  sources.reserve(canonical.size());
  for (size_t row : canonical) sources.push_back({catalog[row].label, row + 1});
  absl::StatusOr<std::vector<core::Model::CalibrationQuery>> queries = core::MakeCalibrationQueries(
      sources, {settings.calibration_queries, settings.calibration_seed, settings.threads},
      settings.model.features,
      [&catalog](uint64_t view_id) { return ReadImage(catalog[view_id - 1].path); }, nullptr,
      [&](size_t d, size_t t) {
        if (progress) progress("calibration-features", d, t);
      });
  if (!queries.ok()) return queries.status();
  absl::StatusOr<core::CalibrationFit> fit =
      core::FitCalibration(**model, *queries, settings.recognizer);
  if (!fit.ok()) {
    return absl::Status(fit.status().code(),
                        absl::StrCat("calibration failed: ", fit.status().message()));
  }
  if (!fit->fitted) {
    // One outcome only (a catalog of one object, say): the model keeps the uncalibrated prior.
    std::fprintf(stderr, "odufinder: calibration kept the uncalibrated prior: %s\n",
                 fit->reason.c_str());
  }
  if (progress) progress("calibration", fit->samples, fit->samples);
  return model;
}

}  // namespace odu::cli
