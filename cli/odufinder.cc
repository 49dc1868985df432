// odufinder: the command line. Offline: build, recognize --model, eval --model|--catalog,
// calibrate. Online (odufinder-server): import, add-view, recognize, eval, retrain, objects,
// views, delete-view, delete-object, stats, backup, health.
// Exit status: 0 on success; otherwise the numeric status code of the failure (gRPC's codes:
// 3 INVALID_ARGUMENT, 5 NOT_FOUND, 9 FAILED_PRECONDITION, 15 DATA_LOSS, ...); a command line
// that does not parse is INVALID_ARGUMENT too (3); always with a message on stderr saying what
// to do.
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

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "auth.h"
#include "catalog.h"
#include "client_json.h"
#include "cloud.h"
#include "eval.h"
#include "model_file.h"
#include "odu/client/client.h"
#include "odu/core/model_options_flags.h"
#include "odu/core/recognizer.h"
#include "online.h"
#include "progress.h"

namespace odu::cli {
namespace {

int Fail(const absl::Status& s) {
  std::cerr << "odufinder: error: " << s.message() << "\n";
  return static_cast<int>(s.code());
}

// The recognizer flags the service takes per call; the others are the model file's (--model,
// --catalog) and are refused without one, never silently dropped.
constexpr const char* kOnlineRecognizerFlags[] = {"--no-clusters", "--no-verify",
                                                  "--min-confidence", "--top-n"};
constexpr const char* kOfflineRecognizerFlags[] = {"--verify-top",
                                                   "--votes",
                                                   "--match-depth",
                                                   "--exhaustive-query-features",
                                                   "--similarity-min-matches",
                                                   "--ratio",
                                                   "--refine-top",
                                                   "--refine-min-confidence",
                                                   "--refine-match-depth",
                                                   "--min-cluster-size",
                                                   "--radius-formula"};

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
  app->add_option("--exhaustive-query-features", r->verification.exhaustive_query_features,
                  "verification matches exhaustively for queries with at most this many features "
                  "(0 = never)")
      ->capture_default_str();
  app->add_option("--similarity-min-matches", r->verification.similarity_min_matches,
                  "a similarity is fitted when the homography has too few inliers and there are "
                  "at least this many matches (0 = off)")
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
  for (const char* flag : kOfflineRecognizerFlags) {
    app->get_option(flag)->group("Model file only (--model, --catalog; refused for a server)");
  }
}

// The per-call options of the recognizer flags given to `command` for a server; INVALID_ARGUMENT
// naming a flag that only a model file takes.
absl::StatusOr<client::RecognizeOptions> OnlineRecognizeOptions(const CLI::App& command,
                                                                const core::RecognizerOptions& r) {
  for (const char* flag : kOfflineRecognizerFlags) {
    if (command.count(flag) > 0) {
      return absl::InvalidArgumentError(absl::StrCat(
          flag,
          " applies to a model file (--model or --catalog) only: the server recognizes "
          "with its own settings; per call it takes ",
          absl::StrJoin(kOnlineRecognizerFlags, ", ")));
    }
  }
  client::RecognizeOptions o;
  if (command.count("--top-n") > 0) o.top_n = r.top_n;
  o.clusters = r.use_clusters;
  o.verify = r.verify;
  if (command.count("--min-confidence") > 0) o.min_confidence = r.min_confidence;
  return o;
}

void ApplyFormula(const std::string& formula, core::RecognizerOptions* r) {
  r->clusters.formula =
      formula == "paper" ? core::RadiusFormula::kPaperEq1 : core::RadiusFormula::kOriginalCode;
}

// Everything the command line binds to. CLI11 writes into these members while parsing, so they
// live beside the App that refers to them. Some are shared by several subcommands (--model of
// recognize and eval, --threads of build and calibrate, the recognizer flags, ...), as they
// always were: exactly one subcommand runs, so the sharing is harmless and --help shows one
// default under each.
struct CommandLine {
  CLI::App app{"odufinder: recognize textured objects of daily use with a SIFT vocabulary tree"};
  BuildSettings settings;
  std::string formula = "code";
  OnlineFlags online;
  // build (and eval --catalog)
  CLI::App* build = nullptr;
  std::string catalog_path, out_path;
  // recognize (and eval --model; --json doubles as eval's --outcomes)
  CLI::App* recognize = nullptr;
  std::string model_path, annotate;
  std::vector<std::string> images;
  bool json = false;
  bool evidence = false;  // recognize --evidence
  bool outcomes = false;  // eval --outcomes
  int recognize_in_flight = 2;
  // eval
  CLI::App* eval = nullptr;
  std::string queries_path, json_out, metric;
  EvalOptions eval_options;
  // calibrate
  CLI::App* calibrate = nullptr;
  std::string cal_model, cal_queries, cal_out;
  // import, add-view, retrain, ... (online.h)
  std::vector<CLI::App*> online_commands;
  // rois, recognize-cloud
  CloudFlags cloud;
  CLI::App* rois = nullptr;
  CLI::App* recognize_cloud = nullptr;
  // token new
  CLI::App* token_new = nullptr;
  std::string token_name, token_role;
};

// `token new --name NAME --role ROLE`: a fresh token for a caller, and its tokens-file line
// (server/src/auth.h); the server never sees the token itself until the caller sends it.
void AddTokenCommand(CommandLine* cl) {
  CLI::App* token = cl->app.add_subcommand("token", "bearer tokens for the server's --auth-tokens");
  token->require_subcommand(1);
  CLI::App* nw = token->add_subcommand(
      "new",
      "print a fresh random token (line 1, for the caller) and its line for the tokens "
      "file (line 2, for the server)");
  nw->add_option("--name", cl->token_name, "who holds it, 1..64 of [A-Za-z0-9._@-]")->required();
  nw->add_option("--role", cl->token_role, "reader, robot or admin")
      ->required()
      ->check(CLI::IsMember({"reader", "robot", "admin"}));
  nw->add_flag("--json", cl->json, "JSON output: {name, role, token, tokens_file_line}");
  cl->token_new = nw;
}

int RunTokenNew(const CommandLine& cl) {
  if (absl::Status s = server::CheckIdentityName(cl.token_name); !s.ok()) {
    return Fail(absl::InvalidArgumentError("--name " + std::string(s.message())));
  }
  absl::StatusOr<std::string> token = server::NewToken();
  if (!token.ok()) return Fail(token.status());
  const std::string line =
      server::TokenFileLine(cl.token_name, *server::ParseRole(cl.token_role), *token);
  if (cl.json) {
    std::cout << nlohmann::json({{"name", cl.token_name},
                                 {"role", cl.token_role},
                                 {"token", *token},
                                 {"tokens_file_line", line}})
                     .dump(2)
              << "\n";
    return 0;
  }
  std::cout << *token << "\n" << line << "\n";
  return 0;
}

// Images (ROIs) one command sends at once (Client::RecognizeAll).
void AddInFlightFlag(CLI::App* command, int* in_flight, const std::string& what) {
  command->add_option("--in-flight", *in_flight, what + " recognized at once (1 = one by one)")
      ->check(CLI::Range(1, client::Client::kMaxRecognizeInFlight))
      ->capture_default_str();
}

void AddBuildCommand(CommandLine* cl) {
  CLI::App* build = cl->app.add_subcommand("build", "build a model file from a catalog manifest");
  build->add_option("--catalog", cl->catalog_path, "catalog manifest (TSV: path<TAB>label)")
      ->required();
  build->add_option("--out", cl->out_path, "model file to write")->required();
  build->add_option("--threads", cl->settings.threads, "worker threads")->capture_default_str();
  build->add_flag("--json", cl->json, "JSON output (docs/CLI.md)");
  build
      ->add_option("--calibration", cl->settings.calibration_queries,
                   "warped catalog images used to calibrate confidences (0 = none)")
      ->capture_default_str();
  core::AddModelOptionFlags(build, &cl->settings.model);
  cl->build = build;
}

void AddRecognizeCommand(CommandLine* cl) {
  CLI::App* rec = cl->app.add_subcommand("recognize", "recognize objects in images");
  rec->add_option("--model", cl->model_path, "model file (without it: ask the server)");
  rec->add_option(
         "--server", cl->online.server,
         "odufinder-server HOST:PORT (replicas: H:P,H:P or dns:///NAME:PORT) when no --model")
      ->capture_default_str();
  AddConnectionFlags(rec, cl->online);
  rec->add_option("images", cl->images, "image files")->required();
  rec->add_option("--annotate", cl->annotate, "write the image with clusters, boxes and labels");
  rec->add_flag("--json", cl->json, "JSON output: an array, one element per image (docs/CLI.md)");
  rec->add_flag("--evidence", cl->evidence,
                "with --json: each image's keypoints, clusters and matched keypoints too");
  AddInFlightFlag(rec, &cl->recognize_in_flight, "with the server: images");
  AddRecognizerFlags(rec, &cl->settings.recognizer, &cl->formula);
  cl->recognize = rec;
}

void AddEvalCommand(CommandLine* cl) {
  CLI::App* ev = cl->app.add_subcommand("eval", "evaluate on a queries manifest");
  auto* model_opt = ev->add_option("--model", cl->model_path, "model file");
  auto* catalog_opt =
      ev->add_option("--catalog", cl->catalog_path, "build from this catalog first (defaults)");
  ev->add_option("--server", cl->online.server,
                 "without --model/--catalog: evaluate the model of this server")
      ->capture_default_str();
  AddConnectionFlags(ev, cl->online);
  model_opt->excludes(catalog_opt);
  ev->add_option("--queries", cl->queries_path, "queries manifest")->required();
  ev->add_flag("--json", cl->json, "print the report as JSON (docs/CLI.md) instead of the table");
  ev->add_option("--report", cl->json_out, "also write the JSON report to this file");
  ev->add_option("--metric", cl->metric, "extra metric")->check(CLI::IsMember({"ukbench"}));
  ev->add_option("--threads", cl->eval_options.threads, "queries in parallel")
      ->capture_default_str();
  ev->add_flag("--outcomes", cl->outcomes, "include every query's outcome in the JSON");
  AddRecognizerFlags(ev, &cl->settings.recognizer, &cl->formula);
  core::AddModelOptionFlags(ev, &cl->settings.model);  // for --catalog
  cl->eval = ev;
}

void AddCalibrateCommand(CommandLine* cl) {
  CLI::App* cal = cl->app.add_subcommand(
      "calibrate", "fit the confidence model on labelled held-out photos (e.g. a validation set)");
  cal->add_option("--model", cl->cal_model, "model file")->required();
  cal->add_option("--queries", cl->cal_queries, "held-out photos (manifest; __unknown__ allowed)")
      ->required();
  cal->add_option("--out", cl->cal_out, "model file to write (may be --model)")->required();
  cal->add_option("--threads", cl->settings.threads, "worker threads")->capture_default_str();
  cal->add_flag("--json", cl->json, "JSON output (docs/CLI.md)");
  cl->calibrate = cal;
}

// rois, recognize-cloud: regions of interest from an organized RGB-D cloud (paper IV-A).
void AddCloudCommands(CommandLine* cl) {
  CLI::App* rois = cl->app.add_subcommand("rois", "print the object regions of an organized PCD");
  CLI::App* rcloud = cl->app.add_subcommand(
      "recognize-cloud", "extract the regions of a PCD and recognize each on the server");
  CloudFlags& cloud = cl->cloud;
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
    c->add_option("--crease-angle", cloud.crease_angle_deg,
                  "degrees: touching objects are cut apart where their surfaces meet at a "
                  "concave edge sharper than this (0 = off)")
        ->capture_default_str();
    c->add_option("--normal-radius", cloud.normal_radius,
                  "metres: the neighbourhood of the crease cut's surface normals")
        ->capture_default_str();
  }
  rcloud
      ->add_option("--server", cl->online.server,
                   "odufinder-server HOST:PORT (replicas: H:P,H:P or dns:///NAME:PORT)")
      ->capture_default_str();
  AddConnectionFlags(rcloud, cl->online);
  AddInFlightFlag(rcloud, &cloud.in_flight, "ROIs");
  cl->rois = rois;
  cl->recognize_cloud = rcloud;
}

