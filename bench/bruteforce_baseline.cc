// Brute-force recognition baseline in plain OpenCV, the yardstick our engine is compared with:
// SIFT (Lowe 2004, cv::SIFT::create() defaults) on every catalog view and query, exhaustive
// cv::BFMatcher(NORM_L2) 2-NN matching of each query against every view, Lowe's ratio test
// (Lowe 2004, sec. 7.1), then a RANSAC homography (cv::findHomography) per view. Views are
// ranked two ways: by ratio-test match count ("match_count") and by RANSAC inliers ("ransac").
// No vocabulary tree, no odu_core recognizer: only the image-size handling is shared with the
// engine (FeatureOptions::max_image_side / min_image_side), because small catalog thumbnails
// need it (../shared/reference/performance-notes.md).
//
//   bruteforce_baseline --catalog CATALOG.tsv --queries QUERIES.tsv [--json OUT.json]
//       [--max-side 1024] [--min-side 400] [--ratio 0.8] [--ransac-px 5] [--min-inliers 12]
//       [--threads 2] [--query-stride 1] [--metric recognition|ukbench]
//
// Cost: O(queries x sum over views of |query features| x |view features| x 128) for matching;
// the whole catalog's float descriptors stay in memory (512 B per feature).
// Work is spread over --threads threads (core::ParallelFor), one image per task, with OpenCV's
// own threading off, so every per-image time is a single-core latency; results do not depend on
// --threads.
// Exit codes: 0 ok, 2 bad arguments, manifest or image (the message names the file and line).
//
// Length (~720 lines, over the ~700 guide): a yardstick kept self-contained on purpose; it
// shares no code with the engine it measures beyond the image-size handling above.

#include <malloc.h>
#include <time.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iostream>
#include <nlohmann/json.hpp>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <set>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "bench_flags.h"
#include "odu/core/mutex.h"
#include "odu/core/thread_pool.h"

namespace odu::bench {
namespace {

constexpr char kUnknownLabel[] = "__unknown__";
constexpr int kExitBadInput = 2;
constexpr int kTopLabels = 5;   // recall@5 looks at this many distinct labels
constexpr int kUkbenchTop = 4;  // the UKBench score counts group views among the top 4

using Clock = std::chrono::steady_clock;

double MsSince(Clock::time_point start) {
  return std::chrono::duration<double, std::milli>(Clock::now() - start).count();
}

// CPU time of the calling thread. The machine is shared, so wall times per image swing with the
// load of others; with OpenCV's threads off, this counts all the work done for one image.
double ThreadCpuMs() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
}

// Wall and thread-CPU time since construction, in milliseconds.
struct Stopwatch {
  Clock::time_point wall = Clock::now();
  double cpu = ThreadCpuMs();
  double WallMs() const { return MsSince(wall); }
  double CpuMs() const { return ThreadCpuMs() - cpu; }
};

struct Options {
  std::string catalog;
  std::string queries;
  std::string json;
  int max_side = 1024;   // longer side is downscaled (INTER_AREA) to at most this; 0 = never
  int min_side = 400;    // longer side is upscaled (INTER_CUBIC) to at least this; 0 = never
  double ratio = 0.8;    // Lowe ratio: keep a match when d1 < ratio * d2
  double ransac_px = 5;  // RANSAC reprojection threshold, query working pixels
  int min_inliers = 12;  // RANSAC variant answers "unknown" below this
  int threads = 2;       // worker threads (one image per task)
  int query_stride = 1;  // evaluate queries 0, N, 2N, ... of the manifest (cheap subsets)
  std::string metric = "recognition";  // "ukbench" also reports the UKBench score

