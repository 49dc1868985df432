// JPEG decoding through libjpeg-turbo's TurboJPEG API, for DecodeChecked (input_check.h).
// cv::imdecode goes through libjpeg too, but it only prints libjpeg's warnings ("Corrupt JPEG
// data: premature end of data segment", bad Huffman codes, ...) and returns the image with the
// damage painted grey; TurboJPEG with TJFLAG_STOPONWARNING makes each of them an error, and
// TJFLAG_LIMITSCANS refuses progressive files with more than 500 scans (a CPU bomb).
#pragma once

#include <opencv2/core.hpp>
#include <optional>
#include <string_view>

#include "absl/status/statusor.h"

namespace odu::server {

// Decodes a baseline or progressive 8-bit JPEG to BGR (or grey with `grey`), applying its EXIF
// orientation when `apply_orientation` (as cv::imdecode with IMREAD_COLOR does).
// INVALID_ARGUMENT naming the decoder's complaint for corrupt or truncated data, UNIMPLEMENTED
// for colour spaces TurboJPEG cannot turn into BGR (CMYK, YCCK: the caller falls back to
// OpenCV), RESOURCE_EXHAUSTED when the pixels cannot be allocated. `what` names the image in
// messages ("JPEG of 640x480").
absl::StatusOr<cv::Mat> DecodeJpegTurbo(std::string_view bytes, bool grey, bool apply_orientation,
                                        std::string_view what);

// The EXIF orientation (1..8) of a JPEG's APP1 Exif segment, or nullopt when there is none or
// it is unreadable (then nothing is rotated, as OpenCV does). Reads only the marker segments
// before the first scan, each length and offset bounds-checked.
std::optional<int> JpegExifOrientation(std::string_view bytes);

// Turns an image decoded as stored into the orientation `orientation` (1..8) asks for.
cv::Mat ApplyExifOrientation(const cv::Mat& image, int orientation);

}  // namespace odu::server
