#include "odu/core/vocabulary_tree.h"

#include <algorithm>
#include <cstring>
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

namespace odu::core {
namespace {

using internal::ByteReader;
using internal::ByteWriter;
using internal::L2Kernels;

constexpr int kDim = 128;
constexpr std::string_view kMagic = "ODUVTREE";
constexpr uint32_t kFormatVersion = 1;
constexpr uint32_t kNoWord = UINT32_MAX;
constexpr int kMaxBranching = 256;
constexpr int kMaxLevels = 10;

// Points per parallel task inside one node. Any value gives the same tree: only integer sums
// and per-point results cross task boundaries.
constexpr uint32_t kChunk = 4096;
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

// SplitMix64 (Steele, Lea & Flood 2014): tiny, fully specified, so identical on every platform,
// unlike the std:: distributions.
uint64_t Mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

class SplitMix64 {
 public:
  explicit SplitMix64(uint64_t state) : state_(state) {}
  uint64_t Next() { return Mix64(state_ += 0x9e3779b97f4a7c15ULL); }

 private:
  uint64_t state_;
};

// Each node draws from its own stream, keyed by its breadth-first id, so the order in which
// threads split nodes cannot change the draws. Mixing twice keeps streams of neighbouring ids
// from being shifted copies of each other.
uint64_t NodeSeed(uint64_t seed, uint32_t node_id) {
  return Mix64(Mix64(seed + 0x9e3779b97f4a7c15ULL) ^ node_id);
}

// Largest node count a tree with branching k and `levels` levels can have, saturated at 2^32.
uint64_t MaxNodes(uint64_t k, int levels) {
  uint64_t total = 1, level = 1;
  for (int d = 0; d < levels; ++d) {
    level = std::min<uint64_t>(level * k, uint64_t{1} << 32);
    total = std::min<uint64_t>(total + level, uint64_t{1} << 32);
  }
  return total;
}

struct DescriptorView {
  const uint8_t* data;
  size_t step;
  const uint8_t* Row(uint32_t i) const { return data + static_cast<size_t>(i) * step; }
};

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

// Per-worker k-means accumulators: changes to the per-centre sums and counts found by one
// assignment pass.
struct Accumulator {
  std::vector<int64_t> sums;    // [k][128]
  std::vector<int64_t> counts;  // [k]
  bool changed = false;
};

// Per-node buffers, reused across the nodes one worker splits.
struct Scratch {
  std::vector<uint8_t> rows;    // [n][128] copy of the node's descriptors
  std::vector<uint8_t> labels;  // K <= 256, so a label fits a byte
  std::vector<uint32_t> dist;   // squared distance of each point to its centre
  std::vector<uint64_t> chunk_sums;
  std::vector<uint32_t> tmp_index;
};

// How one node splits: its index range is partitioned into children of `sizes[c]` points,
// in child order.
struct Split {
  int num_children = 0;  // 0: the node stays a leaf
  std::vector<uint8_t> centroids;
  std::vector<uint32_t> sizes;
};

// Hierarchical k-means on the points index[0..n) of one node (Nister & Stewenius 2006,
// sec. 3): k-means++ seeding (Arthur & Vassilvitskii 2007) with integer D^2 weights
// (r = rng() % total, the first point whose cumulative weight exceeds r), then Lloyd
// iterations with rounded integer means until no label changes or max_iterations.
class NodeSplitter {
 public:
  NodeSplitter(const DescriptorView& x, const VocabularyTree::Options& options,
               const L2Kernels& kernels, const std::atomic<bool>* cancel)
      : x_(x), options_(options), kernels_(kernels), cancel_(cancel) {}

  bool Cancelled() const { return cancel_ != nullptr && cancel_->load(std::memory_order_relaxed); }

