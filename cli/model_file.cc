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
#include "absl/strings/str_format.h"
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

std::string AnnotationPath(const std::string& base, size_t index, size_t count) {
  if (count == 1) return base;
  const size_t dot = base.find_last_of('.');
  const std::string stem = dot == std::string::npos ? base : base.substr(0, dot);
  const std::string ext = dot == std::string::npos ? ".jpg" : base.substr(dot);
  return absl::StrFormat("%s-%zu%s", stem, index + 1, ext);
}

std::vector<cv::Rect> PlaceLabels(const std::vector<cv::Rect>& anchors,
                                  const std::vector<cv::Size>& sizes, cv::Size image) {
  std::vector<cv::Rect> placed;
  placed.reserve(anchors.size());
  const auto inside = [&](cv::Rect r) {
    r.x = std::clamp(r.x, 0, std::max(0, image.width - r.width));
    r.y = std::clamp(r.y, 0, std::max(0, image.height - r.height));
    return r;
  };
  const auto free = [&](const cv::Rect& r) {
    for (const cv::Rect& p : placed) {
      if ((p & r).area() > 0) return false;
    }
    return true;
  };
  for (size_t i = 0; i < anchors.size(); ++i) {
    const cv::Size ts = sizes[i];
    const cv::Rect& a = anchors[i];
    // Above the anchor when there is room, else just inside its top.
    const int y0 = a.y - ts.height - 4 >= 0 ? a.y - ts.height - 4 : a.y + 4;
    const cv::Rect first = inside(cv::Rect(a.x, y0, ts.width, ts.height));
    cv::Rect chosen = first;
    if (!free(first)) {
      const int step = ts.height + 4;
      const int steps = image.height / std::max(1, step) + 1;
      bool found = false;
      for (int k = 1; k <= steps && !found; ++k) {
        for (int dir : {1, -1}) {
          const cv::Rect r(first.x, first.y + dir * k * step, ts.width, ts.height);
          if (r.y < 0 || r.y + r.height > image.height) continue;
          if (free(r)) {
            chosen = r;
            found = true;
            break;
          }
        }
      }
    }
    placed.push_back(chosen);
  }
  return placed;
}

