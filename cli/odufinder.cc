// odufinder: the command line. Offline: build, recognize --model, eval --model|--catalog,
// calibrate. Online (odufinder-server): import, add-view, recognize, eval, retrain, objects,
// views, delete-view, delete-object, stats, backup, health.
// Exit status: 0 on success; otherwise the numeric status code of the failure (gRPC's codes:
// 3 INVALID_ARGUMENT, 5 NOT_FOUND, 9 FAILED_PRECONDITION, 15 DATA_LOSS, ...), and 2 for a
// command line CLI11 rejects, always with a message on stderr saying what to do.
#include <malloc.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "absl/strings/str_format.h"
#include "catalog.h"
#include "cloud.h"
#include "eval.h"
#include "model_file.h"
#include "odu/client/client.h"
#include "odu/core/model_options_flags.h"
#include "odu/core/recognizer.h"
#include "online.h"

namespace odu::cli {
namespace {

int Fail(const absl::Status& s) {
  std::cerr << "odufinder: error: " << s.message() << "\n";
  return static_cast<int>(s.code());
}

// A one-line progress bar on stderr when it is a terminal; silent otherwise.
class Progress {
 public:
  Progress() : tty_(isatty(STDERR_FILENO) != 0) {}
  ~Progress() { Done(); }
  void operator()(const std::string& phase, uint64_t done, uint64_t total) {
    if (!tty_) return;
    if (phase != phase_) {
      Done();
      phase_ = phase;
    }
    const int width = 30;
    const int filled = total > 0 ? static_cast<int>(width * done / total) : 0;
    std::fprintf(stderr, "\r%-22s [%s%s] %llu/%llu", phase.c_str(),
                 std::string(filled, '#').c_str(), std::string(width - filled, ' ').c_str(),
                 static_cast<unsigned long long>(done), static_cast<unsigned long long>(total));
    active_ = true;
  }
  void Done() {
    if (active_) std::fprintf(stderr, "\n");
    active_ = false;
  }

