// libFuzzer: segmentation masks (DecodeMask) from untrusted bytes; the first two bytes choose
// the image size the mask must match.
#include <cstddef>
#include <cstdint>
#include <string_view>

#include "input_check.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 2) return 0;
  const int width = 1 + data[0], height = 1 + data[1];
  const std::string_view bytes(reinterpret_cast<const char*>(data + 2), size - 2);
  odu::server::ImageLimits limits;
  limits.max_pixels = 1'000'000;
  limits.max_side = 2000;
  absl::StatusOr<cv::Mat> mask = odu::server::DecodeMask(bytes, width, height, limits);
  if (mask.ok() && (mask->cols != width || mask->rows != height || mask->type() != CV_8UC1)) {
    __builtin_trap();
  }
  return 0;
}
