// The descriptors a vocabulary tree is trained on, chosen so that the same set of views gives
// the same training matrix (and so, with a fixed seed, a bit-identical tree) whatever order the
// views arrived in: through a catalog manifest offline, or from several robots over the network.
//
// The views are put in a canonical order, by a 64-bit key of their descriptor bytes
// (DescriptorKey); the kept rows are an even subsample of the rows in that order: global row g
// (0-based, canonical order) is kept when floor(g * cap / total) steps, and lands in row
// floor(g * cap / total) of the matrix. Views may then be fed in any order, each once, one
// streaming pass: memory is the matrix only (at most cap x 128 bytes).
//
// Views with equal keys have (up to a 2^-64 collision) equal descriptors, so their relative
// order does not change the matrix.
//
// Not thread-safe (one builder, one thread); pure: no I/O.
#pragma once

#include <cstddef>
#include <cstdint>
#include <opencv2/core.hpp>
#include <span>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace odu::core {

// A 64-bit key of a descriptor matrix's bytes and shape (not cryptographic; stable across
// machines and runs).
uint64_t DescriptorKey(const cv::Mat& descriptors);

// Indices 0..keys.size()-1 sorted by key (ties by index: equal keys mean equal content). The
// order calibration views are drawn in, as well as the training sample's.
std::vector<size_t> CanonicalOrder(std::span<const uint64_t> keys);

class TrainingSample {
 public:
  // keys[i] = DescriptorKey and rows[i] = descriptor rows of view i; at most `cap` (>= 1) rows
  // kept. INVALID_ARGUMENT when the spans differ in length, a count is negative or cap is 0.
  static absl::StatusOr<TrainingSample> Create(std::span<const uint64_t> keys,
                                               std::span<const int> rows, size_t cap);

  size_t total_rows() const { return total_; }
  size_t rows() const { return static_cast<size_t>(matrix_.rows); }  // min(total, cap)
  const std::vector<size_t>& order() const { return order_; }

  // Copies the kept rows of view i. INVALID_ARGUMENT when i is out of range, the view was
  // already taken, or `descriptors` is not rows[i] x 128 CV_8UC1.
  absl::Status Take(size_t i, const cv::Mat& descriptors);
  // The matrix. Rows of views that were never taken (deleted between a caller's counting pass
  // and its copying pass) are left out, the rest keep their order.
  cv::Mat Finish();
  size_t views_not_taken() const { return rows_.size() - num_taken_; }

 private:
  TrainingSample() = default;
  std::vector<size_t> order_;
  std::vector<uint64_t> first_row_;  // per view: its first global row in the canonical order
  std::vector<int> rows_;
  std::vector<bool> taken_;
  size_t num_taken_ = 0;
  size_t total_ = 0;
  size_t cap_ = 0;
  cv::Mat matrix_;
  std::vector<bool> filled_;  // per matrix row
};

}  // namespace odu::core
