// Accuracy on the real datasets (../shared/data or $ODU_DATA), with the shipped defaults.
// Each test skips with a message when the data is absent. The bounds are regression guards a
// little below what docs/EVALUATION.md reports, not the targets themselves.
#include "eval.h"

#include <gtest/gtest.h>

#include "catalog.h"
#include "model_file.h"
#include "test_support.h"

namespace odu::cli {
namespace {

EvalReport BuildAndEval(const std::string& catalog, const std::string& queries, bool ukbench) {
  absl::StatusOr<std::vector<ManifestEntry>> c = ReadManifest(catalog);
  EXPECT_TRUE(c.ok()) << c.status();
  absl::StatusOr<std::vector<ManifestEntry>> q = ReadManifest(queries);
  EXPECT_TRUE(q.ok()) << q.status();
  if (!c.ok() || !q.ok()) return {};
  BuildSettings settings;
  absl::StatusOr<std::unique_ptr<core::Model>> model = BuildFromManifest(*c, settings);
  EXPECT_TRUE(model.ok()) << model.status();
  if (!model.ok()) return {};
  EvalOptions options;
  options.recognizer = settings.recognizer;
  options.ukbench = ukbench;
  options.threads = 2;
  absl::StatusOr<EvalReport> report = Evaluate(**model, *q, options);
  EXPECT_TRUE(report.ok()) << report.status();
  if (!report.ok()) return {};
  std::cout << catalog << " -> " << queries << "\n" << report->ToTable();
  return *report;
}

#define REQUIRE_DATA(dir)                                   \
  std::optional<std::string> dir = odu::testing::DataDir(); \
  if (!dir) GTEST_SKIP() << "real datasets not found (../shared/data or $ODU_DATA)"

TEST(EvalOnRealData, SmvsDvdClosedSet) {
  REQUIRE_DATA(data);
  EvalReport r =
      BuildAndEval(*data + "/smvs-dvd/catalog.tsv", *data + "/smvs-dvd/queries.tsv", false);
  EXPECT_EQ(r.queries, 100);
  EXPECT_GE(r.recall_at_1, 0.95);
}

TEST(EvalOnRealData, SmvsDvdOpenSet) {
  REQUIRE_DATA(data);
  EvalReport r = BuildAndEval(*data + "/smvs-dvd/catalog-open.tsv",
                              *data + "/smvs-dvd/queries-open.tsv", false);
  EXPECT_EQ(r.unknown, 20);
  EXPECT_LE(r.false_accept_rate,
            0.05);  // the target: FAR <= 5 % at FRR <= 5 % (measured 0 / 1.25 %)
  EXPECT_LE(r.false_reject_rate, 0.05);
}

TEST(EvalOnRealData, GroceryIconicCatalog) {
  REQUIRE_DATA(data);
  EvalReport r = BuildAndEval(*data + "/grocery-packages/catalog-iconic.tsv",
                              *data + "/grocery-packages/queries-test.tsv", false);
  EXPECT_GT(r.queries, 100);
  EXPECT_GE(r.ranking_recall_at_1, 0.75);  // measured 0.786
  EXPECT_GE(r.recall_at_1, 0.74);          // accepted; measured 0.766 (brute force by count 0.752)
}

TEST(EvalOnRealData, UkbenchSample) {
  REQUIRE_DATA(data);
  EvalReport r = BuildAndEval(*data + "/ukbench-sample/catalog.tsv",
                              *data + "/ukbench-sample/queries.tsv", true);
  EXPECT_EQ(r.queries, 56);
  EXPECT_GE(r.ukbench_score, 3.7);
}

}  // namespace
}  // namespace odu::cli
