#include "odu/core/vocabulary_tree.h"

#include <algorithm>
#include <exception>
#include <new>
#include <opencv2/core/check.hpp>
#include <span>
#include <thread>
#include <utility>

#include "absl/base/thread_annotations.h"
#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "byte_io.h"
#include "l2_distance.h"
#include "odu/core/mutex.h"
#include "odu/core/thread_pool.h"
#include "tree_kmeans.h"

namespace odu::core {
namespace {

using internal::Accumulator;
using internal::ByteReader;
using internal::ByteWriter;
using internal::DescriptorView;
using internal::kDim;
using internal::kMaxBranching;
using internal::L2Kernels;
using internal::NodeSplitter;
using internal::Scratch;
using internal::Split;

constexpr std::string_view kMagic = "ODUVTREE";
constexpr uint32_t kFormatVersion = 1;
constexpr uint32_t kNoWord = UINT32_MAX;
constexpr int kMaxLevels = 10;

// A node is split with all threads working on its points when it is at least this large and
// a big share of its level; other nodes are split one per thread, which needs no
// synchronisation inside k-means.
constexpr uint32_t kInnerParallelMinPoints = 32768;
// QuantizeAll splits batches of at least this many rows across threads; per-image batches
// (a few thousand rows) stay on the caller's thread, where thread start-up would dominate.
constexpr int kParallelQuantizeRows = 65536;
// Descriptors descended together: while one computes distances, the centroids the others
// need next are on their way from memory (the deep levels of a 1M-word tree miss the cache).
constexpr int kInterleave = 8;

// Largest node count a tree with branching k and `levels` levels can have, saturated at 2^32.
uint64_t MaxNodes(uint64_t k, int levels) {
  uint64_t total = 1, level = 1;
  for (int d = 0; d < levels; ++d) {
    level = std::min<uint64_t>(level * k, uint64_t{1} << 32);
    total = std::min<uint64_t>(total + level, uint64_t{1} << 32);
  }
  return total;
}

// Serializes progress reports and keeps them monotone; throttled to about 1000 calls a build.
class ProgressReporter {
 public:
  ProgressReporter(const VocabularyTree::ProgressCallback* callback, uint64_t total)
      : callback_(callback), total_(total), step_(std::max<uint64_t>(1, total / 1000)) {}
  void Add(uint64_t units) {
    if (callback_ == nullptr || !*callback_) return;
    MutexLock lock(&mu_);
    done_ += units;
    if (done_ == total_ || done_ - last_reported_ >= step_) {
      last_reported_ = done_;
      (*callback_)(done_, total_);
    }
  }

 private:
  const VocabularyTree::ProgressCallback* callback_;
  const uint64_t total_;
  const uint64_t step_;
  Mutex mu_;
  uint64_t done_ ABSL_GUARDED_BY(mu_) = 0;
  uint64_t last_reported_ ABSL_GUARDED_BY(mu_) = 0;
};

class VocabularyTreeImpl final : public VocabularyTree {
 public:
  // Takes a breadth-first node table (already validated) and derives the rest.
  VocabularyTreeImpl(int branching, int levels, uint64_t feature_options_hash,
                     std::vector<uint32_t> child_begin, std::vector<uint16_t> child_count,
                     std::vector<uint8_t> centroids)
      : branching_(branching),
        levels_(levels),
        feature_options_hash_(feature_options_hash),
        kernels_(&internal::BestL2Kernels()),
        child_begin_(std::move(child_begin)),
        child_count_(std::move(child_count)),
        centroids_(std::move(centroids)) {
    const uint32_t num_nodes = static_cast<uint32_t>(child_count_.size());
    norms_.resize(num_nodes);
    for (uint32_t v = 0; v < num_nodes; ++v) {
      norms_[v] = internal::SquaredNorm(centroids_.data() + static_cast<size_t>(v) * kDim);
    }
    parent_.assign(num_nodes, 0);
    depth_.assign(num_nodes, 0);
    word_.assign(num_nodes, kNoWord);
    for (uint32_t v = 0; v < num_nodes; ++v) {
      if (child_count_[v] == 0) {
        child_begin_[v] = 0;
        word_[v] = static_cast<uint32_t>(leaf_node_.size());
        leaf_node_.push_back(v);
        continue;
      }
      for (uint32_t c = child_begin_[v]; c < child_begin_[v] + child_count_[v]; ++c) {
        parent_[c] = v;
        depth_[c] = static_cast<uint8_t>(depth_[v] + 1);
      }
    }
  }