  absl::Status Validate() const {
    if (max_side < 0 || (max_side > 0 && max_side < 32)) {
      return absl::InvalidArgumentError(
          absl::StrCat("--max-side must be 0 or >= 32, got ", max_side));
    }
    if (min_side < 0 || min_side > 4096) {
      return absl::InvalidArgumentError(
          absl::StrCat("--min-side must be in [0, 4096], got ", min_side));
    }
    if (max_side > 0 && min_side > max_side) {
      return absl::InvalidArgumentError(
          absl::StrCat("--min-side ", min_side, " exceeds --max-side ", max_side));
    }
    if (!(ratio > 0 && ratio <= 1)) {
      return absl::InvalidArgumentError(absl::StrCat("--ratio must be in (0, 1], got ", ratio));
    }
    if (!(ransac_px > 0)) {
      return absl::InvalidArgumentError(absl::StrCat("--ransac-px must be > 0, got ", ransac_px));
    }
    if (min_inliers < 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("--min-inliers must be >= 0, got ", min_inliers));
    }
    if (threads < 1 || threads > 256) {
      return absl::InvalidArgumentError(
          absl::StrCat("--threads must be in [1, 256], got ", threads));
    }
    if (query_stride < 1) {
      return absl::InvalidArgumentError(
          absl::StrCat("--query-stride must be >= 1, got ", query_stride));
    }
    if (metric != "recognition" && metric != "ukbench") {
      return absl::InvalidArgumentError(
          absl::StrCat("--metric must be 'recognition' or 'ukbench', got '", metric, "'"));
    }
    return absl::OkStatus();
  }
};

// One manifest row. `where` is "MANIFEST:LINE", for error messages.
struct Entry {
  std::filesystem::path image;
  std::string relative_path;  // as written in the manifest
  std::string label;
  std::string where;
};

// Reads a `path<TAB>label` manifest (paths relative to its folder) and checks that every image
// file exists, so that a typo fails before minutes of SIFT.
absl::StatusOr<std::vector<Entry>> ReadManifest(const std::string& manifest, bool is_catalog) {
  std::ifstream in(manifest);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open manifest '", manifest, "'"));
  const std::filesystem::path folder = std::filesystem::path(manifest).parent_path();
  std::vector<Entry> entries;
  std::string line;
  int line_number = 0;
  while (std::getline(in, line)) {
    ++line_number;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    const std::string where = absl::StrCat(manifest, ":", line_number);
    if (line_number == 1) {
      if (line != "path\tlabel") {
        return absl::InvalidArgumentError(
            absl::StrCat(where, ": header must be 'path<TAB>label', got '", line, "'"));
      }
      continue;
    }
    if (line.empty()) continue;
    std::vector<std::string> fields;
    size_t start = 0;
    for (size_t tab; (tab = line.find('\t', start)) != std::string::npos; start = tab + 1) {
      fields.push_back(line.substr(start, tab - start));
    }
    fields.push_back(line.substr(start));
    if (fields.size() != 2 || fields[0].empty() || fields[1].empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat(where, ": expected 2 non-empty tab-separated fields (path, label), got ",
                       fields.size(), " field(s) in '", line, "'"));
    }
    if (is_catalog && fields[1] == kUnknownLabel) {
      return absl::InvalidArgumentError(
          absl::StrCat(where, ": a catalog view cannot have the label ", kUnknownLabel));
    }
    Entry entry{folder / fields[0], fields[0], fields[1], where};
    std::error_code ec;
    if (!std::filesystem::is_regular_file(entry.image, ec)) {
      return absl::NotFoundError(
          absl::StrCat(where, ": image '", entry.image.string(), "' does not exist"));
    }
    entries.push_back(std::move(entry));
  }
  if (in.bad()) return absl::DataLossError(absl::StrCat("error reading manifest '", manifest, "'"));
  if (line_number == 0) {
    return absl::InvalidArgumentError(absl::StrCat(manifest, ": empty file (no header)"));
  }
  if (entries.empty()) {
    return absl::InvalidArgumentError(absl::StrCat(manifest, ": no entries after the header"));
  }
  return entries;
}

struct ImageFeatures {
  std::vector<cv::Point2f> points;  // working pixels (after resizing)
  cv::Mat descriptors;              // points.size() x 128, CV_32F
  cv::Size working_size;
  double decode_ms = 0;
  double sift_ms = 0;  // resize + detectAndCompute, without decoding
  double sift_cpu_ms = 0;
};

