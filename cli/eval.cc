#include "eval.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <fstream>
#include <iostream>
#include <mutex>
#include <sstream>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "model_file.h"
#include "odu/core/calibration.h"
#include "odu/core/thread_pool.h"

namespace odu::cli {

namespace {

double Percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const double pos = p * (v.size() - 1);
  const size_t lo = static_cast<size_t>(std::floor(pos));
  const size_t hi = std::min(v.size() - 1, lo + 1);
  return v[lo] + (v[hi] - v[lo]) * (pos - lo);
}

}  // namespace

absl::StatusOr<EvalReport> Evaluate(const core::Model& model,
                                    const std::vector<ManifestEntry>& queries,
                                    const EvalOptions& options) {
  if (absl::Status s = options.recognizer.Validate(); !s.ok()) return s;
  core::RecognizerOptions ropts = options.recognizer;
  ropts.top_n = std::max(ropts.top_n, 5);
  SteadyClock clock;
  return EvaluateWith(queries, options, [&](const ManifestEntry& q) -> absl::StatusOr<Answer> {
    absl::StatusOr<cv::Mat> img = ReadImage(q.path);
    if (!img.ok()) return img.status();
    absl::StatusOr<core::Recognition> r = model.Recognize(*img, ropts, &clock);
    if (!r.ok()) return r.status();
    Answer a;
    a.unknown = r->unknown;
    for (const core::Detection& d : r->objects) a.labels.push_back(d.label);
    if (!r->objects.empty()) {
      a.confidence = r->objects.front().confidence;
      a.score = r->objects.front().score;
      a.inliers = r->objects.front().inliers;
    }
    for (size_t k = 0; k < r->views.size() && k < 4; ++k) {
      a.view_labels.push_back(model.labels()[r->views[k].object_id]);
    }
    a.features_ms = r->times.features_ms;
    return a;
  });
}

absl::StatusOr<EvalReport> EvaluateWith(
    const std::vector<ManifestEntry>& queries, const EvalOptions& options,
    const std::function<absl::StatusOr<Answer>(const ManifestEntry&)>& recognize) {
  if (queries.empty()) return absl::InvalidArgumentError("the queries manifest lists no queries");
  EvalReport report;
  report.outcomes.resize(queries.size());
  std::vector<absl::Status> status(queries.size());
  SteadyClock clock;
  core::ParallelFor(queries.size(), options.threads, [&](size_t i, int) {
    {
      QueryOutcome& o = report.outcomes[i];
      o.path = queries[i].path;
      o.truth = queries[i].label;
      const double t0 = clock.NowMs();
      absl::StatusOr<Answer> r = recognize(queries[i]);
      o.ms = clock.NowMs() - t0;
      if (!r.ok()) {
        status[i] = absl::Status(r.status().code(),
                                 absl::StrCat(queries[i].path, ": ", r.status().message()));
        return;
      }
      o.features_ms = r->features_ms;
      o.answer = r->unknown || r->labels.empty() ? kUnknownLabel : r->labels.front();
      if (!r->labels.empty()) {
        o.top_label = r->labels.front();
        o.confidence = r->confidence;
        o.score = r->score;
        o.inliers = r->inliers;
      }
      o.correct = o.answer == o.truth;
      for (size_t k = 0; k < r->labels.size() && k < 5; ++k) {
        o.in_top5 = o.in_top5 || r->labels[k] == o.truth;
      }
      if (options.ukbench) {
        for (const std::string& l : r->view_labels) o.ukbench_hits += l == o.truth ? 1 : 0;
      }
    }
  });
  for (const absl::Status& s : status) {
    if (!s.ok()) return s;
  }

  int r1 = 0, rr1 = 0, r5 = 0, fa = 0, fr = 0, right = 0, uk = 0;
  std::vector<double> ms, fms, conf;
  std::vector<char> top_right;
  for (const QueryOutcome& o : report.outcomes) {
    ms.push_back(o.ms);
    fms.push_back(o.features_ms);
    const bool is_unknown = o.truth == kUnknownLabel;
    right += o.correct ? 1 : 0;
    conf.push_back(o.confidence);
    top_right.push_back(!is_unknown && o.top_label == o.truth);
    if (is_unknown) {
      ++report.unknown;
      fa += o.answer != kUnknownLabel ? 1 : 0;
    } else {
      ++report.known;
      r1 += o.correct ? 1 : 0;
      rr1 += o.top_label == o.truth ? 1 : 0;
      r5 += o.in_top5 ? 1 : 0;
      fr += o.answer == kUnknownLabel ? 1 : 0;
      uk += o.ukbench_hits;
    }
  }
  report.queries = static_cast<int>(queries.size());
  const double known = std::max(1, report.known);
  report.recall_at_1 = r1 / known;
  report.ranking_recall_at_1 = rr1 / known;
  report.recall_at_5 = r5 / known;
  report.false_reject_rate = fr / known;
  report.false_accept_rate = report.unknown > 0 ? static_cast<double>(fa) / report.unknown : -1;
  report.accuracy = static_cast<double>(right) / report.queries;
  if (options.ukbench) report.ukbench_score = uk / known;
  report.median_ms = Percentile(ms, 0.5);
  report.p95_ms = Percentile(ms, 0.95);
  report.median_features_ms = Percentile(fms, 0.5);
  const core::Reliability rel = core::MeasureReliability(conf, top_right);
  report.ece = rel.ece;
  report.brier = rel.brier;
  return report;
}