  std::string Serialize() const override {
    ByteWriter w;
    w.Bytes(kMagic.data(), kMagic.size());
    w.U32(kFormatVersion);
    w.U32(static_cast<uint32_t>(branching_));
    w.U32(static_cast<uint32_t>(levels_));
    w.U64(feature_options_hash_);
    w.U32(NumNodes());
    w.U32(NumWords());
    for (uint32_t v = 0; v < NumNodes(); ++v) {
      w.U32(child_begin_[v]);
      w.U32(child_count_[v]);
    }
    w.Bytes(centroids_.data(), centroids_.size());
    return w.FinishWithChecksum();
  }

  uint32_t Quantize(const uint8_t* descriptor) const override {
    uint32_t v = 0;
    while (child_count_[v] != 0) {
      const uint32_t begin = child_begin_[v];
      v = begin + static_cast<uint32_t>(kernels_->nearest(
                      descriptor, centroids_.data() + static_cast<size_t>(begin) * kDim,
                      norms_.data() + begin, child_count_[v], nullptr));
    }
    return word_[v];
  }

  std::vector<uint32_t> QuantizeAll(const cv::Mat& descriptors) const override {
    if (descriptors.empty() || descriptors.dims != 2 || descriptors.type() != CV_8UC1 ||
        descriptors.cols != kDim) {
      return {};
    }
    const int rows = descriptors.rows;
    std::vector<uint32_t> words(rows);
    const DescriptorView x{descriptors.data, descriptors.step[0]};
    int num_threads = 1;
    if (rows >= kParallelQuantizeRows) {
      num_threads = std::clamp(static_cast<int>(std::thread::hardware_concurrency()), 1,
                               rows / (kParallelQuantizeRows / 2));
    }
    ParallelFor(static_cast<size_t>(num_threads), num_threads, [&](size_t t, int) {
      const int begin = static_cast<int>(static_cast<int64_t>(rows) * t / num_threads);
      const int end = static_cast<int>(static_cast<int64_t>(rows) * (t + 1) / num_threads);
      QuantizeRange(x, begin, end, words.data());
    });
    return words;
  }

  uint32_t AncestorAt(uint32_t word, int depth) const override {
    if (word >= NumWords() || depth <= 0) return 0;
    uint32_t v = leaf_node_[word];
    while (depth_[v] > depth) v = parent_[v];
    return v;
  }

  uint32_t NumWords() const override { return static_cast<uint32_t>(leaf_node_.size()); }
  uint32_t NumNodes() const override { return static_cast<uint32_t>(child_count_.size()); }
  int branching() const override { return branching_; }
  int levels() const override { return levels_; }
  uint64_t feature_options_hash() const override { return feature_options_hash_; }
  size_t MemoryBytes() const override {
    return sizeof(*this) + child_begin_.capacity() * sizeof(uint32_t) +
           child_count_.capacity() * sizeof(uint16_t) + parent_.capacity() * sizeof(uint32_t) +
           depth_.capacity() + word_.capacity() * sizeof(uint32_t) +
           leaf_node_.capacity() * sizeof(uint32_t) + centroids_.capacity() +
           norms_.capacity() * sizeof(uint32_t);
  }

 private:
  void Prefetch(const void* p) const { __builtin_prefetch(p, 0, 3); }

  // Descends kInterleave descriptors level by level. After choosing a child it prefetches that
  // child's children (table entries and centroids), which are needed one round later.
  void QuantizeRange(const DescriptorView& x, int begin, int end, uint32_t* words) const {
    for (int base = begin; base < end; base += kInterleave) {
      const int m = std::min(kInterleave, end - base);
      uint32_t node[kInterleave] = {};
      for (;;) {
        bool active = false;
        for (int j = 0; j < m; ++j) {
          uint32_t v = node[j];
          const uint32_t count = child_count_[v];
          if (count == 0) continue;
          active = true;
          const uint32_t first = child_begin_[v];
          v = first + static_cast<uint32_t>(kernels_->nearest(
                          x.Row(static_cast<uint32_t>(base + j)),
                          centroids_.data() + static_cast<size_t>(first) * kDim,
                          norms_.data() + first, static_cast<int>(count), nullptr));
          node[j] = v;
          const uint32_t grand_count = child_count_[v];
          if (grand_count != 0) {
            const uint32_t grand = child_begin_[v];
            Prefetch(&child_count_[grand]);
            Prefetch(&child_begin_[grand]);
            Prefetch(&norms_[grand]);
            const uint8_t* c = centroids_.data() + static_cast<size_t>(grand) * kDim;
            for (uint32_t off = 0; off < grand_count * kDim; off += 64) Prefetch(c + off);
          }
        }
        if (!active) break;
      }
      for (int j = 0; j < m; ++j) words[base + j] = word_[node[j]];
    }
  }