// Reads the catalog manifest and builds a model from it, with a progress bar.
absl::StatusOr<std::unique_ptr<core::Model>> BuildFromCatalog(const std::string& catalog_path,
                                                              const BuildSettings& settings,
                                                              Progress& progress) {
  absl::StatusOr<std::vector<ManifestEntry>> catalog = ReadManifest(catalog_path);
  if (!catalog.ok()) return catalog.status();
  absl::StatusOr<std::unique_ptr<core::Model>> model = BuildFromManifest(
      *catalog, settings, [&](const std::string& p, uint64_t d, uint64_t t) { progress(p, d, t); });
  progress.Done();
  return model;
}

int RunBuild(const CommandLine& cl, Progress& progress) {
  absl::StatusOr<std::unique_ptr<core::Model>> model =
      BuildFromCatalog(cl.catalog_path, cl.settings, progress);
  if (!model.ok()) return Fail(model.status());
  if (absl::Status s = SaveModel(**model, cl.out_path); !s.ok()) return Fail(s);
  const core::Model& m = **model;
  if (cl.json) {
    std::cout << nlohmann::json({{"model", cl.out_path},
                                 {"views", m.views().size()},
                                 {"objects", m.labels().size()},
                                 {"words", m.tree().NumWords()},
                                 {"branching", m.tree().branching()},
                                 {"levels", m.tree().levels()},
                                 {"calibrated", m.calibration().calibrated()}})
                     .dump(2)
              << "\n";
    return 0;
  }
  std::cout << absl::StrFormat(
      "model %s: %zu views, %zu objects, %u words (K=%d, L=%d), %s confidence\n", cl.out_path,
      m.views().size(), m.labels().size(), m.tree().NumWords(), m.tree().branching(),
      m.tree().levels(), m.calibration().calibrated() ? "calibrated" : "uncalibrated");
  return 0;
}