void DrawRecognition(cv::Mat* image, const client::Recognition& r) {
  const int thick = AnnotationThickness(*image);
  if (r.evidence) {
    const std::vector<client::Keypoint>& kps = r.evidence->keypoints;
    std::vector<bool> clustered(kps.size(), false);
    for (size_t c = 0; c < r.evidence->clusters.size(); ++c) {
      // Distinct hues per cluster, as in the paper's figs. 4 and 7.
      cv::Mat hsv(1, 1, CV_8UC3, cv::Scalar(static_cast<double>((c * 47) % 180), 220, 255)), bgr;
      cv::cvtColor(hsv, bgr, cv::COLOR_HSV2BGR);
      const cv::Vec3b col = bgr.at<cv::Vec3b>(0, 0);
      for (int i : r.evidence->clusters[c]) {
        if (i < 0 || static_cast<size_t>(i) >= kps.size()) continue;  // a server's data
        clustered[i] = true;
        cv::circle(*image, cv::Point2f(kps[i].x, kps[i].y),
                   std::max(3, static_cast<int>(kps[i].size / 2)),
                   cv::Scalar(col[0], col[1], col[2]), thick, cv::LINE_AA);
      }
    }
    for (size_t i = 0; i < kps.size(); ++i) {
      if (clustered[i]) continue;
      cv::circle(*image, cv::Point2f(kps[i].x, kps[i].y), 2, cv::Scalar(128, 128, 128), 1,
                 cv::LINE_AA);
    }
    for (const client::Detection& d : r.detections) {
      if (!d.accepted) continue;
      for (int i : d.matched_keypoints) {
        if (i < 0 || static_cast<size_t>(i) >= kps.size()) continue;
        cv::circle(*image, cv::Point2f(kps[i].x, kps[i].y), 2 + thick, cv::Scalar(0, 255, 0),
                   cv::FILLED, cv::LINE_AA);
      }
    }
  }
  std::vector<cv::Rect> anchors;
  std::vector<cv::Size> sizes;
  std::vector<std::string> texts;
  const double scale = 0.5 * thick;
  for (const client::Detection& d : r.detections) {
    if (!d.accepted || !d.box) continue;
    const cv::Rect box(d.box->x, d.box->y, d.box->width, d.box->height);
    cv::Rect anchor = box;
    if (!d.outline.empty()) {
      std::vector<cv::Point> outline;
      outline.reserve(d.outline.size());
      for (const client::Point& p : d.outline) outline.emplace_back(cvRound(p.x), cvRound(p.y));
      cv::polylines(*image, outline, /*isClosed=*/true, cv::Scalar(0, 255, 0), 2 * thick,
                    cv::LINE_AA);
      anchor = cv::boundingRect(outline);
    }
    cv::rectangle(*image, box, cv::Scalar(0, 200, 255), thick);
    texts.push_back(absl::StrFormat("%s %.2f", d.label, d.confidence));
    int baseline = 0;
    const cv::Size ts =
        cv::getTextSize(texts.back(), cv::FONT_HERSHEY_SIMPLEX, scale, 3 * thick, &baseline);
    anchors.push_back(anchor);
    sizes.emplace_back(ts.width, ts.height + baseline);
  }
  const std::vector<cv::Rect> at = PlaceLabels(anchors, sizes, image->size());
  for (size_t i = 0; i < at.size(); ++i) {
    const cv::Point origin(at[i].x, at[i].y + at[i].height - sizes[i].height / 4);
    cv::putText(*image, texts[i], origin, cv::FONT_HERSHEY_SIMPLEX, scale, cv::Scalar(0, 0, 0),
                3 * thick);
    cv::putText(*image, texts[i], origin, cv::FONT_HERSHEY_SIMPLEX, scale,
                cv::Scalar(255, 255, 255), thick);
  }
  if (r.unknown) {
    cv::putText(*image, "unknown", cv::Point(10, 30), cv::FONT_HERSHEY_SIMPLEX, 0.8 * thick,
                cv::Scalar(0, 0, 255), 2 * thick);
  }
}

client::Recognition ToClientRecognition(const core::Recognition& r, bool evidence) {
  client::Recognition out;
  out.unknown = r.unknown;
  out.num_keypoints = r.num_keypoints;
  out.num_clusters = static_cast<int>(r.clusters.size());
  out.times = {0,
               r.times.features_ms,
               r.times.quantize_ms,
               r.times.cluster_ms,
               r.times.query_ms,
               r.times.verify_ms,
               r.times.total_ms};
  for (const core::Detection& d : r.objects) {
    client::Detection& o = out.detections.emplace_back();
    o.object_id = d.object_id;
    o.label = d.label;
    o.view_id = d.best_view;
    o.score = d.score;
    o.confidence = d.confidence;
    o.accepted = d.accepted;
    o.inliers = d.inliers;
    o.matches = d.matches;
    if (!d.box.empty()) {
      o.box = client::Box{d.box.x, d.box.y, d.box.width, d.box.height};
      for (const cv::Point2f& p : d.outline) o.outline.push_back(client::Point{p.x, p.y});
    }
    o.clusters = static_cast<int>(d.clusters.size());
    if (evidence) o.matched_keypoints = d.matched;
  }
  if (evidence) {
    client::Evidence& e = out.evidence.emplace();
    e.keypoints.reserve(r.features.size());
    for (const core::Keypoint& k : r.features.keypoints) {
      e.keypoints.push_back(client::Keypoint{k.x, k.y, k.scale});
    }
    e.clusters = r.clusters;
    e.radius = r.radius;
  }
  return out;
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