nlohmann::json EvalReport::ToJson(bool with_outcomes) const {
  nlohmann::json j;
  j["queries"] = queries;
  j["known_queries"] = known;
  j["unknown_queries"] = unknown;
  j["recall_at_1"] = recall_at_1;
  j["ranking_recall_at_1"] = ranking_recall_at_1;
  j["recall_at_5"] = recall_at_5;
  j["false_accept_rate"] = false_accept_rate >= 0 ? nlohmann::json(false_accept_rate) : nullptr;
  j["false_reject_rate"] = false_reject_rate;
  j["accuracy"] = accuracy;
  j["ukbench_score"] = ukbench_score >= 0 ? nlohmann::json(ukbench_score) : nullptr;
  j["median_ms"] = median_ms;
  j["p95_ms"] = p95_ms;
  j["median_features_ms"] = median_features_ms;
  j["calibration_ece"] = ece;
  j["calibration_brier"] = brier;
  if (with_outcomes) {
    nlohmann::json rows = nlohmann::json::array();
    for (const QueryOutcome& o : outcomes) {
      rows.push_back({{"path", o.path},
                      {"truth", o.truth},
                      {"answer", o.answer},
                      {"top_label", o.top_label},
                      {"confidence", o.confidence},
                      {"score", o.score},
                      {"inliers", o.inliers},
                      {"ms", o.ms}});
    }
    j["outcomes"] = rows;
  }
  return j;
}

std::string EvalReport::ToTable() const {
  std::ostringstream s;
  auto row = [&](const std::string& k, const std::string& v) {
    s << absl::StrFormat("  %-22s %s\n", k, v);
  };
  row("queries", absl::StrCat(queries, " (", known, " known, ", unknown, " unknown)"));
  row("recall@1", absl::StrFormat("%.4f", recall_at_1));
  row("ranking recall@1", absl::StrFormat("%.4f", ranking_recall_at_1));
  row("recall@5", absl::StrFormat("%.4f", recall_at_5));
  row("false accept rate",
      false_accept_rate >= 0 ? absl::StrFormat("%.4f", false_accept_rate) : "n/a");
  row("false reject rate", absl::StrFormat("%.4f", false_reject_rate));
  if (ukbench_score >= 0) row("ukbench score", absl::StrFormat("%.3f", ukbench_score));
  row("median / p95 ms",
      absl::StrFormat("%.1f / %.1f (SIFT median %.1f)", median_ms, p95_ms, median_features_ms));
  row("calibration ECE", absl::StrFormat("%.3f (Brier %.3f)", ece, brier));
  return s.str();
}

absl::Status EvalReport::Emit(bool json, bool with_outcomes, const std::string& report_path) const {
  if (json) {
    std::cout << ToJson(with_outcomes).dump(2) << "\n";
  } else {
    std::cout << ToTable();
  }
  if (!report_path.empty()) {
    std::ofstream out(report_path);
    out << ToJson(with_outcomes).dump(2) << "\n";
    if (!out) return absl::PermissionDeniedError("cannot write " + report_path);
  }
  return absl::OkStatus();
}

}  // namespace odu::cli