void PrintRecognition(const std::string& image, const core::Recognition& r) {
  std::cout << image << ": ";
  if (r.unknown) {
    std::cout << "unknown";
    if (!r.objects.empty()) {
      std::cout << absl::StrFormat(" (best guess %s, confidence %.2f)", r.objects[0].label,
                                   r.objects[0].confidence);
    }
    std::cout << "\n";
  } else {
    std::cout << "\n";
  }
  for (const core::Detection& d : r.objects) {
    if (!d.accepted) continue;
    std::cout << absl::StrFormat(
        "  %-24s confidence %.2f  score %.3f  inliers %3d  box %dx%d+%d+%d\n", d.label,
        d.confidence, d.score, d.inliers, d.box.width, d.box.height, d.box.x, d.box.y);
  }
  std::cout << absl::StrFormat("  %d keypoints, %zu clusters, %.1f ms (SIFT %.1f ms)\n",
                               r.num_keypoints, r.clusters.size(), r.times.total_ms,
                               r.times.features_ms);
}

// recognize: with --model here, without it on the server.
int RunRecognize(const CommandLine& cl) {
  if (cl.model_path.empty()) {
    OnlineFlags online = cl.online;
    online.json = cl.json;
    absl::StatusOr<client::RecognizeOptions> o =
        OnlineRecognizeOptions(*cl.recognize, cl.settings.recognizer);
    if (!o.ok()) return Fail(o.status());
    o->evidence = cl.evidence;
    return RecognizeOnline(online, cl.images, cl.annotate, *o, cl.recognize_in_flight);
  }
  absl::StatusOr<std::unique_ptr<core::Model>> model = LoadModel(cl.model_path);
  if (!model.ok()) return Fail(model.status());
  const std::vector<std::string>& images = cl.images;
  SteadyClock clock;
  nlohmann::json all = nlohmann::json::array();
  for (size_t i = 0; i < images.size(); ++i) {
    absl::StatusOr<cv::Mat> img = ReadImage(images[i]);
    if (!img.ok()) return Fail(img.status());
    absl::StatusOr<core::Recognition> r = (*model)->Recognize(*img, cl.settings.recognizer, &clock);
    if (!r.ok()) return Fail(r.status());
    const client::Recognition answer = ToClientRecognition(*r, cl.evidence);
    if (!cl.annotate.empty()) {
      cv::Mat canvas = img->clone();
      DrawRecognition(&canvas, ToClientRecognition(*r, /*evidence=*/true));
      if (absl::Status s = WriteImage(AnnotationPath(cl.annotate, i, images.size()), canvas);
          !s.ok()) {
        return Fail(s);
      }
    }
    if (cl.json) {
      // The server's schema; a model file has no model version and no round trip.
      all.push_back(client::RecognitionJson(images[i], answer, /*model_version_known=*/false,
                                            /*round_trip=*/false));
    } else {
      PrintRecognition(images[i], *r);
    }
  }
  if (cl.json) std::cout << all.dump(2) << "\n";
  return 0;
}