// Decodes the image and runs default OpenCV SIFT on its grayscale, resized the way the engine's
// ExtractFeatures resizes (same scale rule and interpolation).
absl::StatusOr<ImageFeatures> Extract(const Entry& entry, const Options& options) {
  ImageFeatures out;
  Clock::time_point start = Clock::now();
  cv::Mat bgr = cv::imread(entry.image.string(), cv::IMREAD_COLOR);
  if (bgr.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(entry.where, ": cannot read or decode image '", entry.image.string(), "'"));
  }
  cv::Mat gray;
  cv::cvtColor(bgr, gray, cv::COLOR_BGR2GRAY);
  out.decode_ms = MsSince(start);

  const Stopwatch sift_watch;
  const int side = std::max(gray.cols, gray.rows);
  double scale = 1.0;  // working pixels per input pixel
  if (options.max_side > 0 && side > options.max_side) {
    scale = static_cast<double>(options.max_side) / side;
  } else if (options.min_side > 0 && side < options.min_side) {
    scale = static_cast<double>(options.min_side) / side;
  }
  cv::Mat work = gray;
  if (scale != 1.0) {
    cv::resize(gray, work, cv::Size(), scale, scale,
               scale < 1.0 ? cv::INTER_AREA : cv::INTER_CUBIC);
  }
  std::vector<cv::KeyPoint> keypoints;
  try {
    cv::Ptr<cv::SIFT> sift = cv::SIFT::create();
    sift->detectAndCompute(work, cv::noArray(), keypoints, out.descriptors);
  } catch (const cv::Exception& e) {
    return absl::InternalError(
        absl::StrCat(entry.where, ": SIFT failed on '", entry.image.string(), "': ", e.what()));
  }
  out.sift_ms = sift_watch.WallMs();
  out.sift_cpu_ms = sift_watch.CpuMs();
  out.working_size = work.size();
  out.points.reserve(keypoints.size());
  for (const cv::KeyPoint& kp : keypoints) out.points.push_back(kp.pt);
  return out;
}

// Runs task(i) for i in [0, n) on `threads` threads (core::ParallelFor: dynamic scheduling, the
// calling thread works too). The first error by index wins, so the message does not depend on
// timing; after an error the tasks not yet started are skipped. An exception becomes an error:
// none may leave a ParallelFor task.
absl::Status ParallelForFirstError(int n, int threads,
                                   const std::function<absl::Status(int)>& task) {
  std::atomic<bool> failed{false};
  std::vector<absl::Status> status(n);
  odu::core::ParallelFor(n, threads, [&](size_t index, int) {
    if (failed.load()) return;
    const int i = static_cast<int>(index);
    try {
      status[i] = task(i);
    } catch (const std::exception& e) {
      status[i] = absl::InternalError(e.what());
    }
    if (!status[i].ok()) failed.store(true);
  });
  for (const absl::Status& s : status) {
    if (!s.ok()) return s;
  }
  return absl::OkStatus();
}

struct ViewScore {
  int matches = 0;  // ratio-test matches
  int inliers = 0;  // RANSAC homography inliers among them (0 when fewer than 4 matches)
};

struct QueryResult {
  std::vector<ViewScore> scores;  // one per catalog view
  int features = 0;
  double decode_ms = 0;
  double sift_ms = 0;
  double sift_cpu_ms = 0;
  double match_ms = 0;  // knnMatch + ratio test over all views
  double match_cpu_ms = 0;
  double ransac_ms = 0;  // findHomography over all views
  double ransac_cpu_ms = 0;
};

