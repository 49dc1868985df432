// One node of the vocabulary tree's hierarchical k-means (VocabularyTree::Build): the node
// splitter and the per-worker buffers it works in. Internal to odu_core.
#pragma once

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <span>
#include <vector>

#include "l2_distance.h"
#include "odu/core/thread_pool.h"
#include "odu/core/vocabulary_tree.h"

namespace odu::core::internal {

inline constexpr int kDim = 128;
inline constexpr int kMaxBranching = 256;
// Points per parallel task inside one node. Any value gives the same tree: only integer sums
// and per-point results cross task boundaries.
inline constexpr uint32_t kChunk = 4096;

struct DescriptorView {
  const uint8_t* data;
  size_t step;
  const uint8_t* Row(uint32_t i) const { return data + static_cast<size_t>(i) * step; }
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
                 std::span<Accumulator> accs, Scratch& s, Split* out) const;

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
                 const std::function<void(uint32_t begin, uint32_t end, int worker)>& f) const;

  // Below the root a node's rows are scattered over the whole input, and reading them
  // through the index in every Lloyd iteration cost 4-5x more per point than a sequential
  // pass (TLB and cache misses; measured at 1M descriptors). One copy per node, i.e. one pass
  // over the data per level, makes all later passes sequential.
  void GatherRows(const uint32_t* index, NodeRun& run) const;

  // k-means++ seeding: sets run.num_centres centres, up to the branching factor (fewer when
  // every point already equals a centre), and s.dist to each point's squared distance to its
  // nearest one. Returns false when cancelled.
  bool Seed(uint32_t node_id, NodeRun& run) const;

  // One assignment pass: every point to its nearest centre (lowest index on ties), with
  // run.sums and run.counts updated to the new labels (rebuilt when `full`). Returns whether any
  // label changed.
  bool Assign(bool full, NodeRun& run) const;

  // The centre update of one Lloyd iteration: each centre moves to the rounded mean of its
  // points. Updates run.num_centres; returns whether a cluster was reseeded or dropped.
  bool UpdateCentres(NodeRun& run) const;

  // Children: the non-empty clusters of the last assignment, so that every training
  // descriptor descends into the child it was trained in. Fills *out (a leaf for fewer than
  // two) and, when it splits, partitions index[0..n) by child.
  void Partition(uint32_t* index, const NodeRun& run, Split* out) const;

  const DescriptorView x_;
  const VocabularyTree::Options& options_;
  const L2Kernels& kernels_;
  const std::atomic<bool>* cancel_;
};

}  // namespace odu::core::internal
