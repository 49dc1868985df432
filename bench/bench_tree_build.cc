// Vocabulary tree training time: odu::core::VocabularyTree::Build against a hierarchical
// k-means made of per-node cv::kmeans calls (same K, L, iteration cap, k-means++ seeding,
// 1 attempt), side by side on the same data in one run. Median of --reps repetitions.
//
//   bench_tree_build [--n 1000000] [--subset 200000] [--k 10] [--l 6] [--iterations 20]
//                    [--threads 2] [--reps 5] [--full-baseline]
//
// The cv::kmeans baseline runs on the first --subset rows (ours runs there too, for the
// ratio); ours alone also runs on all --n rows. --full-baseline runs cv::kmeans on all rows.
#include <sys/resource.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <functional>
#include <opencv2/core.hpp>
#include <optional>
#include <string>
#include <vector>

#include "bench_flags.h"
#include "odu/core/vocabulary_tree.h"
#include "test_support.h"

namespace {

using Clock = std::chrono::steady_clock;

struct Args {
  int n = 1000000;
  int subset = 200000;
  int k = 10;
  int l = 6;
  int iterations = 20;
  int threads = 2;
  int reps = 5;
  bool full_baseline = false;
};

// nullopt: go on; otherwise main's exit code (0 after --help, 2 after CLI11's message).
std::optional<int> ParseArgs(int argc, char** argv, Args* a) {
  CLI::App app{"bench_tree_build: VocabularyTree::Build vs per-node cv::kmeans"};
  const CLI::Validator positive = odu::bench::Positive();
  app.add_option("--n", a->n, "descriptors ours is built on")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--subset", a->subset, "first rows both are built on (at most --n)")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--k", a->k, "branching factor K")->capture_default_str();
  app.add_option("--l", a->l, "levels L")->capture_default_str();
  app.add_option("--iterations", a->iterations, "k-means iteration cap per node")
      ->capture_default_str();
  app.add_option("--threads", a->threads, "threads of ours and of OpenCV")->capture_default_str();
  app.add_option("--reps", a->reps, "repetitions of each build (median)")
      ->check(positive)
      ->capture_default_str();
  app.add_flag("--full-baseline", a->full_baseline, "also run cv::kmeans on all --n rows");
  if (const std::optional<int> exit_code = odu::bench::ParseFlags(app, argc, argv)) {
    return exit_code;
  }
  a->subset = std::min(a->subset, a->n);
  return std::nullopt;
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  const size_t m = v.size() / 2;
  return v.size() % 2 == 1 ? v[m] : 0.5 * (v[m - 1] + v[m]);
}

// CPU seconds (user + system) of this process, all threads.
double CpuSeconds() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return static_cast<double>(u.ru_utime.tv_sec + u.ru_stime.tv_sec) +
         1e-6 * static_cast<double>(u.ru_utime.tv_usec + u.ru_stime.tv_usec);
}

// Wall and CPU seconds of each of `reps` runs of fn. The machine is shared, so CPU time is
// reported too: wall time includes waiting for cores other jobs hold.
struct Timing {
  std::vector<double> wall, cpu;
};
Timing Time(int reps, const std::function<void()>& fn) {
  Timing t;
  for (int r = 0; r < reps; ++r) {
    const double cpu = CpuSeconds();
    const auto start = Clock::now();
    fn();
    t.wall.push_back(std::chrono::duration<double>(Clock::now() - start).count());
    t.cpu.push_back(CpuSeconds() - cpu);
  }
  return t;
}

struct OursResult {
  uint32_t words = 0;
  uint32_t nodes = 0;
};

// words == 0 (after a message) when Build fails.
OursResult BuildOurs(const cv::Mat& d, const Args& a) {
  odu::core::VocabularyTree::Options o;
  o.branching = a.k;
  o.levels = a.l;
  o.max_iterations = a.iterations;
  o.num_threads = a.threads;
  auto tree = odu::core::VocabularyTree::Build(d, o, 0);
  if (!tree.ok()) {
    std::fprintf(stderr, "Build failed: %s\n", tree.status().ToString().c_str());
    return {};
  }
  return {(*tree)->NumWords(), (*tree)->NumNodes()};
}

