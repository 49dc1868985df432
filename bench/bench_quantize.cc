// Quantization throughput: odu::core::VocabularyTree (greedy descent over uint8 centroids)
// against nearest-neighbour search in a flat vocabulary with as many words as the tree has
// leaves (its leaf centroids, as float): cv::BFMatcher (NORM_L2, exact) and
// cv::FlannBasedMatcher (OpenCV defaults: 4 randomized KD-trees, 32 checks). Everything runs
// side by side in one process on the same descriptors; each figure is the median of --reps.
//
//   bench_quantize [--train 1000000] [--queries 1000000] [--k 10] [--l 6] [--reps 5]
//                  [--bf-queries 300] [--flann-queries 20000]
//
// Brute force over ~10^5..10^6 words is too slow for a million queries, so the baselines run
// on the first --bf-queries / --flann-queries query rows and are normalised per descriptor.
#include <sys/resource.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <functional>
#include <memory>
#include <opencv2/core.hpp>
#include <opencv2/features2d.hpp>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "bench_flags.h"
#include "byte_io.h"
#include "odu/core/vocabulary_tree.h"
#include "test_support.h"

namespace {

using Clock = std::chrono::steady_clock;

struct Args {
  int train = 1000000;
  int queries = 1000000;
  int k = 10;
  int l = 6;
  int reps = 5;
  int bf_queries = 300;
  int flann_queries = 20000;
};

// nullopt: go on; otherwise main's exit code (0 after --help, 2 after CLI11's message).
std::optional<int> ParseArgs(int argc, char** argv, Args* a) {
  CLI::App app{"bench_quantize: VocabularyTree quantization vs flat BFMatcher / FLANN"};
  const CLI::Validator positive = odu::bench::Positive();
  app.add_option("--train", a->train, "training descriptors (the tree is built on them)")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--queries", a->queries, "query descriptors, from the same centres")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--k", a->k, "branching factor K")->capture_default_str();
  app.add_option("--l", a->l, "levels L")->capture_default_str();
  app.add_option("--reps", a->reps, "repetitions of each timing (median)")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--bf-queries", a->bf_queries,
                 "queries for cv::BFMatcher (and the exact-NN check), at most --queries")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--flann-queries", a->flann_queries,
                 "queries for cv::FlannBasedMatcher, at most --queries")
      ->check(positive)
      ->capture_default_str();
  if (const std::optional<int> exit_code = odu::bench::ParseFlags(app, argc, argv)) {
    return exit_code;
  }
  a->bf_queries = std::min(a->bf_queries, a->queries);
  a->flann_queries = std::min(a->flann_queries, a->queries);
  return std::nullopt;
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  const size_t m = v.size() / 2;
  return v.size() % 2 == 1 ? v[m] : 0.5 * (v[m - 1] + v[m]);
}

double CpuSeconds() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return static_cast<double>(u.ru_utime.tv_sec + u.ru_stime.tv_sec) +
         1e-6 * static_cast<double>(u.ru_utime.tv_usec + u.ru_stime.tv_usec);
}

// Median wall and CPU seconds over `reps` runs. The machine is shared with other jobs, so the
// CPU column says how much work a run took even when it had to wait for a core.
struct Timing {
  double wall = 0, cpu = 0;
};
Timing Time(int reps, const std::function<void()>& fn) {
  std::vector<double> wall, cpu;
  for (int r = 0; r < reps; ++r) {
    const double c = CpuSeconds();
    const auto start = Clock::now();
    fn();
    wall.push_back(std::chrono::duration<double>(Clock::now() - start).count());
    cpu.push_back(CpuSeconds() - c);
  }
  return {Median(wall), Median(cpu)};
}

// The leaf centroids, read from the documented Serialize() format (the public API does not
// expose centroids): the flat vocabulary with exactly the tree's words, in word order.
cv::Mat LeafCentroids(const std::string& bytes) {
  odu::core::internal::ByteReader r(std::string_view(bytes).substr(8));
  r.U32();  // version
  r.U32();  // K
  r.U32();  // L
  r.U64();  // feature hash
  const uint32_t num_nodes = r.U32();
  const uint32_t num_words = r.U32();
  std::vector<uint32_t> count(num_nodes);
  for (uint32_t v = 0; v < num_nodes; ++v) {
    r.U32();
    count[v] = r.U32();
  }
  const std::string_view centroids = r.View(static_cast<size_t>(num_nodes) * 128);
  cv::Mat words(static_cast<int>(num_words), 128, CV_8UC1);
  int w = 0;
  for (uint32_t v = 0; v < num_nodes; ++v) {
    if (count[v] != 0) continue;
    std::memcpy(words.ptr(w++), centroids.data() + static_cast<size_t>(v) * 128, 128);
  }
  return words;
}