absl::StatusOr<QueryResult> MatchQuery(const ImageFeatures& query,
                                       const std::vector<ImageFeatures>& catalog,
                                       const Options& options) {
  QueryResult result;
  result.scores.resize(catalog.size());
  result.features = query.descriptors.rows;
  cv::BFMatcher matcher(cv::NORM_L2);
  std::vector<std::vector<cv::DMatch>> knn;
  std::vector<cv::Point2f> view_points, query_points;
  for (size_t v = 0; v < catalog.size(); ++v) {
    const ImageFeatures& view = catalog[v];
    if (query.descriptors.rows == 0 || view.descriptors.rows < 2) continue;
    const Stopwatch match_watch;
    knn.clear();
    matcher.knnMatch(query.descriptors, view.descriptors, knn, 2);
    view_points.clear();
    query_points.clear();
    for (const std::vector<cv::DMatch>& m : knn) {
      if (m.size() == 2 && m[0].distance < options.ratio * m[1].distance) {
        view_points.push_back(view.points[m[0].trainIdx]);
        query_points.push_back(query.points[m[0].queryIdx]);
      }
    }
    result.match_ms += match_watch.WallMs();
    result.match_cpu_ms += match_watch.CpuMs();
    ViewScore& score = result.scores[v];
    score.matches = static_cast<int>(query_points.size());
    if (score.matches < 4) continue;
    const Stopwatch ransac_watch;
    // View -> query, so that the threshold is in the query's working pixels.
    cv::Mat mask;
    cv::Mat h = cv::findHomography(view_points, query_points, cv::RANSAC, options.ransac_px, mask);
    if (!h.empty()) score.inliers = cv::countNonZero(mask);
    result.ransac_ms += ransac_watch.WallMs();
    result.ransac_cpu_ms += ransac_watch.CpuMs();
  }
  return result;
}

enum class Variant { kMatchCount, kRansac };

const char* VariantName(Variant variant) {
  return variant == Variant::kMatchCount ? "match_count" : "ransac";
}

// Views with a positive score, best first; ties go to more matches, then to the earlier view,
// so that the ranking is a pure function of the scores.
std::vector<int> RankViews(const std::vector<ViewScore>& scores, Variant variant) {
  std::vector<int> order;
  for (int v = 0; v < static_cast<int>(scores.size()); ++v) {
    const int s = variant == Variant::kMatchCount ? scores[v].matches : scores[v].inliers;
    if (s > 0) order.push_back(v);
  }
  std::sort(order.begin(), order.end(), [&](int a, int b) {
    if (variant == Variant::kRansac && scores[a].inliers != scores[b].inliers) {
      return scores[a].inliers > scores[b].inliers;
    }
    if (scores[a].matches != scores[b].matches) return scores[a].matches > scores[b].matches;
    return a < b;
  });
  return order;
}

// Linear interpolation between order statistics (numpy's default); NaN when empty.
double Percentile(std::vector<double> values, double p) {
  if (values.empty()) return std::nan("");
  std::sort(values.begin(), values.end());
  const double pos = p / 100.0 * (values.size() - 1);
  const size_t lo = static_cast<size_t>(std::floor(pos));
  const size_t hi = std::min(lo + 1, values.size() - 1);
  return values[lo] + (pos - lo) * (values[hi] - values[lo]);
}

nlohmann::json Ratio(int num, int den) {
  if (den == 0) return nullptr;
  return static_cast<double>(num) / den;
}

// Rounds to `decimals` places (the nearest double, so JSON prints it short); NaN becomes null.
nlohmann::json Round(double value, int decimals) {
  if (std::isnan(value)) return nullptr;
  const double scale = std::pow(10.0, decimals);
  return std::round(value * scale) / scale;
}

std::string Cell(const nlohmann::json& value, int precision) {
  if (value.is_null()) return "-";
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%.*f", precision, value.get<double>());
  return buf;
}

// Its implicit moves are nlohmann::json's, which are noexcept; the check reads the assertions
// inside them as throwing.
// NOLINTNEXTLINE(bugprone-exception-escape)
struct Evaluation {
  nlohmann::json summary;
  std::vector<nlohmann::json> per_query;
};

