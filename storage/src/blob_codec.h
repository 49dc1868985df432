// The stores' blobs (sqlite_store.h; the PostgreSQL store keeps the same): keypoints as 5
// little-endian float32 each (x, y, scale, angle, response), descriptors as N x 128 bytes, words as
// little-endian uint32 each. Private to odu_storage.
//
// On little-endian hosts the in-memory layout already is the stored one, so encoding borrows the
// caller's memory and decoding is one memcpy: ForEachWords decodes ~1500 words per view for
// 100 k views at start-up. Big-endian hosts convert, at the cost of a copy.
//
// Thread safety: the functions are pure; an encoder object belongs to one thread.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "odu/core/features.h"
#include "odu/storage/store.h"

namespace odu::storage::internal {

// The little-endian bytes of `count` 32-bit values at `values` (keypoint floats or words),
// borrowed when the host is little-endian, so `values` must outlive the blob and the statement
// it is bound to; converted into a buffer of its own otherwise.
class Le32Blob {
 public:
  Le32Blob(const void* values, size_t count);
  const void* data() const { return data_; }
  size_t size() const { return size_; }  // bytes: 4 * count

 private:
  const void* data_ = nullptr;
  size_t size_;
  std::string converted_;
};

// The bytes of a descriptor Mat (rows of core::kDescriptorSize CV_8UC1, no byte order), borrowed
// from `descriptors` when it is continuous (it must then outlive the blob), gathered row by row
// when it is not (a ROI). An empty Mat is zero bytes.
class DescriptorBlob {
 public:
  explicit DescriptorBlob(const cv::Mat& descriptors);
  const void* data() const { return data_; }
  size_t size() const { return size_; }

 private:
  const void* data_ = nullptr;
  size_t size_ = 0;
  std::string gathered_;
};

// The words of a words blob. DATA_LOSS, naming the view and the model, when its size is not a
// multiple of 4.
absl::StatusOr<std::vector<uint32_t>> DecodeWords(absl::string_view blob, uint64_t view_id,
                                                  int64_t model_id);

// Features from a keypoints blob and a descriptors blob, with the stored image size. DATA_LOSS,
// naming the view, when the keypoints are not whole keypoints or the descriptors are not one row
// of core::kDescriptorSize bytes per keypoint.
absl::StatusOr<core::Features> DecodeFeatures(absl::string_view keypoints,
                                              absl::string_view descriptors, int64_t width,
                                              int64_t height, uint64_t view_id);

// OK when `features` can be stored: at most INT_MAX keypoints, descriptors N x kDescriptorSize
// CV_8UC1 for N keypoints (or empty for none), a non-negative image size. INVALID_ARGUMENT
// otherwise, with `op` (the Store method) and what was wrong.
absl::Status ValidateFeatures(const core::Features& features, absl::string_view op);

// AddView's checks of a view that is not a duplicate: features as ValidateFeatures, words only
// with a model, one word per keypoint. INVALID_ARGUMENT naming what was wrong.
absl::Status ValidateNewView(const NewView& view);

// The record of `view` stored with these ids and time.
ViewRecord RecordOf(const NewView& view, uint64_t view_id, uint64_t object_id, int64_t created_at);

}  // namespace odu::storage::internal