int RunCalibrate(const CommandLine& cl, Progress& progress) {
  absl::StatusOr<std::unique_ptr<core::Model>> model = LoadModel(cl.cal_model);
  if (!model.ok()) return Fail(model.status());
  absl::StatusOr<std::vector<ManifestEntry>> queries = ReadManifest(cl.cal_queries);
  if (!queries.ok()) return Fail(queries.status());
  absl::StatusOr<std::vector<core::Features>> features =
      ExtractAll(*queries, (*model)->options().features, cl.settings.threads,
                 [&](size_t d, size_t t) { progress("features", d, t); });
  progress.Done();
  if (!features.ok()) return Fail(features.status());
  std::vector<core::Model::CalibrationQuery> cq;
  for (size_t i = 0; i < queries->size(); ++i) {
    const std::string& label = (*queries)[i].label;
    cq.push_back({label == kUnknownLabel ? "" : label, std::move((*features)[i]), 0});
  }
  absl::StatusOr<size_t> samples = (*model)->Calibrate(cq, cl.settings.recognizer);
  if (!samples.ok()) return Fail(samples.status());
  if (absl::Status s = SaveModel(**model, cl.cal_out); !s.ok()) return Fail(s);
  if (cl.json) {
    std::cout << nlohmann::json(
                     {{"model", cl.cal_out}, {"samples", *samples}, {"photos", queries->size()}})
                     .dump(2)
              << "\n";
  } else {
    std::cout << absl::StrFormat("calibrated on %zu samples from %zu photos: %s\n", *samples,
                                 queries->size(), cl.cal_out);
  }
  return 0;
}