  // `pool` == nullptr: runs on the calling thread with accs[0]. Otherwise accs has one entry
  // per pool worker. `index` holds the node's rows of the input (identity for the root) and is
  // partitioned by child on success. Returns false when cancelled.
  bool SplitNode(uint32_t* index, uint32_t n, uint32_t node_id, ThreadPool* pool,
                 std::span<Accumulator> accs, Scratch& s, Split* out) const {
    out->num_children = 0;
    const int k_max = options_.branching;
    if (n < static_cast<uint32_t>(k_max)) return true;
    NodeRun run(n, k_max, pool, accs, s, x_);
    if (node_id != 0) GatherRows(index, run);
    s.labels.resize(n);
    s.dist.resize(n);
    s.chunk_sums.assign(run.num_chunks, 0);
    if (!Seed(node_id, run)) return false;
    if (run.num_centres < 2) return true;  // all descriptors identical

    Assign(/*full=*/true, run);
    for (int iteration = 0; iteration < options_.max_iterations; ++iteration) {
      if (Cancelled()) return false;
      const bool reseeded = UpdateCentres(run);
      if (run.num_centres < 2) return true;
      // After a reseed or drop the labels no longer index the centres: count from scratch.
      const bool changed = Assign(/*full=*/reseeded, run);
      if (!changed && !reseeded) break;
    }
    Partition(index, run, out);
    return true;
  }

 private:
  // The state of one node's k-means, on SplitNode's stack and handed to each step below. Its
  // buffers are allocated once per node; the Lloyd iterations reuse them.
  struct NodeRun {
    NodeRun(uint32_t n, int k_max, ThreadPool* pool, std::span<Accumulator> accs, Scratch& s,
            const DescriptorView& pts)
        : n(n),
          num_chunks((n + kChunk - 1) / kChunk),
          pool(pool),
          accs(accs),
          s(s),
          pts(pts),
          centres(static_cast<size_t>(k_max) * kDim) {}

    const uint32_t n;
    const uint32_t num_chunks;
    ThreadPool* const pool;  // nullptr: on the calling thread
    const std::span<Accumulator> accs;
    Scratch& s;
    DescriptorView pts;            // the node's rows: the input's at the root, else s.rows
    std::vector<uint8_t> centres;  // [k_max][128]; the first num_centres are in use
    int num_centres = 0;
    // Per-centre sums and counts of the current labels. A full pass rebuilds them; later passes
    // only move the points whose label changed, which after the first few iterations are few
    // (adding 128 bytes per point was as costly as the distances themselves).
    std::vector<uint64_t> sums;
    std::vector<uint32_t> counts;
    uint32_t norms[kMaxBranching];  // |centre|^2, set by each assignment pass
  };

  // Runs f(begin, end, worker) on the kChunk-point chunks of the node, on the pool when it has
  // one.
  void ForChunks(const NodeRun& run,
                 const std::function<void(uint32_t begin, uint32_t end, int worker)>& f) const {
    auto task = [&](uint32_t c, int worker) {
      f(c * kChunk, std::min(run.n, (c + 1) * kChunk), worker);
    };
    if (run.pool == nullptr) {
      for (uint32_t c = 0; c < run.num_chunks; ++c) task(c, 0);
    } else {
      run.pool->ParallelFor(run.num_chunks,
                            [&](size_t c, int worker) { task(static_cast<uint32_t>(c), worker); });
    }
  }

  // Below the root a node's rows are scattered over the whole input, and reading them
  // through the index in every Lloyd iteration cost 4-5x more per point than a sequential
  // pass (TLB and cache misses; measured at 1M descriptors). One copy per node, i.e. one pass
  // over the data per level, makes all later passes sequential.
  void GatherRows(const uint32_t* index, NodeRun& run) const {
    Scratch& s = run.s;
    s.rows.resize(static_cast<size_t>(run.n) * kDim);
    ForChunks(run, [&](uint32_t begin, uint32_t end, int) {
      for (uint32_t i = begin; i < end; ++i) {
        std::memcpy(s.rows.data() + static_cast<size_t>(i) * kDim, x_.Row(index[i]), kDim);
      }
    });
    run.pts = DescriptorView{s.rows.data(), static_cast<size_t>(kDim)};
  }