Evaluation Evaluate(Variant variant, const std::vector<Entry>& catalog,
                    const std::vector<Entry>& queries, const std::vector<QueryResult>& results,
                    const Options& options, double catalog_extraction_s) {
  int known = 0, unknown = 0, correct_at_1 = 0, correct_at_5 = 0, false_accepts = 0,
      false_rejects = 0;
  double ukbench_sum = 0;
  std::vector<double> match_ms, match_cpu_ms, sift_ms, sift_cpu_ms;
  Evaluation eval;
  for (size_t q = 0; q < queries.size(); ++q) {
    const QueryResult& r = results[q];
    const std::vector<int> order = RankViews(r.scores, variant);
    std::string answer = kUnknownLabel;
    int best = 0;
    if (!order.empty()) {
      const ViewScore& s = r.scores[order[0]];
      best = variant == Variant::kMatchCount ? s.matches : s.inliers;
      if (variant == Variant::kMatchCount || best >= options.min_inliers) {
        answer = catalog[order[0]].label;
      }
    }
    std::vector<std::string> top_labels;
    for (int v : order) {
      if (static_cast<int>(top_labels.size()) == kTopLabels) break;
      const std::string& label = catalog[v].label;
      if (std::find(top_labels.begin(), top_labels.end(), label) == top_labels.end()) {
        top_labels.push_back(label);
      }
    }
    const std::string& truth = queries[q].label;
    if (truth == kUnknownLabel) {
      ++unknown;
      if (answer != kUnknownLabel) ++false_accepts;
    } else {
      ++known;
      if (answer == truth) ++correct_at_1;
      if (answer == kUnknownLabel) ++false_rejects;
      if (std::find(top_labels.begin(), top_labels.end(), truth) != top_labels.end()) {
        ++correct_at_5;
      }
    }
    int group_hits = 0;
    for (int i = 0; i < std::min<int>(kUkbenchTop, order.size()); ++i) {
      if (catalog[order[i]].label == truth) ++group_hits;
    }
    ukbench_sum += group_hits;
    match_ms.push_back(variant == Variant::kMatchCount ? r.match_ms : r.match_ms + r.ransac_ms);
    match_cpu_ms.push_back(variant == Variant::kMatchCount ? r.match_cpu_ms
                                                           : r.match_cpu_ms + r.ransac_cpu_ms);
    sift_ms.push_back(r.sift_ms);
    sift_cpu_ms.push_back(r.sift_cpu_ms);
    nlohmann::json pq = {{"answer", answer}, {"best_score", best}, {"top_labels", top_labels}};
    if (!order.empty()) pq["best_view"] = catalog[order[0]].relative_path;
    if (options.metric == "ukbench") pq["ukbench_hits"] = group_hits;
    eval.per_query.push_back(std::move(pq));
  }
  nlohmann::json& s = eval.summary;
  s["queries"] = queries.size();
  s["known_queries"] = known;
  s["unknown_queries"] = unknown;
  s["recall_at_1"] = Ratio(correct_at_1, known);
  s["recall_at_5"] = Ratio(correct_at_5, known);
  s["false_accept_rate"] = Ratio(false_accepts, unknown);
  s["false_reject_rate"] = Ratio(false_rejects, known);
  if (options.metric == "ukbench") s["ukbench_score"] = ukbench_sum / queries.size();
  s["median_ms"] = Round(Percentile(match_ms, 50), 2);
  s["p95_ms"] = Round(Percentile(match_ms, 95), 2);
  s["cpu_median_ms"] = Round(Percentile(match_cpu_ms, 50), 2);
  s["cpu_p95_ms"] = Round(Percentile(match_cpu_ms, 95), 2);
  s["sift_median_ms"] = Round(Percentile(sift_ms, 50), 2);
  s["sift_p95_ms"] = Round(Percentile(sift_ms, 95), 2);
  s["sift_cpu_median_ms"] = Round(Percentile(sift_cpu_ms, 50), 2);
  s["sift_cpu_p95_ms"] = Round(Percentile(sift_cpu_ms, 95), 2);
  s["catalog_extraction_s"] = Round(catalog_extraction_s, 3);
  return eval;
}

int Fail(const absl::Status& status) {
  std::cerr << "bruteforce_baseline: " << status.message() << "\n";
  return kExitBadInput;
}

// The queries manifest: every --query-stride'th entry, from the first.
absl::StatusOr<std::vector<Entry>> ReadQueries(const Options& options) {
  absl::StatusOr<std::vector<Entry>> queries = ReadManifest(options.queries, /*is_catalog=*/false);
  if (!queries.ok() || options.query_stride <= 1) return queries;
  std::vector<Entry> subset;
  for (size_t i = 0; i < queries->size(); i += options.query_stride) {
    subset.push_back((*queries)[i]);
  }
  return subset;
}