// eval: of a model file, of a model built from --catalog, or (with neither) of the server's.
int RunEval(const CommandLine& cl, Progress& progress) {
  if (cl.model_path.empty() && cl.catalog_path.empty()) {
    if (cl.metric == "ukbench") {
      return Fail(absl::InvalidArgumentError(
          "--metric ukbench needs the view ranking, which the service does not return: use "
          "--model or --catalog"));
    }
    absl::StatusOr<client::RecognizeOptions> o =
        OnlineRecognizeOptions(*cl.eval, cl.settings.recognizer);
    if (!o.ok()) return Fail(o.status());
    OnlineFlags online = cl.online;
    online.json = cl.json;
    return EvalOnline(online, cl.queries_path, cl.json_out, cl.outcomes, cl.eval_options.threads,
                      *o);
  }
  absl::StatusOr<std::vector<ManifestEntry>> queries = ReadManifest(cl.queries_path);
  if (!queries.ok()) return Fail(queries.status());
  absl::StatusOr<std::unique_ptr<core::Model>> model =
      !cl.model_path.empty() ? LoadModel(cl.model_path)
                             : BuildFromCatalog(cl.catalog_path, cl.settings, progress);
  if (!model.ok()) return Fail(model.status());
  EvalOptions eval_options = cl.eval_options;
  eval_options.recognizer = cl.settings.recognizer;
  eval_options.ukbench = cl.metric == "ukbench";
  absl::StatusOr<EvalReport> report = Evaluate(**model, *queries, eval_options);
  if (!report.ok()) return Fail(report.status());
  if (absl::Status s = report->Emit(cl.json, cl.outcomes, cl.json_out); !s.ok()) return Fail(s);
  return 0;
}

}  // namespace

