#include "blob_codec.h"

#include <bit>
#include <cstring>
#include <limits>
#include <type_traits>

#include "absl/strings/str_cat.h"

namespace odu::storage::internal {
namespace {

constexpr bool kLittleEndian = std::endian::native == std::endian::little;
constexpr size_t kKeypointBytes = 5 * sizeof(float);

static_assert(sizeof(core::Keypoint) == kKeypointBytes &&
                  std::is_trivially_copyable_v<core::Keypoint> &&
                  std::is_standard_layout_v<core::Keypoint>,
              "the keypoint blob is Keypoint's five floats in declaration order");
static_assert(sizeof(float) == sizeof(uint32_t));

// Copies `count` 32-bit values, converting between host order and little-endian (the same
// operation both ways).
void CopyLe32(const void* from, size_t count, void* to) {
  if constexpr (kLittleEndian) {
    if (count != 0) std::memcpy(to, from, count * 4);
  } else {
    const auto* in = static_cast<const unsigned char*>(from);
    auto* out = static_cast<unsigned char*>(to);
    for (size_t i = 0; i < count; ++i) {
      uint32_t v;
      std::memcpy(&v, in + 4 * i, 4);
      v = __builtin_bswap32(v);
      std::memcpy(out + 4 * i, &v, 4);
    }
  }
}

}  // namespace

Le32Blob::Le32Blob(const void* values, size_t count) : size_(4 * count) {
  if constexpr (kLittleEndian) {
    data_ = values;
  } else {
    converted_.resize(size_);
    CopyLe32(values, count, converted_.data());
    data_ = converted_.data();
  }
}

DescriptorBlob::DescriptorBlob(const cv::Mat& descriptors) {
  if (descriptors.empty()) return;
  size_ = descriptors.total() * descriptors.elemSize();
  if (descriptors.isContinuous()) {
    data_ = descriptors.data;
    return;
  }
  gathered_.reserve(size_);
  for (int r = 0; r < descriptors.rows; ++r) {
    gathered_.append(descriptors.ptr<char>(r), static_cast<size_t>(core::kDescriptorSize));
  }
  data_ = gathered_.data();
}

absl::StatusOr<std::vector<uint32_t>> DecodeWords(absl::string_view blob, uint64_t view_id,
                                                  int64_t model_id) {
  if (blob.size() % 4 != 0) {
    return absl::DataLossError(absl::StrCat("words of view ", view_id, " under model ", model_id,
                                            " are ", blob.size(), " bytes, not a multiple of 4"));
  }
  std::vector<uint32_t> words(blob.size() / 4);
  CopyLe32(blob.data(), words.size(), words.data());
  return words;
}

absl::StatusOr<core::Features> DecodeFeatures(absl::string_view keypoints,
                                              absl::string_view descriptors, int64_t width,
                                              int64_t height, uint64_t view_id) {
  if (keypoints.size() % kKeypointBytes != 0) {
    return absl::DataLossError(absl::StrCat("keypoints of view ", view_id, " are ",
                                            keypoints.size(), " bytes, not a multiple of ",
                                            kKeypointBytes));
  }
  const size_t n = keypoints.size() / kKeypointBytes;
  if (descriptors.size() != n * core::kDescriptorSize) {
    return absl::DataLossError(absl::StrCat("descriptors of view ", view_id, " are ",
                                            descriptors.size(), " bytes for ", n,
                                            " keypoints, expected ", n * core::kDescriptorSize));
  }
  core::Features features;
  features.image_width = static_cast<int>(width);
  features.image_height = static_cast<int>(height);
  features.keypoints.resize(n);
  CopyLe32(keypoints.data(), 5 * n, features.keypoints.data());
  if (n != 0) {
    features.descriptors.create(static_cast<int>(n), core::kDescriptorSize, CV_8UC1);
    std::memcpy(features.descriptors.data, descriptors.data(), descriptors.size());
  }
  return features;
}

absl::Status ValidateFeatures(const core::Features& features, absl::string_view op) {
  const size_t n = features.keypoints.size();
  const cv::Mat& d = features.descriptors;
  if (n > static_cast<size_t>(std::numeric_limits<int>::max())) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": ", n, " keypoints"));
  }
  const bool empty_ok = n == 0 && d.empty();
  if (!empty_ok && (d.dims != 2 || d.type() != CV_8UC1 || d.cols != core::kDescriptorSize ||
                    static_cast<size_t>(d.rows) != n)) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": descriptors are ", d.rows, "x", d.cols, " of type ", d.type(), " for ",
                     n, " keypoints; expected ", n, "x", core::kDescriptorSize, " CV_8UC1"));
  }
  if (features.image_width < 0 || features.image_height < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": image size ", features.image_width, "x", features.image_height));
  }
  return absl::OkStatus();
}

absl::Status ValidateNewView(const NewView& view) {
  if (absl::Status valid = ValidateFeatures(view.features, "AddView"); !valid.ok()) return valid;
  if (view.model_id == 0 && !view.words.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat("AddView: ", view.words.size(), " words but no model_id"));
  }
  if (view.model_id != 0 && view.words.size() != view.features.keypoints.size()) {
    return absl::InvalidArgumentError(absl::StrCat("AddView: ", view.words.size(), " words for ",
                                                   view.features.size(), " keypoints"));
  }
  return absl::OkStatus();
}

ViewRecord RecordOf(const NewView& view, uint64_t view_id, uint64_t object_id, int64_t created_at) {
  ViewRecord v;
  v.id = view_id;
  v.object_id = object_id;
  v.label = view.label;
  v.request_id = view.request_id;
  v.source = view.source;
  v.robot_id = view.robot_id;
  v.image_width = view.features.image_width;
  v.image_height = view.features.image_height;
  v.num_keypoints = static_cast<int>(view.features.size());
  v.created_at_ms = created_at;
  return v;
}

}  // namespace odu::storage::internal