// The catalog's labels; warns on stderr about known queries whose label no view has.
std::set<std::string> CatalogLabels(const std::vector<Entry>& catalog,
                                    const std::vector<Entry>& queries) {
  std::set<std::string> catalog_labels;
  for (const Entry& e : catalog) catalog_labels.insert(e.label);
  int absent = 0;
  for (const Entry& e : queries) {
    if (e.label != kUnknownLabel && !catalog_labels.count(e.label)) ++absent;
  }
  if (absent > 0) {
    std::cerr << "warning: " << absent << " known queries have a label that no catalog view has; "
              << "they count as wrong\n";
  }
  return catalog_labels;
}

// Every catalog view's features, with the totals the report gives.
struct CatalogFeatures {
  std::vector<ImageFeatures> views;  // one per catalog entry
  double extraction_s = 0;           // wall time of the whole extraction
  size_t features = 0;
  double sift_cpu_ms = 0;
  std::vector<double> sift_ms;  // per view
};

absl::StatusOr<CatalogFeatures> ExtractCatalog(const std::vector<Entry>& catalog,
                                               const Options& options) {
  const int n_views = static_cast<int>(catalog.size());
  CatalogFeatures out;
  out.views.resize(n_views);
  const Clock::time_point start = Clock::now();
  absl::Status status = ParallelForFirstError(n_views, options.threads, [&](int i) -> absl::Status {
    absl::StatusOr<ImageFeatures> f = Extract(catalog[i], options);
    if (!f.ok()) return f.status();
    out.views[i] = *std::move(f);
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  out.extraction_s = MsSince(start) / 1000.0;
  for (const ImageFeatures& f : out.views) {
    out.features += f.points.size();
    out.sift_ms.push_back(f.sift_ms);
    out.sift_cpu_ms += f.sift_cpu_ms;
  }
  return out;
}

// Extracts every query's features and matches them against every view, with progress on
// stderr; *wall_s gets the wall time of it all.
absl::StatusOr<std::vector<QueryResult>> MatchQueries(const std::vector<Entry>& queries,
                                                      const std::vector<ImageFeatures>& views,
                                                      const Options& options, double* wall_s) {
  const int n_queries = static_cast<int>(queries.size());
  std::vector<QueryResult> results(n_queries);
  struct Progress {
    odu::core::Mutex mu;
    int done ABSL_GUARDED_BY(mu) = 0;
  } progress;
  const Clock::time_point start = Clock::now();
  absl::Status status =
      ParallelForFirstError(n_queries, options.threads, [&](int i) -> absl::Status {
        absl::StatusOr<ImageFeatures> f = Extract(queries[i], options);
        if (!f.ok()) return f.status();
        absl::StatusOr<QueryResult> r;
        try {
          r = MatchQuery(*f, views, options);
        } catch (const cv::Exception& e) {
          return absl::InternalError(
              absl::StrCat(queries[i].where, ": matching failed: ", e.what()));
        }
        if (!r.ok()) return r.status();
        r->decode_ms = f->decode_ms;
        r->sift_ms = f->sift_ms;
        r->sift_cpu_ms = f->sift_cpu_ms;
        results[i] = *std::move(r);
        odu::core::MutexLock lock(&progress.mu);
        const int done = ++progress.done;
        if (done % 50 == 0 || done == n_queries) {
          std::cerr << "  " << done << "/" << n_queries << " queries, "
                    << static_cast<int>(MsSince(start) / 1000) << " s\n";
        }
        return absl::OkStatus();
      });
  if (!status.ok()) return status;
  *wall_s = MsSince(start) / 1000.0;
  return results;
}

nlohmann::json ConfigJson(const Options& options) {
  return {{"catalog", options.catalog},
          {"queries", options.queries},
          {"max_side", options.max_side},
          {"min_side", options.min_side},
          {"ratio", options.ratio},
          {"ransac_px", options.ransac_px},
          {"min_inliers", options.min_inliers},
          {"threads", options.threads},
          {"query_stride", options.query_stride},
          {"metric", options.metric},
          {"sift", "cv::SIFT::create() defaults"},
          {"opencv", CV_VERSION}};
}

// Prints the catalog and query lines and a row per variant; returns the JSON report but for its
// "wall_s".
nlohmann::json Report(const Options& options, const std::vector<Entry>& catalog,
                      const std::vector<Entry>& queries, size_t num_labels,
                      const CatalogFeatures& views, const std::vector<QueryResult>& results,
                      double query_wall_s) {
  const int n_views = static_cast<int>(catalog.size());
  const int n_queries = static_cast<int>(queries.size());
  size_t query_features = 0;
  for (const QueryResult& r : results) query_features += r.features;
  std::printf(
      "catalog %s: %d views, %zu labels, %.0f SIFT features/view, extraction %.2f s "
      "(%d threads)\n",
      options.catalog.c_str(), n_views, num_labels, static_cast<double>(views.features) / n_views,
      views.extraction_s, options.threads);
  std::printf("queries %s: %d, %.0f SIFT features/query, wall %.2f s\n", options.queries.c_str(),
              n_queries, static_cast<double>(query_features) / n_queries, query_wall_s);
  const bool ukbench = options.metric == "ukbench";
  std::printf("%-12s %7s %6s %6s %6s %6s%s %10s %10s %10s %10s %10s %10s\n", "variant", "queries",
              "R@1", "R@5", "FAR", "FRR", ukbench ? " UKBench" : "", "match_med", "match_p95",
              "match_cpu", "sift_med", "sift_p95", "sift_cpu");

  nlohmann::json out;
  out["config"] = ConfigJson(options);
  out["catalog"] = {{"views", n_views},
                    {"labels", num_labels},
                    {"features_per_view", static_cast<double>(views.features) / n_views},
                    {"extraction_s", Round(views.extraction_s, 3)},
                    {"sift_cpu_s", Round(views.sift_cpu_ms / 1000, 3)},
                    {"sift_median_ms", Round(Percentile(views.sift_ms, 50), 2)}};
  out["timing_notes"] =
      "per-query single-core times with --threads queries in flight (OpenCV threads off); "
      "median_ms/p95_ms wall, cpu_* thread CPU time: knnMatch+ratio test (match_count) or "
      "knnMatch+ratio test+findHomography (ransac) over all views; sift_*: resize+"
      "detectAndCompute, decoding excluded; match_cpu/sift_cpu columns are CPU medians; "
      "recall_at_5 is over the ranking and ignores the unknown decision";
  std::vector<nlohmann::json> per_query(n_queries);
  for (int q = 0; q < n_queries; ++q) {
    per_query[q] = {{"path", queries[q].relative_path},
                    {"label", queries[q].label},
                    {"features", results[q].features}};
  }
  for (Variant variant : {Variant::kMatchCount, Variant::kRansac}) {
    Evaluation eval = Evaluate(variant, catalog, queries, results, options, views.extraction_s);
    const nlohmann::json& s = eval.summary;
    std::printf("%-12s %7d %6s %6s %6s %6s", VariantName(variant), n_queries,
                Cell(s["recall_at_1"], 3).c_str(), Cell(s["recall_at_5"], 3).c_str(),
                Cell(s["false_accept_rate"], 3).c_str(), Cell(s["false_reject_rate"], 3).c_str());
    if (ukbench) std::printf(" %7s", Cell(s["ukbench_score"], 3).c_str());
    std::printf(" %10s %10s %10s %10s %10s %10s\n", Cell(s["median_ms"], 1).c_str(),
                Cell(s["p95_ms"], 1).c_str(), Cell(s["cpu_median_ms"], 1).c_str(),
                Cell(s["sift_median_ms"], 1).c_str(), Cell(s["sift_p95_ms"], 1).c_str(),
                Cell(s["sift_cpu_median_ms"], 1).c_str());
    out[VariantName(variant)] = s;
    for (int q = 0; q < n_queries; ++q) per_query[q][VariantName(variant)] = eval.per_query[q];
  }
  out["per_query"] = per_query;
  return out;
}

int Run(const Options& options) {
  const Clock::time_point run_start = Clock::now();
  absl::StatusOr<std::vector<Entry>> catalog = ReadManifest(options.catalog, /*is_catalog=*/true);
  if (!catalog.ok()) return Fail(catalog.status());
  absl::StatusOr<std::vector<Entry>> queries = ReadQueries(options);
  if (!queries.ok()) return Fail(queries.status());
  const std::set<std::string> catalog_labels = CatalogLabels(*catalog, *queries);

  absl::StatusOr<CatalogFeatures> views = ExtractCatalog(*catalog, options);
  if (!views.ok()) return Fail(views.status());
  double query_wall_s = 0;
  absl::StatusOr<std::vector<QueryResult>> results =
      MatchQueries(*queries, views->views, options, &query_wall_s);
  if (!results.ok()) return Fail(results.status());

  nlohmann::json out =
      Report(options, *catalog, *queries, catalog_labels.size(), *views, *results, query_wall_s);
  const double wall_s = MsSince(run_start) / 1000.0;
  out["wall_s"] = Round(wall_s, 3);
  std::printf("wall %.2f s\n", wall_s);

  if (!options.json.empty()) {
    std::ofstream f(options.json);
    f << out.dump(2) << "\n";
    if (!f) {
      return Fail(absl::UnavailableError(absl::StrCat("cannot write '", options.json, "'")));
    }
  }
  return 0;
}

}  // namespace
}  // namespace odu::bench

