// libFuzzer: image inspection and decoding of untrusted bytes (InspectImage, DecodeChecked:
// the JPEG and PNG header parsers, TurboJPEG, the EXIF orientation reader, OpenCV's PNG path).
// Limits are small so that a valid header cannot ask for more memory than the fuzzer has.
#include <cstddef>
#include <cstdint>
#include <string_view>

#include "input_check.h"
#include "jpeg_decode.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string_view bytes(reinterpret_cast<const char*>(data), size);
  odu::server::ImageLimits limits;
  limits.max_pixels = 4'000'000;
  limits.max_side = 4000;
  (void)odu::server::InspectImage(bytes, limits);
  (void)odu::server::JpegExifOrientation(bytes);
  for (int flags : {int{cv::IMREAD_COLOR}, int{cv::IMREAD_GRAYSCALE}}) {
    absl::StatusOr<cv::Mat> image = odu::server::DecodeChecked(bytes, limits, flags);
    if (image.ok() && (image->cols < 1 || image->rows < 1)) __builtin_trap();
  }
  return 0;
}