// The tree on the training rows; nullptr (after a message) when Build fails.
std::unique_ptr<odu::core::VocabularyTree> BuildTree(const Args& a, const cv::Mat& train) {
  odu::core::VocabularyTree::Options o;
  o.branching = a.k;
  o.levels = a.l;
  o.num_threads = 2;
  const auto build_start = Clock::now();
  auto built = odu::core::VocabularyTree::Build(train, o, 0);
  if (!built.ok()) {
    std::fprintf(stderr, "Build failed: %s\n", built.status().ToString().c_str());
    return nullptr;
  }
  const odu::core::VocabularyTree& tree = **built;
  std::printf("tree: %u words, %u nodes, %.1f MB, built in %.1f s (2 threads)\n", tree.NumWords(),
              tree.NumNodes(), tree.MemoryBytes() / 1e6,
              std::chrono::duration<double>(Clock::now() - build_start).count());
  return *std::move(built);
}

// Ours: QuantizeAll on the calling thread (32k-row calls), QuantizeAll in one call (on its
// threads), and Quantize() row by row, in that order; and the words they found (all agree).
struct Ours {
  Timing one_thread, all_threads, per_row;
  std::vector<uint32_t> words;
};

// nullopt (after a message) when the three disagree.
std::optional<Ours> TimeOurs(const odu::core::VocabularyTree& tree, const cv::Mat& queries,
                             const Args& a) {
  Ours ours;
  std::vector<uint32_t> words_1t(a.queries), words_single(a.queries);
  constexpr int kSlice = 32768;  // below QuantizeAll's threading threshold: calling thread only
  ours.one_thread = Time(a.reps, [&] {
    for (int begin = 0; begin < a.queries; begin += kSlice) {
      const int end = std::min(a.queries, begin + kSlice);
      const std::vector<uint32_t> w = tree.QuantizeAll(queries.rowRange(begin, end));
      std::copy(w.begin(), w.end(), words_1t.begin() + begin);
    }
  });
  ours.all_threads = Time(a.reps, [&] { ours.words = tree.QuantizeAll(queries); });
  ours.per_row = Time(a.reps, [&] {
    for (int i = 0; i < a.queries; ++i) words_single[i] = tree.Quantize(queries.ptr<uint8_t>(i));
  });
  if (words_1t != ours.words || words_1t != words_single) {
    std::fprintf(stderr, "MISMATCH between QuantizeAll and Quantize\n");
    return std::nullopt;
  }
  return ours;
}

// The baselines over the flat vocabulary: BFMatcher on the first --bf-queries rows, then FLANN
// on the first --flann-queries, and the nearest words they found.
struct Baselines {
  int vocabulary_rows = 0;
  Timing bf, flann;
  double flann_build_s = 0;  // not in flann's times
  std::vector<cv::DMatch> bf_matches, flann_matches;
};

Baselines TimeBaselines(const odu::core::VocabularyTree& tree, const cv::Mat& queries,
                        const Args& a) {
  Baselines out;
  // On float, as OpenCV's matchers need for NORM_L2.
  const cv::Mat vocabulary_u8 = LeafCentroids(tree.Serialize());
  cv::Mat vocabulary, queries_f32;
  vocabulary_u8.convertTo(vocabulary, CV_32F);
  out.vocabulary_rows = vocabulary.rows;
  queries.rowRange(0, std::max(a.bf_queries, a.flann_queries)).convertTo(queries_f32, CV_32F);
  const cv::Mat bf_q = queries_f32.rowRange(0, a.bf_queries);
  const cv::Mat flann_q = queries_f32.rowRange(0, a.flann_queries);

  // BFMatcher refuses train sets of 2^18 rows or more (IMGIDX_ONE), so a large vocabulary goes
  // in as a collection of slices; the match then names the slice (imgIdx).
  constexpr int kBfSlice = 200000;
  cv::BFMatcher bf(cv::NORM_L2);
  std::vector<int> slice_begin;
  for (int begin = 0; begin < vocabulary.rows; begin += kBfSlice) {
    bf.add(std::vector<cv::Mat>{
        vocabulary.rowRange(begin, std::min(vocabulary.rows, begin + kBfSlice))});
    slice_begin.push_back(begin);
  }
  out.bf = Time(a.reps, [&] { bf.match(bf_q, out.bf_matches); });
  for (cv::DMatch& m : out.bf_matches) m.trainIdx += slice_begin[m.imgIdx];

  cv::FlannBasedMatcher flann;
  const auto flann_build_start = Clock::now();
  flann.add(std::vector<cv::Mat>{vocabulary});
  flann.train();
  out.flann_build_s = std::chrono::duration<double>(Clock::now() - flann_build_start).count();
  out.flann = Time(a.reps, [&] { flann.match(flann_q, out.flann_matches); });
  return out;
}

