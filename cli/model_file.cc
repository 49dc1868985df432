#include "model_file.h"

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <opencv2/imgcodecs.hpp>
#include <sstream>
#include <thread>

#include "absl/strings/str_cat.h"
#include "odu/core/model_io.h"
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

absl::StatusOr<std::vector<core::Features>> ExtractAll(
    const std::vector<ManifestEntry>& entries, const core::FeatureOptions& options, int threads,
    const std::function<void(size_t, size_t)>& progress) {
  std::vector<core::Features> out(entries.size());
  std::vector<absl::Status> status(entries.size());
  std::atomic<size_t> next{0}, done{0};
  std::mutex progress_mu;
  auto worker = [&] {
    for (size_t i = next++; i < entries.size(); i = next++) {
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
      const size_t d = ++done;
      if (progress) {
        std::lock_guard<std::mutex> lock(progress_mu);
        progress(d, entries.size());
      }
    }
  };
  std::vector<std::thread> pool;
  for (int t = 0; t < std::max(1, threads); ++t) pool.emplace_back(worker);
  for (std::thread& t : pool) t.join();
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

  // Calibration: warped copies of an even sample of catalog images (view id = row + 1), taken
  // in the canonical order, so that a reordered catalog calibrates the same.
  // Small catalogs get several warps per view, so the fit always sees enough samples.
  const size_t n = catalog.size();
  const size_t k = static_cast<size_t>(settings.calibration_queries);
  std::vector<ManifestEntry> picked;
  std::vector<size_t> rows;
  for (size_t j = 0; j < k; ++j) {
    rows.push_back(canonical[k <= n ? j * n / k : j % n]);
    picked.push_back(catalog[rows.back()]);
  }
  std::vector<core::Model::CalibrationQuery> queries(k);
  std::atomic<size_t> next{0}, done{0};
  std::mutex mu;
  absl::Status failure;
  auto worker = [&] {
    for (size_t j = next++; j < k; j = next++) {
      absl::StatusOr<cv::Mat> img = ReadImage(picked[j].path);
      absl::StatusOr<core::Features> f =
          img.ok() ? core::ExtractFeatures(
                         core::MakeCalibrationImage(*img, settings.calibration_seed + j),
                         settings.model.features)
                   : absl::StatusOr<core::Features>(img.status());
      std::lock_guard<std::mutex> lock(mu);
      if (!f.ok()) {
        failure = f.status();
      } else {
        queries[j] = {picked[j].label, *std::move(f), rows[j] + 1};
      }
      if (progress) progress("calibration-features", ++done, k);
    }
  };
  std::vector<std::thread> pool;
  for (int t = 0; t < std::max(1, settings.threads); ++t) pool.emplace_back(worker);
  for (std::thread& t : pool) t.join();
  if (!failure.ok()) return failure;
  absl::StatusOr<size_t> samples = (*model)->Calibrate(queries, settings.recognizer);
  if (!samples.ok()) {
    return absl::Status(samples.status().code(),
                        absl::StrCat("calibration failed: ", samples.status().message()));
  }
  if (progress) progress("calibration", *samples, *samples);
  return model;
}

}  // namespace odu::cli