  const int branching_;
  const int levels_;
  const uint64_t feature_options_hash_;
  const L2Kernels* kernels_;
  // Node table, breadth-first: node 0 is the root and the children of a node are the
  // contiguous ids [child_begin_, child_begin_ + child_count_).
  std::vector<uint32_t> child_begin_;  // 0 for leaves
  std::vector<uint16_t> child_count_;  // 0 for leaves, else 1..K
  std::vector<uint32_t> parent_;       // root: 0
  std::vector<uint8_t> depth_;         // root: 0
  std::vector<uint32_t> word_;         // kNoWord for interior nodes
  std::vector<uint32_t> leaf_node_;    // word -> node id
  // [num_nodes][128]: the cluster centre of each node; the root's is the mean of all
  // training descriptors (never used for quantization).
  std::vector<uint8_t> centroids_;
  std::vector<uint32_t> norms_;  // |centroid|^2 per node, derived (not serialized)
};

absl::Status ValidateDescriptors(const cv::Mat& descriptors) {
  if (descriptors.empty()) {
    return absl::InvalidArgumentError(
        "VocabularyTree::Build: descriptors are empty (0 rows); need N >= 1 rows of 128 bytes");
  }
  if (descriptors.dims != 2 || descriptors.type() != CV_8UC1 || descriptors.cols != kDim) {
    return absl::InvalidArgumentError(absl::StrCat("VocabularyTree::Build: descriptors are ",
                                                   descriptors.rows, " x ", descriptors.cols, " ",
                                                   cv::typeToString(descriptors.type()), " (dims ",
                                                   descriptors.dims, "); need N x 128 CV_8UC1"));
  }
  return absl::OkStatus();
}

struct PendingNode {
  uint32_t id;
  uint32_t begin;  // range in the index array
  uint32_t end;
};

absl::StatusOr<std::unique_ptr<VocabularyTree>> BuildTree(
    const cv::Mat& descriptors, const VocabularyTree::Options& options,
    uint64_t feature_options_hash, const VocabularyTree::ProgressCallback& progress,
    const std::atomic<bool>* cancel) {
  const uint32_t n = static_cast<uint32_t>(descriptors.rows);
  const int levels = options.levels;
  const DescriptorView x{descriptors.data, descriptors.step[0]};
  int num_threads = options.num_threads;
  if (num_threads == 0) num_threads = static_cast<int>(std::thread::hardware_concurrency());
  num_threads = std::clamp(num_threads, 1, 256);

  // The calling thread is worker 0 of every parallel loop below.
  absl::StatusOr<std::unique_ptr<ThreadPool>> pool = ThreadPool::Create(num_threads - 1);
  if (!pool.ok()) return pool.status();
  const NodeSplitter splitter(x, options, internal::BestL2Kernels(), cancel);
  ProgressReporter reporter(&progress, static_cast<uint64_t>(n) * levels);
  std::vector<Accumulator> accs(num_threads);
  std::vector<Scratch> scratch(num_threads);

  std::vector<uint32_t> child_begin = {0};
  std::vector<uint16_t> child_count = {0};
  std::vector<uint8_t> centroids(kDim);
  {
    uint64_t sum[kDim] = {};
    for (uint32_t i = 0; i < n; ++i) {
      const uint8_t* p = x.Row(i);
      for (int j = 0; j < kDim; ++j) sum[j] += p[j];
    }
    for (int j = 0; j < kDim; ++j) centroids[j] = static_cast<uint8_t>((sum[j] + n / 2) / n);
  }

  // Level by level, so that ids come out breadth-first by construction: the children of the
  // nodes of one level are appended in the order of their parents.
  std::vector<uint32_t> index(n);
  for (uint32_t i = 0; i < n; ++i) index[i] = i;
  std::vector<PendingNode> level = {{0, 0, n}};
  for (int depth = 0; depth < levels && !level.empty(); ++depth) {
    std::vector<Split> splits(level.size());
    const uint64_t leaf_units = static_cast<uint64_t>(levels - depth);
    auto report = [&](size_t i) {
      const uint64_t size = level[i].end - level[i].begin;
      reporter.Add(splits[i].num_children > 0 ? size : size * leaf_units);
    };
    std::vector<uint32_t> small;
    for (size_t i = 0; i < level.size(); ++i) {
      const uint32_t size = level[i].end - level[i].begin;
      if (num_threads > 1 && size >= kInnerParallelMinPoints &&
          static_cast<uint64_t>(size) * 2 * num_threads >= n) {
        if (!splitter.SplitNode(index.data() + level[i].begin, size, level[i].id, pool->get(), accs,
                                scratch[0], &splits[i])) {
          return absl::CancelledError("VocabularyTree::Build cancelled");
        }
        report(i);
      } else {
        small.push_back(static_cast<uint32_t>(i));
      }
    }
    // Largest first, so that no thread is left with a big node at the end of the level.
    std::stable_sort(small.begin(), small.end(), [&](uint32_t a, uint32_t b) {
      return level[a].end - level[a].begin > level[b].end - level[b].begin;
    });
    std::atomic<bool> any_cancelled{false};
    (*pool)->ParallelFor(small.size(), [&](size_t t, int worker) {
      if (any_cancelled.load(std::memory_order_relaxed)) return;
      const PendingNode& p = level[small[t]];
      if (!splitter.SplitNode(index.data() + p.begin, p.end - p.begin, p.id, nullptr,
                              std::span<Accumulator>(&accs[worker], 1), scratch[worker],
                              &splits[small[t]])) {
        any_cancelled.store(true, std::memory_order_relaxed);
        return;
      }
      report(small[t]);
    });
    if (any_cancelled.load() || splitter.Cancelled())
      return absl::CancelledError("VocabularyTree::Build cancelled");

    std::vector<PendingNode> next;
    for (size_t i = 0; i < level.size(); ++i) {
      const Split& split = splits[i];
      if (split.num_children == 0) continue;
      const uint32_t first = static_cast<uint32_t>(child_count.size());
      child_begin[level[i].id] = first;
      child_count[level[i].id] = static_cast<uint16_t>(split.num_children);
      centroids.insert(centroids.end(), split.centroids.begin(), split.centroids.end());
      uint32_t begin = level[i].begin;
      for (int c = 0; c < split.num_children; ++c) {
        child_begin.push_back(0);
        child_count.push_back(0);
        next.push_back({first + c, begin, begin + split.sizes[c]});
        begin += split.sizes[c];
      }
    }
    level = std::move(next);
  }
  return std::unique_ptr<VocabularyTree>(
      new VocabularyTreeImpl(options.branching, levels, feature_options_hash,
                             std::move(child_begin), std::move(child_count), std::move(centroids)));
}

}  // namespace

absl::StatusOr<std::unique_ptr<VocabularyTree>> VocabularyTree::Build(
    const cv::Mat& descriptors, const Options& options, uint64_t feature_options_hash,
    const ProgressCallback& progress, const std::atomic<bool>* cancel) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  if (absl::Status s = ValidateDescriptors(descriptors); !s.ok()) return s;
  if (cancel != nullptr && cancel->load()) {
    return absl::CancelledError("VocabularyTree::Build cancelled");
  }
  try {
    return BuildTree(descriptors, options, feature_options_hash, progress, cancel);
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError(absl::StrCat("VocabularyTree::Build: out of memory for ",
                                                     descriptors.rows, " descriptors"));
  }
}