// The table and the ratios; `hw` is the thread count of QuantizeAll's one call.
void Report(const Args& a, int hw, const Ours& ours, const Baselines& base) {
  // How often each method finds the exact nearest word (BFMatcher is the exact one).
  int ours_exact = 0, flann_exact = 0;
  for (int i = 0; i < a.bf_queries; ++i) {
    ours_exact += static_cast<int>(ours.words[i]) == base.bf_matches[i].trainIdx ? 1 : 0;
    flann_exact += base.flann_matches[i].trainIdx == base.bf_matches[i].trainIdx ? 1 : 0;
  }

  auto rate = [](int n, double seconds) { return n / seconds; };
  const double r_1t = rate(a.queries, ours.one_thread.wall);
  const double r_2t = rate(a.queries, ours.all_threads.wall);
  const double r_single = rate(a.queries, ours.per_row.wall);
  const double r_bf = rate(a.bf_queries, base.bf.wall);
  const double r_flann = rate(a.flann_queries, base.flann.wall);
  std::printf("\n%-46s %9s %10s %14s %12s %10s\n", "method", "queries", "wall s", "desc/s (wall)",
              "us/desc cpu", "exact NN");
  auto row = [&](const char* name, int n, const Timing& t, double r, const std::string& exact) {
    std::printf("%-46s %9d %10.3f %14.0f %12.3f %10s\n", name, n, t.wall, r, 1e6 * t.cpu / n,
                exact.c_str());
  };
  auto pct = [&](int hits) {
    char buf[32];
    std::snprintf(buf, sizeof(buf), "%.1f%%", 100.0 * hits / std::max(1, a.bf_queries));
    return std::string(buf);
  };
  row("ours QuantizeAll, 1 thread (32k-row calls)", a.queries, ours.one_thread, r_1t,
      pct(ours_exact));
  char name_2t[64];
  std::snprintf(name_2t, sizeof(name_2t), "ours QuantizeAll, %d threads (one call)", hw);
  row(name_2t, a.queries, ours.all_threads, r_2t, pct(ours_exact));
  row("ours Quantize() per row, 1 thread", a.queries, ours.per_row, r_single, pct(ours_exact));
  row("cv::BFMatcher NORM_L2 float, flat, 2 thr", a.bf_queries, base.bf, r_bf, "100.0%");
  row("cv::FlannBasedMatcher KD-tree defaults, flat", a.flann_queries, base.flann, r_flann,
      pct(flann_exact));
  std::printf(
      "(flat vocabulary = the tree's %u leaf centroids as float; FLANN index built in "
      "%.1f s, not counted; exact NN measured on the first %d queries)\n",
      base.vocabulary_rows, base.flann_build_s, a.bf_queries);

  std::printf("\nratios of throughput (wall):\n");
  std::printf("  ours %d threads / ours 1 thread          %8.2fx\n", hw, r_2t / r_1t);
  std::printf("  ours interleaved / Quantize() per row   %8.2fx\n", r_1t / r_single);
  std::printf("  ours %d threads / BFMatcher               %8.0fx\n", hw, r_2t / r_bf);
  std::printf("  ours %d threads / FlannBasedMatcher       %8.1fx\n", hw, r_2t / r_flann);
  std::printf("  ours 1 thread / FlannBasedMatcher         %8.1fx\n", r_1t / r_flann);
  std::printf("ours %d threads: %.2f M desc/s (target >= 3 M/s on 2 cores); %.3f ms per 1000\n", hw,
              r_2t / 1e6, 1e3 * 1000 / r_2t);
}

}  // namespace

int Main(int argc, char** argv) {
  Args a;
  if (const std::optional<int> exit_code = ParseArgs(argc, argv, &a)) return *exit_code;
  const int hw = static_cast<int>(std::thread::hardware_concurrency());
  cv::setNumThreads(2);
  std::printf(
      "bench_quantize: K=%d L=%d, %d training and %d query descriptors, reps=%d "
      "(median), hardware_concurrency=%d\n",
      a.k, a.l, a.train, a.queries, a.reps, hw);
  const cv::Mat all =
      odu::testing::RandomDescriptors(a.train + a.queries, std::max(1, a.train / 50), 1);
  const cv::Mat train = all.rowRange(0, a.train);
  const cv::Mat queries = all.rowRange(a.train, a.train + a.queries);
  std::printf(
      "data: RandomDescriptors(%d rows, %d centres, seed 1, spread 12); first %d rows "
      "train the tree, the rest are queries from the same centres\n",
      a.train + a.queries, std::max(1, a.train / 50), a.train);

  const std::unique_ptr<odu::core::VocabularyTree> tree = BuildTree(a, train);
  if (tree == nullptr) return 1;
  const std::optional<Ours> ours = TimeOurs(*tree, queries, a);
  if (!ours) return 1;
  const Baselines baselines = TimeBaselines(*tree, queries, a);
  Report(a, hw, *ours, baselines);
  return 0;
}

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_quantize", [&] { return Main(argc, argv); });
}