// The straightforward way with OpenCV: every node copies its rows into a float matrix and
// calls cv::kmeans; nodes with fewer than K rows become leaves, as in ours. Stops when the
// centres no longer move (epsilon 0), like ours stops when labels no longer change.
OursResult BuildCvKmeans(const cv::Mat& data_f32, const Args& a) {
  struct Node {
    std::vector<int> rows;
    int depth;
  };
  std::vector<Node> queue;
  std::vector<int> all(data_f32.rows);
  for (int i = 0; i < data_f32.rows; ++i) all[i] = i;
  queue.push_back({std::move(all), 0});
  OursResult result{0, 1};
  const cv::TermCriteria criteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, a.iterations,
                                  0.0);
  for (size_t q = 0; q < queue.size(); ++q) {
    Node node = std::move(queue[q]);
    if (node.depth == a.l || static_cast<int>(node.rows.size()) < a.k) {
      ++result.words;
      continue;
    }
    cv::Mat points(static_cast<int>(node.rows.size()), data_f32.cols, CV_32F);
    for (size_t i = 0; i < node.rows.size(); ++i) {
      std::memcpy(points.ptr<float>(static_cast<int>(i)), data_f32.ptr<float>(node.rows[i]),
                  data_f32.cols * sizeof(float));
    }
    cv::Mat labels, centers;
    cv::kmeans(points, a.k, labels, criteria, 1, cv::KMEANS_PP_CENTERS, centers);
    std::vector<Node> children(a.k);
    for (size_t i = 0; i < node.rows.size(); ++i) {
      children[labels.at<int>(static_cast<int>(i))].rows.push_back(node.rows[i]);
    }
    for (Node& c : children) {
      if (c.rows.empty()) continue;
      c.depth = node.depth + 1;
      ++result.nodes;
      queue.push_back(std::move(c));
    }
  }
  return result;
}

}  // namespace

int Main(int argc, char** argv) {
  Args a;
  if (const std::optional<int> exit_code = ParseArgs(argc, argv, &a)) return *exit_code;
  cv::setNumThreads(a.threads);
  std::printf("bench_tree_build: K=%d L=%d max_iterations=%d threads=%d reps=%d (median)\n", a.k,
              a.l, a.iterations, a.threads, a.reps);
  std::printf("data: RandomDescriptors(n=%d, centres=%d, seed=1, spread=12)\n", a.n, a.n / 50);
  const auto gen_start = Clock::now();
  const cv::Mat data = odu::testing::RandomDescriptors(a.n, std::max(1, a.n / 50), 1);
  std::printf("  generated in %.1f s\n\n",
              std::chrono::duration<double>(Clock::now() - gen_start).count());
  const cv::Mat subset = data.rowRange(0, a.subset);
  cv::Mat subset_f32;
  subset.convertTo(subset_f32, CV_32F);

  OursResult ours_full, ours_sub, cv_sub;
  const Timing t_ours_sub = Time(a.reps, [&] { ours_sub = BuildOurs(subset, a); });
  const Timing t_cv_sub = Time(a.reps, [&] { cv_sub = BuildCvKmeans(subset_f32, a); });
  const Timing t_ours_full = Time(a.reps, [&] { ours_full = BuildOurs(data, a); });
  if (ours_sub.words == 0 || ours_full.words == 0) return 1;

  std::printf("%-34s %9s %10s %10s %10s %9s\n", "build", "rows", "wall s", "min wall", "cpu s",
              "words");
  auto row = [&](const char* name, int rows, const Timing& t, uint32_t words) {
    std::printf("%-34s %9d %10.2f %10.2f %10.2f %9u\n", name, rows, Median(t.wall),
                *std::min_element(t.wall.begin(), t.wall.end()), Median(t.cpu), words);
  };
  row("ours VocabularyTree::Build", a.subset, t_ours_sub, ours_sub.words);
  row("per-node cv::kmeans (float, PP)", a.subset, t_cv_sub, cv_sub.words);
  row("ours VocabularyTree::Build", a.n, t_ours_full, ours_full.words);
  Timing t_cv_full;
  if (a.full_baseline) {
    cv::Mat data_f32;
    data.convertTo(data_f32, CV_32F);
    OursResult cv_full;
    t_cv_full = Time(a.reps, [&] { cv_full = BuildCvKmeans(data_f32, a); });
    row("per-node cv::kmeans (float, PP)", a.n, t_cv_full, cv_full.words);
  }
  std::printf("\n(medians of %d; wall = elapsed, cpu = user+sys of all threads)\n", a.reps);
  std::printf("ratio cv::kmeans / ours on %d rows: wall %.1fx, cpu %.1fx (ours faster when > 1)\n",
              a.subset, Median(t_cv_sub.wall) / Median(t_ours_sub.wall),
              Median(t_cv_sub.cpu) / Median(t_ours_sub.cpu));
  if (a.full_baseline) {
    std::printf("ratio cv::kmeans / ours on %d rows: wall %.1fx, cpu %.1fx\n", a.n,
                Median(t_cv_full.wall) / Median(t_ours_full.wall),
                Median(t_cv_full.cpu) / Median(t_ours_full.cpu));
  }
  std::printf("ours on %d rows: %.2f s wall (target <= 60 s on 2 cores)\n", a.n,
              Median(t_ours_full.wall));
  return 0;
}

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_tree_build", [&] { return Main(argc, argv); });
}