 private:
  bool tty_;
  bool active_ = false;
  std::string phase_;
};

void AddRecognizerFlags(CLI::App* app, core::RecognizerOptions* r, std::string* formula) {
  app->add_flag("!--no-clusters", r->use_clusters, "query the whole crop only");
  app->add_flag("!--no-verify", r->verify, "skip geometric verification");
  app->add_option("--min-confidence", r->min_confidence, "below this an object is not accepted")
      ->capture_default_str();
  app->add_option("--top-n", r->top_n, "objects reported")->capture_default_str();
  app->add_option("--verify-top", r->verify_top, "views verified geometrically")
      ->capture_default_str();
  app->add_option("--votes", r->votes_per_query, "top views per query that gain evidence")
      ->capture_default_str();
  app->add_option("--match-depth", r->verification.match_depth,
                  "tree depth that groups verification match candidates")
      ->capture_default_str();
  app->add_option("--ratio", r->verification.ratio, "Lowe's ratio for verification matches")
      ->capture_default_str();
  app->add_option("--refine-top", r->refine_top,
                  "objects verified again, exhaustively, when none is accepted (0 = off)")
      ->capture_default_str();
  app->add_option("--refine-min-confidence", r->refine_min_confidence,
                  "the best object's confidence a second look needs")
      ->capture_default_str();
  app->add_option("--refine-match-depth", r->refine_match_depth,
                  "tree depth grouping the second look's match candidates (0 = exhaustive)")
      ->capture_default_str();
  app->add_option("--min-cluster-size", r->clusters.min_cluster_size, "S_cluster")
      ->capture_default_str();
  app->add_option("--radius-formula", *formula,
                  "adaptive radius: code (original code) or paper (eq. 1)")
      ->check(CLI::IsMember({"code", "paper"}))
      ->capture_default_str();
}

void ApplyFormula(const std::string& formula, core::RecognizerOptions* r) {
  r->clusters.formula =
      formula == "paper" ? core::RadiusFormula::kPaperEq1 : core::RadiusFormula::kOriginalCode;
}

nlohmann::json DetectionJson(const core::Detection& d) {
  return {
      {"label", d.label},
      {"object_id", d.object_id},
      {"best_view", d.best_view},
      {"score", d.score},
      {"confidence", d.confidence},
      {"accepted", d.accepted},
      {"inliers", d.inliers},
      {"matches", d.matches},
      {"box", {{"x", d.box.x}, {"y", d.box.y}, {"width", d.box.width}, {"height", d.box.height}}},
      {"clusters", d.clusters}};
}

void Annotate(const cv::Mat& image, const core::Recognition& r, const std::string& path) {
  cv::Mat canvas = image.clone();
  const double diag = std::hypot(image.cols, image.rows);
  const int thick = std::max(1, static_cast<int>(diag / 600));
  std::vector<bool> clustered(r.features.size(), false);
  for (size_t c = 0; c < r.clusters.size(); ++c) {
    // Distinct hues per cluster, as in the paper's figs. 4 and 7.
    cv::Mat hsv(1, 1, CV_8UC3, cv::Scalar(static_cast<double>((c * 47) % 180), 220, 255)), bgr;
    cv::cvtColor(hsv, bgr, cv::COLOR_HSV2BGR);
    const cv::Vec3b col = bgr.at<cv::Vec3b>(0, 0);
    for (int i : r.clusters[c]) {
      clustered[i] = true;
      const core::Keypoint& k = r.features.keypoints[i];
      cv::circle(canvas, cv::Point2f(k.x, k.y), std::max(3, static_cast<int>(k.scale / 2)),
                 cv::Scalar(col[0], col[1], col[2]), thick, cv::LINE_AA);
    }
  }
  for (size_t i = 0; i < r.features.size(); ++i) {
    if (clustered[i]) continue;
    const core::Keypoint& k = r.features.keypoints[i];
    cv::circle(canvas, cv::Point2f(k.x, k.y), 2, cv::Scalar(128, 128, 128), 1, cv::LINE_AA);
  }
  for (const core::Detection& d : r.objects) {
    if (!d.accepted || d.box.empty()) continue;
    std::vector<cv::Point> poly;
    for (const cv::Point2f& p : d.outline) poly.emplace_back(cvRound(p.x), cvRound(p.y));
    cv::polylines(canvas, poly, true, cv::Scalar(0, 255, 0), 2 * thick, cv::LINE_AA);
    cv::rectangle(canvas, d.box, cv::Scalar(0, 200, 255), thick);
    const std::string text = absl::StrFormat("%s %.2f", d.label, d.confidence);
    cv::putText(canvas, text, cv::Point(d.box.x, std::max(15, d.box.y - 5)),
                cv::FONT_HERSHEY_SIMPLEX, 0.5 * thick, cv::Scalar(0, 0, 0), 3 * thick);
    cv::putText(canvas, text, cv::Point(d.box.x, std::max(15, d.box.y - 5)),
                cv::FONT_HERSHEY_SIMPLEX, 0.5 * thick, cv::Scalar(255, 255, 255), thick);
  }
  if (r.unknown) {
    cv::putText(canvas, "unknown", cv::Point(10, 30), cv::FONT_HERSHEY_SIMPLEX, 0.8 * thick,
                cv::Scalar(0, 0, 255), 2 * thick);
  }
  cv::imwrite(path, canvas);
}

std::string AnnotationPath(const std::string& base, size_t index, size_t count) {
  if (count == 1) return base;
  const size_t dot = base.find_last_of('.');
  const std::string stem = dot == std::string::npos ? base : base.substr(0, dot);
  const std::string ext = dot == std::string::npos ? ".jpg" : base.substr(dot);
  return absl::StrFormat("%s-%zu%s", stem, index + 1, ext);
}

}  // namespace

int Main(int argc, char** argv) {
  // glibc otherwise maps and unmaps SIFT's pyramid buffers on every image
  // (../shared/reference/performance-notes.md: 0.07-0.10 s -> 0.028 s per 348 px photo).
  mallopt(M_MMAP_THRESHOLD, 32 << 20);
  mallopt(M_TRIM_THRESHOLD, 256 << 20);

  CLI::App app{"odufinder: recognize textured objects of daily use with a SIFT vocabulary tree"};
  app.require_subcommand(1);

  BuildSettings settings;
  std::string formula = "code";

  // build
  CLI::App* build = app.add_subcommand("build", "build a model file from a catalog manifest");
  std::string catalog_path, out_path;
  build->add_option("--catalog", catalog_path, "catalog manifest (TSV: path<TAB>label)")
      ->required();
  build->add_option("--out", out_path, "model file to write")->required();
  build->add_option("--threads", settings.threads, "worker threads")->capture_default_str();
  build
      ->add_option("--calibration", settings.calibration_queries,
                   "warped catalog images used to calibrate confidences (0 = none)")
      ->capture_default_str();
  core::AddModelOptionFlags(build, &settings.model);

  // recognize
  CLI::App* rec = app.add_subcommand("recognize", "recognize objects in images");
  std::string model_path, annotate;
  std::vector<std::string> images;
  bool json = false;
  OnlineFlags online;
  rec->add_option("--model", model_path, "model file (without it: ask the server)");
  rec->add_option("--server", online.server, "odufinder-server HOST:PORT when no --model")
      ->capture_default_str();
  rec->add_option("images", images, "image files")->required();
  rec->add_option("--annotate", annotate, "write the image with clusters, boxes and labels");
  rec->add_flag("--json", json, "JSON output");
  // Images (ROIs) one command sends at once (Client::RecognizeAll).
  auto add_in_flight = [](CLI::App* command, int* in_flight, const std::string& what) {
    command->add_option("--in-flight", *in_flight, what + " recognized at once (1 = one by one)")
        ->check(CLI::Range(1, client::Client::kMaxRecognizeInFlight))
        ->capture_default_str();
  };
  int rec_in_flight = 2;
  add_in_flight(rec, &rec_in_flight, "with the server: images");
  AddRecognizerFlags(rec, &settings.recognizer, &formula);

  // eval
  CLI::App* ev = app.add_subcommand("eval", "evaluate on a queries manifest");
  std::string queries_path, json_out, metric;
  EvalOptions eval_options;
  auto* model_opt = ev->add_option("--model", model_path, "model file");
  auto* catalog_opt =
      ev->add_option("--catalog", catalog_path, "build from this catalog first (defaults)");
  ev->add_option("--server", online.server,
                 "without --model/--catalog: evaluate the model of this server")
      ->capture_default_str();
  model_opt->excludes(catalog_opt);
  ev->add_option("--queries", queries_path, "queries manifest")->required();
  ev->add_option("--json", json_out, "write the report as JSON here");
  ev->add_option("--metric", metric, "extra metric")->check(CLI::IsMember({"ukbench"}));
  ev->add_option("--threads", eval_options.threads, "queries in parallel")->capture_default_str();
  ev->add_flag("--outcomes", json, "include every query's outcome in the JSON");
  AddRecognizerFlags(ev, &settings.recognizer, &formula);
  core::AddModelOptionFlags(ev, &settings.model);  // for --catalog

  // calibrate
  CLI::App* cal = app.add_subcommand(
      "calibrate", "fit the confidence model on labelled held-out photos (e.g. a validation set)");
  std::string cal_model, cal_queries, cal_out;
  cal->add_option("--model", cal_model, "model file")->required();
  cal->add_option("--queries", cal_queries, "held-out photos (manifest; __unknown__ allowed)")
      ->required();
  cal->add_option("--out", cal_out, "model file to write (may be --model)")->required();
  cal->add_option("--threads", settings.threads, "worker threads")->capture_default_str();

  std::vector<CLI::App*> online_cmds = AddOnlineCommands(app, online);

  // rois, recognize-cloud: regions of interest from an organized RGB-D cloud (paper IV-A).
  CloudFlags cloud;
  CLI::App* rois = app.add_subcommand("rois", "print the object regions of an organized PCD");
  CLI::App* rcloud = app.add_subcommand(
      "recognize-cloud", "extract the regions of a PCD and recognize each on the server");
  for (CLI::App* c : {rois, rcloud}) {
    c->add_option("cloud", cloud.cloud, "organized XYZRGB(A) PCD file")->required();
    c->add_option("--intrinsics", cloud.intrinsics, "fx,fy,cx,cy of the camera")
        ->capture_default_str();
    c->add_option("--annotate", cloud.annotate, "write the image with the boxes (and labels)");
    c->add_flag("--json", cloud.json, "JSON output");
    c->add_option("--occlusion-merge", cloud.occlusion_merge,
                  "clusters seen round a nearer object: add their union as one more ROI, "
                  "replace them by it, or off")
        ->check(CLI::IsMember({"add", "replace", "off"}))
        ->capture_default_str();
  }
  rcloud->add_option("--server", online.server, "odufinder-server HOST:PORT")
      ->capture_default_str();
  add_in_flight(rcloud, &cloud.in_flight, "ROIs");

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  ApplyFormula(formula, &settings.recognizer);
  Progress progress;
  auto on_progress = [&](const std::string& p, uint64_t d, uint64_t t) { progress(p, d, t); };

  if (*build) {
    absl::StatusOr<std::vector<ManifestEntry>> catalog = ReadManifest(catalog_path);
    if (!catalog.ok()) return Fail(catalog.status());
    absl::StatusOr<std::unique_ptr<core::Model>> model =
        BuildFromManifest(*catalog, settings, on_progress);
    progress.Done();
    if (!model.ok()) return Fail(model.status());
    if (absl::Status s = SaveModel(**model, out_path); !s.ok()) return Fail(s);
    std::cout << absl::StrFormat(
        "model %s: %zu views, %zu objects, %u words (K=%d, L=%d), %s confidence\n", out_path,
        (*model)->views().size(), (*model)->labels().size(), (*model)->tree().NumWords(),
        (*model)->tree().branching(), (*model)->tree().levels(),
        (*model)->calibration().calibrated() ? "calibrated" : "uncalibrated");
    return 0;
  }

  for (CLI::App* c : online_cmds) {
    if (*c) return RunOnline(*c, online);
  }
  if (*rois) return RoisCommand(cloud);
  if (*rcloud) return RecognizeCloudCommand(cloud, online);

  if (*rec) {
    if (model_path.empty()) {
      online.json = json;
      return RecognizeOnline(online, images, annotate, settings.recognizer.top_n, rec_in_flight);
    }
    absl::StatusOr<std::unique_ptr<core::Model>> model = LoadModel(model_path);
    if (!model.ok()) return Fail(model.status());
    SteadyClock clock;
    nlohmann::json all = nlohmann::json::array();
    for (size_t i = 0; i < images.size(); ++i) {
      absl::StatusOr<cv::Mat> img = ReadImage(images[i]);
      if (!img.ok()) return Fail(img.status());
      absl::StatusOr<core::Recognition> r = (*model)->Recognize(*img, settings.recognizer, &clock);
      if (!r.ok()) return Fail(r.status());
      if (!annotate.empty()) Annotate(*img, *r, AnnotationPath(annotate, i, images.size()));
      if (json) {
        nlohmann::json objects = nlohmann::json::array();
        for (const core::Detection& d : r->objects) objects.push_back(DetectionJson(d));
        all.push_back({{"image", images[i]},
                       {"unknown", r->unknown},
                       {"objects", objects},
                       {"keypoints", r->num_keypoints},
                       {"clusters", r->clusters.size()},
                       {"radius", r->radius},
                       {"times_ms",
                        {{"features", r->times.features_ms},
                         {"quantize", r->times.quantize_ms},
                         {"cluster", r->times.cluster_ms},
                         {"query", r->times.query_ms},
                         {"verify", r->times.verify_ms},
                         {"total", r->times.total_ms}}}});
        continue;
      }
      std::cout << images[i] << ": ";
      if (r->unknown) {
        std::cout << "unknown";
        if (!r->objects.empty()) {
          std::cout << absl::StrFormat(" (best guess %s, confidence %.2f)", r->objects[0].label,
                                       r->objects[0].confidence);
        }
        std::cout << "\n";
      } else {
        std::cout << "\n";
      }
      for (const core::Detection& d : r->objects) {
        if (!d.accepted) continue;
        std::cout << absl::StrFormat(
            "  %-24s confidence %.2f  score %.3f  inliers %3d  box %dx%d+%d+%d\n", d.label,
            d.confidence, d.score, d.inliers, d.box.width, d.box.height, d.box.x, d.box.y);
      }
      std::cout << absl::StrFormat("  %d keypoints, %zu clusters, %.1f ms (SIFT %.1f ms)\n",
                                   r->num_keypoints, r->clusters.size(), r->times.total_ms,
                                   r->times.features_ms);
    }
    if (json) std::cout << (images.size() == 1 ? all[0] : all).dump(2) << "\n";
    return 0;
  }

  if (*cal) {
    absl::StatusOr<std::unique_ptr<core::Model>> model = LoadModel(cal_model);
    if (!model.ok()) return Fail(model.status());
    absl::StatusOr<std::vector<ManifestEntry>> queries = ReadManifest(cal_queries);
    if (!queries.ok()) return Fail(queries.status());
    absl::StatusOr<std::vector<core::Features>> features =
        ExtractAll(*queries, (*model)->options().features, settings.threads,
                   [&](size_t d, size_t t) { progress("features", d, t); });
    progress.Done();
    if (!features.ok()) return Fail(features.status());
    std::vector<core::Model::CalibrationQuery> cq;
    for (size_t i = 0; i < queries->size(); ++i) {
      const std::string& label = (*queries)[i].label;
      cq.push_back({label == kUnknownLabel ? "" : label, std::move((*features)[i]), 0});
    }
    absl::StatusOr<size_t> samples = (*model)->Calibrate(cq, settings.recognizer);
    if (!samples.ok()) return Fail(samples.status());
    if (absl::Status s = SaveModel(**model, cal_out); !s.ok()) return Fail(s);
    std::cout << absl::StrFormat("calibrated on %zu samples from %zu photos: %s\n", *samples,
                                 queries->size(), cal_out);
    return 0;
  }

  if (*ev) {
    if (model_path.empty() && catalog_path.empty()) {
      if (metric == "ukbench") {
        return Fail(absl::InvalidArgumentError(
            "--metric ukbench needs the view ranking, which the service does not return: use "
            "--model or --catalog"));
      }
      return EvalOnline(online, queries_path, json_out, json, eval_options.threads);
    }
    absl::StatusOr<std::vector<ManifestEntry>> queries = ReadManifest(queries_path);
    if (!queries.ok()) return Fail(queries.status());
    std::unique_ptr<core::Model> model;
    if (!model_path.empty()) {
      absl::StatusOr<std::unique_ptr<core::Model>> m = LoadModel(model_path);
      if (!m.ok()) return Fail(m.status());
      model = *std::move(m);
    } else {
      absl::StatusOr<std::vector<ManifestEntry>> catalog = ReadManifest(catalog_path);
      if (!catalog.ok()) return Fail(catalog.status());
      absl::StatusOr<std::unique_ptr<core::Model>> m =
          BuildFromManifest(*catalog, settings, on_progress);
      progress.Done();
      if (!m.ok()) return Fail(m.status());
      model = *std::move(m);
    }
    eval_options.recognizer = settings.recognizer;
    eval_options.ukbench = metric == "ukbench";
    absl::StatusOr<EvalReport> report = Evaluate(*model, *queries, eval_options);
    if (!report.ok()) return Fail(report.status());
    std::cout << report->ToTable();
    if (!json_out.empty()) {
      std::ofstream out(json_out);
      out << report->ToJson(json).dump(2) << "\n";
      if (!out) return Fail(absl::PermissionDeniedError("cannot write " + json_out));
    }
    return 0;
  }
  return 0;
}

}  // namespace odu::cli

int main(int argc, char** argv) { return odu::cli::Main(argc, argv); }