  // k-means++ seeding: sets run.num_centres centres, up to the branching factor (fewer when
  // every point already equals a centre), and s.dist to each point's squared distance to its
  // nearest one. Returns false when cancelled.
  bool Seed(uint32_t node_id, NodeRun& run) const {
    Scratch& s = run.s;
    const DescriptorView& pts = run.pts;
    std::vector<uint8_t>& centres = run.centres;
    const uint32_t n = run.n;
    const int k_max = options_.branching;
    SplitMix64 rng(NodeSeed(options_.seed, node_id));
    const uint32_t first = static_cast<uint32_t>(rng.Next() % n);
    std::memcpy(centres.data(), pts.Row(first), kDim);
    ForChunks(run, [&](uint32_t begin, uint32_t end, int) {
      uint64_t sum = 0;
      for (uint32_t i = begin; i < end; ++i) {
        s.dist[i] = kernels_.l2sq(pts.Row(i), centres.data());
        sum += s.dist[i];
      }
      s.chunk_sums[begin / kChunk] = sum;
    });
    int num_centres = 1;
    for (; num_centres < k_max; ++num_centres) {
      if (Cancelled()) return false;
      uint64_t total = 0;
      for (uint64_t c : s.chunk_sums) total += c;
      if (total == 0) break;  // every point equals a centre already
      const uint64_t r = rng.Next() % total;
      // First point whose cumulative weight exceeds r; it has a nonzero weight.
      uint64_t acc = 0;
      uint32_t c = 0;
      while (acc + s.chunk_sums[c] <= r) acc += s.chunk_sums[c++];
      uint32_t pick = c * kChunk;
      while (acc + s.dist[pick] <= r) acc += s.dist[pick++];
      uint8_t* centre = centres.data() + static_cast<size_t>(num_centres) * kDim;
      std::memcpy(centre, pts.Row(pick), kDim);
      ForChunks(run, [&](uint32_t begin, uint32_t end, int) {
        uint64_t sum = 0;
        for (uint32_t i = begin; i < end; ++i) {
          s.dist[i] = std::min(s.dist[i], kernels_.l2sq(pts.Row(i), centre));
          sum += s.dist[i];
        }
        s.chunk_sums[begin / kChunk] = sum;
      });
    }
    run.num_centres = num_centres;
    return true;
  }

  // One assignment pass: every point to its nearest centre (lowest index on ties), with
  // run.sums and run.counts updated to the new labels (rebuilt when `full`). Returns whether any
  // label changed.
  bool Assign(bool full, NodeRun& run) const {
    Scratch& s = run.s;
    const DescriptorView& pts = run.pts;
    const std::vector<uint8_t>& centres = run.centres;
    const int num_centres = run.num_centres;
    uint32_t(&norms)[kMaxBranching] = run.norms;
    std::vector<uint64_t>& sums = run.sums;
    std::vector<uint32_t>& counts = run.counts;
    const size_t sums_size = static_cast<size_t>(num_centres) * kDim;
    for (int k = 0; k < num_centres; ++k) {
      norms[k] = internal::SquaredNorm(centres.data() + static_cast<size_t>(k) * kDim);
    }
    for (Accumulator& a : run.accs) {
      a.sums.assign(sums_size, 0);
      a.counts.assign(num_centres, 0);
      a.changed = full;
    }
    ForChunks(run, [&](uint32_t begin, uint32_t end, int worker) {
      Accumulator& a = run.accs[worker];
      for (uint32_t i = begin; i < end; ++i) {
        const uint8_t* p = pts.Row(i);
        uint32_t d;
        const int k = kernels_.nearest(p, centres.data(), norms, num_centres, &d);
        s.dist[i] = d;
        const int old = s.labels[i];
        if (!full) {
          if (old == k) continue;
          a.changed = true;
          --a.counts[old];
          int64_t* sum = a.sums.data() + static_cast<size_t>(old) * kDim;
          for (int j = 0; j < kDim; ++j) sum[j] -= p[j];
        }
        s.labels[i] = static_cast<uint8_t>(k);
        ++a.counts[k];
        int64_t* sum = a.sums.data() + static_cast<size_t>(k) * kDim;
        for (int j = 0; j < kDim; ++j) sum[j] += p[j];
      }
    });
    if (full) {
      sums.assign(sums_size, 0);
      counts.assign(num_centres, 0);
    }
    // Exact integers (the wrap-around of the unsigned adds cancels out), so neither the
    // merge order nor the split into chunks can change the result.
    bool changed = false;
    for (const Accumulator& a : run.accs) {
      for (size_t j = 0; j < sums_size; ++j) sums[j] += static_cast<uint64_t>(a.sums[j]);
      for (int k = 0; k < num_centres; ++k) {
        counts[k] = static_cast<uint32_t>(counts[k] + a.counts[k]);
      }
      changed = changed || a.changed;
    }
    return changed;
  }