int Main(int argc, char** argv) {
  // glibc otherwise maps and unmaps SIFT's pyramid buffers on every image
  // (../shared/reference/performance-notes.md: 0.07-0.10 s -> 0.028 s per 348 px photo).
  // At start-up, before any thread: mallopt's MT-unsafety does not apply.
  mallopt(M_MMAP_THRESHOLD, 32 << 20);   // NOLINT(concurrency-mt-unsafe)
  mallopt(M_TRIM_THRESHOLD, 256 << 20);  // NOLINT(concurrency-mt-unsafe)

  // The order of these calls is the order of the subcommands in --help.
  CommandLine cl;
  cl.app.require_subcommand(1);
  const std::vector<std::string> shared_flags = AddSharedFlags(cl.app, cl.online);
  AddBuildCommand(&cl);
  AddRecognizeCommand(&cl);
  AddEvalCommand(&cl);
  AddCalibrateCommand(&cl);
  cl.online_commands = AddOnlineCommands(cl.app, cl.online);
  AddCloudCommands(&cl);
  AddTokenCommand(&cl);
  cl.app.set_version_flag("--version", "odufinder " ODU_VERSION);
  try {
    cl.app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    // --help and --version print and succeed; every other parse error is a usage error,
    // INVALID_ARGUMENT like any other bad input (CLI11's own codes, 101..120, mean nothing
    // to a caller).
    return cl.app.exit(e) == 0 ? 0 : static_cast<int>(absl::StatusCode::kInvalidArgument);
  }
  ApplyFormula(cl.formula, &cl.settings.recognizer);
  // The shared flags before a command that talks to no server would be dropped: refused.
  for (const std::string& flag : shared_flags) {
    if (cl.app.count(flag) == 0) continue;
    for (const CLI::App* offline : {cl.build, cl.calibrate, cl.rois, cl.token_new}) {
      // --json is every command's; the rest are for a server.
      if (*offline && flag != "--json") {
        return Fail(absl::InvalidArgumentError(
            absl::StrCat(flag, " is for the commands that talk to a server; `", offline->get_name(),
                         "` does not")));
      }
    }
  }
  // --json before the command: the flag of every command's own.
  if (cl.online.json) cl.json = cl.cloud.json = true;
  // Before any work (a server call, a model load): an --annotate the end could not write.
  for (const std::string* annotate : {&cl.annotate, &cl.cloud.annotate}) {
    if (annotate->empty()) continue;
    if (absl::Status s = CheckAnnotatePath(*annotate); !s.ok()) return Fail(s);
  }
  Progress progress;

  if (*cl.build) return RunBuild(cl, progress);
  if (*cl.token_new) return RunTokenNew(cl);
  for (CLI::App* c : cl.online_commands) {
    if (*c) return RunOnline(*c, cl.online);
  }
  if (*cl.rois) return RoisCommand(cl.cloud);
  if (*cl.recognize_cloud) return RecognizeCloudCommand(cl.cloud, cl.online);
  if (*cl.recognize) return RunRecognize(cl);
  if (*cl.calibrate) return RunCalibrate(cl, progress);
  if (*cl.eval) return RunEval(cl, progress);
  return 0;
}

}  // namespace odu::cli

int main(int argc, char** argv) {
  // Nothing of ours throws; OpenCV and CLI11 can. A message and exit 1 instead of terminate.
  try {
    return odu::cli::Main(argc, argv);
  } catch (const std::exception& e) {
    std::cerr << "odufinder: error: " << e.what() << "\n";
  } catch (...) {
    std::cerr << "odufinder: error: an unknown exception\n";
  }
  return 1;
}
