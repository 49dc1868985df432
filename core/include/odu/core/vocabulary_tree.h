// Vocabulary tree: hierarchical k-means over 128-D uint8 descriptors (Nister & Stewenius,
// CVPR 2006, sec. 3). Branching factor K, at most L levels below the root; a node with fewer
// than K descriptors (or all equal) is not split and becomes a leaf early; a node may also get
// fewer than K children when it holds fewer than K distinct descriptors.
//
// Numbering: node ids are breadth-first (the root is 0, then the root's children in centroid
// order, then the children of node 1, of node 2, ...), so the children of a node are a
// contiguous id range. The leaves are the visual words, numbered 0..NumWords()-1 in increasing
// node id; early (shallower) leaves therefore come before deeper ones.
//
// Determinism: k-means++ seeding and Lloyd iterations run in integer arithmetic (squared L2
// distances of uint8 vectors, integer centroid sums, centroids rounded to uint8) with a
// seeded SplitMix64 generator, so equal descriptors, options and seed give a bit-identical
// tree on any machine and for any thread count. Empty clusters take the point farthest from
// its centre (lowest index on ties) or are dropped when every point sits on a centre.
//
// Thread safety: a built tree is immutable; all const methods may run concurrently.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <opencv2/core.hpp>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"

namespace odu::core {

class VocabularyTree {
 public:
  struct Options {
    int branching = 10;       // K, 2..256
    int levels = 6;           // L, 1..10; K^L is the most words
    uint64_t seed = 42;       // k-means++ seeding
    int max_iterations = 20;  // Lloyd iterations per node (stops early when stable)
    int num_threads = 0;      // 0 = std::thread::hardware_concurrency()
    absl::Status Validate() const;
  };
  // done/total count descriptor-level work units (total = N * L; a descriptor in a leaf at
  // depth d < L is credited its remaining L - d units at once); called from the building
  // thread(s), serialized by the tree (never concurrently), done monotone and ending at total.
  // Must not throw.
  using ProgressCallback = std::function<void(uint64_t done, uint64_t total)>;

  virtual ~VocabularyTree() = default;

  // Builds a tree from descriptors (N x 128, CV_8UC1, N >= 1). `feature_options_hash` is
  // stored and checked when a model is used with features (FeatureOptions::Hash()).
  // CANCELLED when *cancel becomes true; INVALID_ARGUMENT for bad input or options.
  static absl::StatusOr<std::unique_ptr<VocabularyTree>> Build(
      const cv::Mat& descriptors, const Options& options, uint64_t feature_options_hash,
      const ProgressCallback& progress = nullptr, const std::atomic<bool>* cancel = nullptr);

  // Reads the format written by Serialize. DATA_LOSS on a wrong magic, version, checksum or
  // truncation, and on any inconsistent field (K, L, sizes, child ranges); never crashes.
  static absl::StatusOr<std::unique_ptr<VocabularyTree>> Deserialize(std::string_view bytes);

  // Little-endian: magic "ODUVTREE", uint32 format version (1), uint32 K, uint32 L, uint64
  // feature hash, uint32 num_nodes, uint32 num_words, node table (per node in id order: uint32
  // first child id, uint32 child count; both 0 for a leaf), uint8 centroids [num_nodes][128]
  // (the root's is the mean of the training descriptors), trailing uint64 FNV-1a checksum.
  virtual std::string Serialize() const = 0;

  // Word (leaf index) of one descriptor (128 bytes). Thread-safe, allocation-free.
  virtual uint32_t Quantize(const uint8_t* descriptor) const = 0;
  // Words of every row of `descriptors` (N x 128, CV_8UC1), in row order; empty when the
  // matrix is not of that shape. Batches of >= 65536 rows are split across
  // hardware_concurrency() threads, smaller ones run on the calling thread.
  virtual std::vector<uint32_t> QuantizeAll(const cv::Mat& descriptors) const = 0;

  // Id of the node on the path root -> leaf `word` at `depth` (0 = root); when the leaf is
  // shallower than `depth`, the leaf's own node id. Node ids are < NumNodes(). A word
  // >= NumWords() or depth <= 0 gives the root (0).
  virtual uint32_t AncestorAt(uint32_t word, int depth) const = 0;

  virtual uint32_t NumWords() const = 0;
  virtual uint32_t NumNodes() const = 0;
  virtual int branching() const = 0;
  virtual int levels() const = 0;
  virtual uint64_t feature_options_hash() const = 0;
  virtual size_t MemoryBytes() const = 0;
};

}  // namespace odu::core