int Main(int argc, char** argv) {
  odu::bench::Options options;
  CLI::App app{"Brute-force OpenCV SIFT + ratio test + RANSAC baseline over TSV manifests"};
  app.add_option("--catalog", options.catalog, "catalog manifest (path<TAB>label)")->required();
  app.add_option("--queries", options.queries, "queries manifest (path<TAB>label)")->required();
  app.add_option("--json", options.json, "write metrics and per-query answers here");
  app.add_option("--max-side", options.max_side, "downscale longer side to at most this (0: never)")
      ->capture_default_str();
  app.add_option("--min-side", options.min_side, "upscale longer side to at least this (0: never)")
      ->capture_default_str();
  app.add_option("--ratio", options.ratio, "Lowe ratio test threshold")->capture_default_str();
  app.add_option("--ransac-px", options.ransac_px, "RANSAC threshold, query working pixels")
      ->capture_default_str();
  app.add_option("--min-inliers", options.min_inliers, "RANSAC variant: fewer inliers = unknown")
      ->capture_default_str();
  app.add_option("--threads", options.threads, "worker threads")->capture_default_str();
  app.add_option("--query-stride", options.query_stride,
                 "evaluate every Nth query of the manifest, starting with the first")
      ->capture_default_str();
  app.add_option("--metric", options.metric, "recognition, or ukbench (adds the UKBench score)")
      ->capture_default_str();
  if (const std::optional<int> exit_code = odu::bench::ParseFlags(app, argc, argv)) {
    return *exit_code;
  }
  if (absl::Status s = options.Validate(); !s.ok()) return odu::bench::Fail(s);
  // glibc would otherwise mmap/munmap SIFT's ~2 MB pyramid buffers on every call and pay the
  // page faults each time (0.07-0.10 s vs 0.028 s per 348 px image, identical keypoints;
  // ../shared/reference/performance-notes.md): keep them on the heap so that SIFT times measure
  // SIFT.
  // Before any thread starts: mallopt's MT-unsafety does not apply.
  mallopt(M_MMAP_THRESHOLD, 32 << 20);   // NOLINT(concurrency-mt-unsafe)
  mallopt(M_TRIM_THRESHOLD, 256 << 20);  // NOLINT(concurrency-mt-unsafe)
  // Parallelism is over images; OpenCV's own threads would oversubscribe the cores.
  cv::setNumThreads(1);
  try {
    return odu::bench::Run(options);
  } catch (const std::exception& e) {
    std::cerr << "bruteforce_baseline: " << e.what() << "\n";
    return 1;
  }
}

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bruteforce_baseline", [&] { return Main(argc, argv); });
}
