// Order-independent training sample; the contract is in odu/core/training_sample.h.
#include "odu/core/training_sample.h"

#include <algorithm>
#include <cstring>
#include <numeric>

#include "absl/strings/str_cat.h"
#include "odu/core/features.h"

namespace odu::core {
namespace {

// splitmix64's finalizer: a good 64-bit mix, cheap.
uint64_t Mix(uint64_t x) {
  x ^= x >> 30;
  x *= 0xbf58476d1ce4e5b9ULL;
  x ^= x >> 27;
  x *= 0x94d049bb133111ebULL;
  x ^= x >> 31;
  return x;
}

}  // namespace

uint64_t DescriptorKey(const cv::Mat& descriptors) {
  uint64_t h = Mix(0x6f6475666b657931ULL ^ (static_cast<uint64_t>(descriptors.rows) << 32) ^
                   static_cast<uint64_t>(descriptors.cols * descriptors.elemSize()));
  const size_t row_bytes = static_cast<size_t>(descriptors.cols) * descriptors.elemSize();
  for (int r = 0; r < descriptors.rows; ++r) {
    const uint8_t* p = descriptors.ptr<uint8_t>(r);
    size_t k = 0;
    for (; k + 8 <= row_bytes; k += 8) {
      uint64_t w;
      std::memcpy(&w, p + k, 8);  // little-endian on every machine we build for
      h = Mix(h ^ w) + k;
    }
    uint64_t tail = 0;
    std::memcpy(&tail, p + k, row_bytes - k);
    h = Mix(h ^ tail ^ (static_cast<uint64_t>(r) << 1));
  }
  return h;
}

std::vector<size_t> CanonicalOrder(std::span<const uint64_t> keys) {
  std::vector<size_t> order(keys.size());
  std::iota(order.begin(), order.end(), size_t{0});
  std::stable_sort(order.begin(), order.end(),
                   [&](size_t a, size_t b) { return keys[a] < keys[b]; });
  return order;
}

absl::StatusOr<TrainingSample> TrainingSample::Create(std::span<const uint64_t> keys,
                                                      std::span<const int> rows, size_t cap) {
  if (keys.size() != rows.size()) {
    return absl::InvalidArgumentError(
        absl::StrCat(keys.size(), " keys but ", rows.size(), " row counts"));
  }
  if (cap == 0) return absl::InvalidArgumentError("training sample cap is 0");
  TrainingSample s;
  s.order_ = CanonicalOrder(keys);
  s.first_row_.resize(keys.size());
  s.rows_.assign(rows.begin(), rows.end());
  s.taken_.assign(keys.size(), false);
  for (size_t i : s.order_) {
    if (rows[i] < 0) {
      return absl::InvalidArgumentError(absl::StrCat("view ", i, " has ", rows[i], " rows"));
    }
    s.first_row_[i] = s.total_;
    s.total_ += static_cast<size_t>(rows[i]);
  }
  s.cap_ = std::min(cap, s.total_);
  s.matrix_ = cv::Mat(static_cast<int>(s.cap_), kDescriptorSize, CV_8UC1);
  s.filled_.assign(s.cap_, false);
  return s;
}

absl::Status TrainingSample::Take(size_t i, const cv::Mat& descriptors) {
  if (i >= rows_.size()) {
    return absl::InvalidArgumentError(absl::StrCat("view ", i, " of ", rows_.size()));
  }
  if (taken_[i]) return absl::InvalidArgumentError(absl::StrCat("view ", i, " taken twice"));
  if (descriptors.rows != rows_[i] ||
      (rows_[i] > 0 && (descriptors.cols != kDescriptorSize || descriptors.type() != CV_8UC1))) {
    return absl::InvalidArgumentError(absl::StrCat(
        "view ", i, ": descriptors ", descriptors.rows, "x", descriptors.cols, " type ",
        descriptors.type(), ", expected ", rows_[i], "x", kDescriptorSize, " CV_8UC1"));
  }
  taken_[i] = true;
  ++num_taken_;
  const uint64_t total = total_, cap = cap_;
  for (int r = 0; r < descriptors.rows; ++r) {
    const uint64_t g = first_row_[i] + static_cast<uint64_t>(r);
    // Rows kept before g: floor(g * cap / total); g is kept when that count steps at g + 1.
    const uint64_t dest = g * cap / total;
    if (dest != (g + 1) * cap / total) {
      descriptors.row(r).copyTo(matrix_.row(static_cast<int>(dest)));
      filled_[dest] = true;
    }
  }
  return absl::OkStatus();
}

cv::Mat TrainingSample::Finish() {
  if (num_taken_ == rows_.size()) return std::move(matrix_);
  int out = 0;
  for (int r = 0; r < matrix_.rows; ++r) {
    if (!filled_[static_cast<size_t>(r)]) continue;
    if (out != r) matrix_.row(r).copyTo(matrix_.row(out));
    ++out;
  }
  return matrix_.rowRange(0, out).clone();
}

}  // namespace odu::core
