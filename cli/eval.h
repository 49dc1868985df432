// Evaluation of a model on a queries manifest: the report of `odufinder eval`.
#pragma once

#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "catalog.h"
#include "odu/core/recognizer.h"

namespace odu::cli {

struct EvalOptions {
  core::RecognizerOptions recognizer;
  bool ukbench = false;  // also the UKBench score (view-level top 4, the query itself counts)
  int threads = 1;       // queries in parallel; 1 keeps per-query latency uncontended
};

struct QueryOutcome {
  std::string path;
  std::string truth;
  std::string answer;     // top label, or "__unknown__" when not accepted
  std::string top_label;  // top candidate whatever its confidence
  double confidence = 0;
  double score = 0;
  int inliers = 0;
  bool correct = false;  // answer == truth (unknown queries: answer is unknown)
  bool in_top5 = false;
  int ukbench_hits = 0;
  double ms = 0;  // decode + whole recognition
  double features_ms = 0;
};

struct EvalReport {
  int queries = 0;
  int known = 0;
  int unknown = 0;
  double recall_at_1 = 0;          // known queries answered with the right, accepted label
  double ranking_recall_at_1 = 0;  // known queries whose top candidate is right (any confidence)
  double recall_at_5 = 0;
  double false_accept_rate = -1;  // -1 when there are no __unknown__ queries
  double false_reject_rate = 0;
  double accuracy = 0;  // all queries, unknown counted right when answered unknown
  double ukbench_score = -1;
  double median_ms = 0;
  double p95_ms = 0;
  double median_features_ms = 0;
  double ece = 0;  // calibration of the top candidate's confidence
  double brier = 0;
  std::vector<QueryOutcome> outcomes;
  nlohmann::json ToJson(bool with_outcomes) const;
  std::string ToTable() const;
  // What `eval` prints: the JSON report on stdout with `json`, else the table; and the JSON
  // report written to `report_path` when one is given. PERMISSION_DENIED naming the file when
  // it cannot be written.
  absl::Status Emit(bool json, bool with_outcomes, const std::string& report_path) const;
};

// What one recognition answered, whoever ran it (a model in this process, or the service).
struct Answer {
  bool unknown = true;
  std::vector<std::string> labels;  // objects, best first
  double confidence = 0;            // of the first
  double score = 0;
  int inliers = 0;
  std::vector<std::string> view_labels;  // labels of the 4 best views (UKBench score)
  double features_ms = 0;
};

// The report over `queries`, each answered by `recognize` (called from options.threads
// threads at once).
absl::StatusOr<EvalReport> EvaluateWith(
    const std::vector<ManifestEntry>& queries, const EvalOptions& options,
    const std::function<absl::StatusOr<Answer>(const ManifestEntry&)>& recognize);

absl::StatusOr<EvalReport> Evaluate(const core::Model& model,
                                    const std::vector<ManifestEntry>& queries,
                                    const EvalOptions& options);

}  // namespace odu::cli