absl::StatusOr<std::unique_ptr<VocabularyTree>> VocabularyTree::Deserialize(
    std::string_view bytes) {
  constexpr std::string_view kWhat = "vocabulary tree";
  if (bytes.size() < kMagic.size() || bytes.substr(0, kMagic.size()) != kMagic) {
    return absl::DataLossError(absl::StrCat("not a vocabulary tree: ", bytes.size(),
                                            " bytes that do not start with \"ODUVTREE\""));
  }
  if (absl::Status s = internal::VerifyChecksum(&bytes, kWhat); !s.ok()) return s;
  ByteReader r(bytes);
  r.View(kMagic.size());
  const uint32_t version = r.U32();
  const uint32_t k = r.U32();
  const uint32_t levels = r.U32();
  const uint64_t feature_hash = r.U64();
  const uint32_t num_nodes = r.U32();
  const uint32_t num_words = r.U32();
  if (!r.ok()) {
    return absl::DataLossError(
        absl::StrCat("vocabulary tree: header truncated (", bytes.size(), " bytes)"));
  }
  if (version != kFormatVersion) {
    return absl::DataLossError(absl::StrCat("vocabulary tree: format version ", version,
                                            " is not supported (this build reads ", kFormatVersion,
                                            ")"));
  }
  if (k < 2 || k > static_cast<uint32_t>(kMaxBranching)) {
    return absl::DataLossError(
        absl::StrCat("vocabulary tree: branching K = ", k, " is outside 2..256"));
  }
  if (levels < 1 || levels > static_cast<uint32_t>(kMaxLevels)) {
    return absl::DataLossError(
        absl::StrCat("vocabulary tree: levels L = ", levels, " is outside 1..10"));
  }
  const uint64_t max_nodes = MaxNodes(k, static_cast<int>(levels));
  if (num_nodes < 1 || num_nodes > max_nodes) {
    return absl::DataLossError(absl::StrCat("vocabulary tree: ", num_nodes,
                                            " nodes, must be in 1..", max_nodes, " for K = ", k,
                                            ", L = ", levels));
  }
  // Checked before allocating, so that a bogus count cannot ask for gigabytes.
  const uint64_t expected = static_cast<uint64_t>(num_nodes) * (8 + kDim);
  if (r.remaining() != expected) {
    return absl::DataLossError(absl::StrCat("vocabulary tree: ", r.remaining(),
                                            " bytes of node data for ", num_nodes,
                                            " nodes, expected ", expected));
  }
  std::vector<uint32_t> child_begin(num_nodes);
  std::vector<uint16_t> child_count(num_nodes);
  std::vector<uint8_t> depth(num_nodes, 0);
  // Breadth-first layout: the children of successive nodes are successive id ranges that
  // start right after the root; this also rules out cycles and nodes with two parents.
  uint64_t next = 1;
  uint32_t leaves = 0;
  for (uint32_t v = 0; v < num_nodes; ++v) {
    const uint32_t begin = r.U32();
    const uint32_t count = r.U32();
    if (v >= next) {
      return absl::DataLossError(
          absl::StrCat("vocabulary tree: node ", v, " is not the child of any node"));
    }
    if (count == 0) {
      if (begin != 0) {
        return absl::DataLossError(absl::StrCat("vocabulary tree: leaf node ", v,
                                                " has child offset ", begin, ", expected 0"));
      }
      ++leaves;
      continue;
    }
    if (count > k) {
      return absl::DataLossError(absl::StrCat("vocabulary tree: node ", v, " has ", count,
                                              " children, more than K = ", k));
    }
    if (depth[v] >= levels) {
      return absl::DataLossError(absl::StrCat("vocabulary tree: node ", v, " at depth ", depth[v],
                                              " has children, but L = ", levels));
    }
    if (begin != next) {
      return absl::DataLossError(absl::StrCat("vocabulary tree: children of node ", v, " start at ",
                                              begin, ", expected ", next,
                                              " (breadth-first order)"));
    }
    if (next + count > num_nodes) {
      return absl::DataLossError(absl::StrCat("vocabulary tree: children ", begin, "..",
                                              next + count - 1, " of node ", v,
                                              " are out of range (", num_nodes, " nodes)"));
    }
    for (uint32_t c = begin; c < begin + count; ++c) depth[c] = static_cast<uint8_t>(depth[v] + 1);
    child_begin[v] = begin;
    child_count[v] = static_cast<uint16_t>(count);
    next += count;
  }
  if (next != num_nodes) {
    return absl::DataLossError(absl::StrCat("vocabulary tree: ", num_nodes - next,
                                            " nodes are not the child of any node"));
  }
  if (leaves != num_words) {
    return absl::DataLossError(absl::StrCat("vocabulary tree: header says ", num_words,
                                            " words but the node table has ", leaves, " leaves"));
  }
  std::vector<uint8_t> centroids(static_cast<size_t>(num_nodes) * kDim);
  if (!r.Bytes(centroids.data(), centroids.size()) || !r.ok()) {
    return absl::DataLossError("vocabulary tree: centroids truncated");
  }
  return std::unique_ptr<VocabularyTree>(
      new VocabularyTreeImpl(static_cast<int>(k), static_cast<int>(levels), feature_hash,
                             std::move(child_begin), std::move(child_count), std::move(centroids)));
}

}  // namespace odu::core
