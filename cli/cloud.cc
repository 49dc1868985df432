#include "cloud.h"

#include <iostream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string_view>
#include <vector>

#include "absl/strings/numbers.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "model_file.h"
#include "odu/client/client.h"
#include "odu/client/roi.h"

namespace odu::cli {
namespace {

int Fail(const absl::Status& s) {
  std::cerr << "odufinder: error: " << s.message() << "\n";
  return static_cast<int>(s.code());
}

absl::StatusOr<client::Intrinsics> ParseIntrinsics(const std::string& text) {
  std::vector<std::string> parts = absl::StrSplit(text, ',');
  double v[4];
  if (parts.size() != 4) {
    return absl::InvalidArgumentError("--intrinsics \"" + text + "\": want fx,fy,cx,cy");
  }
  for (int i = 0; i < 4; ++i) {
    if (!absl::SimpleAtod(parts[i], &v[i])) {
      return absl::InvalidArgumentError("--intrinsics \"" + text + "\": \"" + parts[i] +
                                        "\" is not a number");
    }
  }
  client::Intrinsics k;
  k.fx = v[0];
  k.fy = v[1];
  k.cx = v[2];
  k.cy = v[3];
  if (absl::Status s = k.Validate(); !s.ok()) return s;
  return k;
}

struct Extracted {
  client::LoadedCloud cloud;
  client::RoiResult result;
};

absl::StatusOr<Extracted> Extract(const CloudFlags& f) {
  absl::StatusOr<client::Intrinsics> k = ParseIntrinsics(f.intrinsics);
  if (!k.ok()) return k.status();
  absl::StatusOr<client::LoadedCloud> cloud = client::LoadPcd(f.cloud);
  if (!cloud.ok()) return cloud.status();
  client::RoiOptions options;
  if (f.occlusion_merge == "off") options.occlusion_merge = client::OcclusionMerge::kOff;
  if (f.occlusion_merge == "replace") options.occlusion_merge = client::OcclusionMerge::kReplace;
  options.crease_angle_deg = f.crease_angle_deg;
  options.normal_radius = f.normal_radius;
  absl::StatusOr<client::RoiResult> r = client::ExtractRois(cloud->View(), *k, options);
  if (!r.ok()) {
    return absl::Status(r.status().code(), f.cloud + ": " + std::string(r.status().message()));
  }
  return Extracted{*std::move(cloud), *std::move(r)};
}

cv::Mat Image(const client::LoadedCloud& c) {
  cv::Mat bgr(c.height, c.width, CV_8UC3, cv::Scalar(0, 0, 0));
  if (c.rgb.size() == static_cast<size_t>(c.width) * c.height * 3) {
    cv::Mat rgb(c.height, c.width, CV_8UC3, const_cast<uint8_t*>(c.rgb.data()));
    cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  }
  return bgr;
}

void Draw(cv::Mat& img, const client::Roi& r, const std::string& text) {
  const cv::Rect box(r.x, r.y, r.width, r.height);
  cv::rectangle(img, box, cv::Scalar(0, 200, 255), 2);
  if (text.empty()) return;
  cv::putText(img, text, cv::Point(box.x, std::max(15, box.y - 5)), cv::FONT_HERSHEY_SIMPLEX, 0.5,
              cv::Scalar(0, 0, 0), 3);
  cv::putText(img, text, cv::Point(box.x, std::max(15, box.y - 5)), cv::FONT_HERSHEY_SIMPLEX, 0.5,
              cv::Scalar(255, 255, 255), 1);
}

nlohmann::json RoiJson(const client::Roi& r) {
  return {{"x", r.x},
          {"y", r.y},
          {"width", r.width},
          {"height", r.height},
          {"points", r.num_points},
          {"centroid", {r.centroid[0], r.centroid[1], r.centroid[2]}},
          {"occlusion_union", r.occlusion_union},
          {"parts", r.parts}};
}

// " (joins ROIs 2, 3 seen round a nearer object)" for a union, 1-based as printed.
std::string UnionNote(const client::Roi& r) {
  if (!r.occlusion_union) return "";
  if (r.parts.empty()) return "  (clusters joined round a nearer object)";
  std::string s = "  (joins ROIs";
  for (size_t k = 0; k < r.parts.size(); ++k) {
    s += absl::StrFormat("%s %d", k ? "," : "", r.parts[k] + 1);
  }
  return s + ", seen round a nearer object)";
}

}  // namespace

int RoisCommand(const CloudFlags& f) {
  absl::StatusOr<Extracted> e = Extract(f);
  if (!e.ok()) return Fail(e.status());
  const std::vector<client::Roi>& rois = e->result.rois;
  if (!f.annotate.empty()) {
    cv::Mat img = Image(e->cloud);
    for (size_t i = 0; i < rois.size(); ++i) Draw(img, rois[i], std::to_string(i + 1));
    if (absl::Status s = WriteImage(f.annotate, img); !s.ok()) return Fail(s);
  }
  if (f.json) {
    nlohmann::json all = nlohmann::json::array();
    for (const client::Roi& r : rois) all.push_back(RoiJson(r));
    std::cout << nlohmann::json({{"cloud", f.cloud},
                                 {"rois", all},
                                 {"table_inliers", e->result.table.num_inliers},
                                 {"ms", e->result.timings.total_ms}})
                     .dump(2)
              << "\n";
    return 0;
  }
  std::cout << absl::StrFormat("%s: %zu ROIs (table %d points, %.1f ms)\n", f.cloud, rois.size(),
                               e->result.table.num_inliers, e->result.timings.total_ms);
  for (size_t i = 0; i < rois.size(); ++i) {
    const client::Roi& r = rois[i];
    std::cout << absl::StrFormat("  %2zu  %dx%d+%d+%d  %d points%s\n", i + 1, r.width, r.height,
                                 r.x, r.y, r.num_points, UnionNote(r));
  }
  return 0;
}

int RecognizeCloudCommand(const CloudFlags& f, const OnlineFlags& online) {
  absl::StatusOr<Extracted> e = Extract(f);
  if (!e.ok()) return Fail(e.status());
  absl::StatusOr<client::ClientOptions> co = ClientOptionsFrom(online);
  if (!co.ok()) return Fail(co.status());
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(*co);
  if (!c.ok()) return Fail(c.status());
  cv::Mat img = f.annotate.empty() ? cv::Mat() : Image(e->cloud);
  nlohmann::json all = nlohmann::json::array();
  std::vector<std::string_view> crops;
  for (const client::Roi& r : e->result.rois) crops.push_back(r.jpeg);
  absl::StatusOr<std::vector<absl::StatusOr<client::Recognition>>> recs =
      (*c)->RecognizeAll(crops, {}, f.in_flight);
  if (!recs.ok()) return Fail(recs.status());
  for (size_t i = 0; i < e->result.rois.size(); ++i) {
    const client::Roi& r = e->result.rois[i];
    const absl::StatusOr<client::Recognition>& rec = (*recs)[i];
    if (!rec.ok()) return Fail(rec.status());
    const bool known = !rec->unknown && !rec->detections.empty();
    const std::string label = known ? rec->detections[0].label : "unknown";
    const double conf = rec->detections.empty() ? 0 : rec->detections[0].confidence;
    if (!img.empty()) Draw(img, r, absl::StrFormat("%s %.2f", label, conf));
    if (f.json) {
      nlohmann::json j = RoiJson(r);
      j["label"] = label;
      j["confidence"] = conf;
      j["unknown"] = !known;
      all.push_back(j);
    } else {
      std::cout << absl::StrFormat("  ROI %2zu  %dx%d+%d+%d  %s (confidence %.2f)%s\n", i + 1,
                                   r.width, r.height, r.x, r.y, label, conf, UnionNote(r));
    }
  }
  if (!img.empty()) {
    if (absl::Status s = WriteImage(f.annotate, img); !s.ok()) return Fail(s);
  }
  if (f.json) std::cout << nlohmann::json({{"cloud", f.cloud}, {"rois", all}}).dump(2) << "\n";
  return 0;
}

}  // namespace odu::cli
