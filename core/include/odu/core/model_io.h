// The model file: one self-contained, versioned, little-endian blob (magic "ODUMODEL", format
// version, options, the tree in its own format, calibration, labels, and every view with its
// keypoints, descriptors and words; FNV-1a checksum at the end). Used by the offline CLI; the
// service keeps the same parts in its database.
#pragma once

#include <memory>
#include <string>
#include <string_view>

#include "absl/status/statusor.h"
#include "odu/core/recognizer.h"

namespace odu::core {

std::string SerializeModel(const Model& model);
// DATA_LOSS for a wrong magic, version, checksum or a truncated / inconsistent blob.
absl::StatusOr<std::unique_ptr<Model>> DeserializeModel(std::string_view bytes);

}  // namespace odu::core