  // The centre update of one Lloyd iteration: each centre moves to the rounded mean of its
  // points. Updates run.num_centres; returns whether a cluster was reseeded or dropped.
  bool UpdateCentres(NodeRun& run) const {
    Scratch& s = run.s;
    const std::vector<uint64_t>& sums = run.sums;
    const std::vector<uint32_t>& counts = run.counts;
    bool reseeded = false;
    int kept = 0;
    for (int k = 0; k < run.num_centres; ++k) {
      uint8_t* centre = run.centres.data() + static_cast<size_t>(kept) * kDim;
      if (counts[k] > 0) {
        const uint64_t count = counts[k];
        for (int j = 0; j < kDim; ++j) {
          centre[j] =
              static_cast<uint8_t>((sums[static_cast<size_t>(k) * kDim + j] + count / 2) / count);
        }
        ++kept;
        continue;
      }
      // An empty cluster takes the point farthest from its centre (lowest index on ties);
      // when every point sits on a centre there is nothing to split off and it is dropped.
      reseeded = true;
      uint32_t far = 0;
      for (uint32_t i = 1; i < run.n; ++i) {
        if (s.dist[i] > s.dist[far]) far = i;
      }
      if (s.dist[far] == 0) continue;
      std::memcpy(centre, run.pts.Row(far), kDim);
      s.dist[far] = 0;
      ++kept;
    }
    run.num_centres = kept;
    return reseeded;
  }

  // Children: the non-empty clusters of the last assignment, so that every training
  // descriptor descends into the child it was trained in. Fills *out (a leaf for fewer than
  // two) and, when it splits, partitions index[0..n) by child.
  void Partition(uint32_t* index, const NodeRun& run, Split* out) const {
    Scratch& s = run.s;
    const std::vector<uint32_t>& counts = run.counts;
    const uint32_t n = run.n;
    uint8_t child_of[kMaxBranching];
    int num_children = 0;
    for (int k = 0; k < run.num_centres; ++k) {
      if (counts[k] > 0) child_of[k] = static_cast<uint8_t>(num_children++);
    }
    if (num_children < 2) return;
    out->num_children = num_children;
    out->centroids.resize(static_cast<size_t>(num_children) * kDim);
    out->sizes.resize(num_children);
    std::vector<uint32_t> offset(num_children + 1, 0);
    for (int k = 0; k < run.num_centres; ++k) {
      if (counts[k] == 0) continue;
      const int c = child_of[k];
      std::memcpy(out->centroids.data() + static_cast<size_t>(c) * kDim,
                  run.centres.data() + static_cast<size_t>(k) * kDim, kDim);
      out->sizes[c] = counts[k];
      offset[c + 1] = counts[k];
    }
    for (int c = 0; c < num_children; ++c) offset[c + 1] += offset[c];
    // Stable partition by label: children keep their points in ascending input order, so the
    // order (which seeding and reseeding depend on) is fixed and the next level's gather reads
    // ascending addresses.
    s.tmp_index.resize(n);
    for (uint32_t i = 0; i < n; ++i) s.tmp_index[offset[child_of[s.labels[i]]]++] = index[i];
    std::copy(s.tmp_index.begin(), s.tmp_index.begin() + n, index);
  }

  const DescriptorView x_;
  const VocabularyTree::Options& options_;
  const L2Kernels& kernels_;
  const std::atomic<bool>* cancel_;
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
