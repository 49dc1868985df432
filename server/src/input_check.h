// Checks on what a client sends, run by the gRPC service before any image is decoded or any
// label stored: size limits read from the image header (so that a 300-byte JPEG announcing
// 30000x30000 pixels never reaches the decoder, which would allocate 2.7 GB for it), decoding
// that refuses truncated files instead of returning them grey-filled, and the syntax of labels,
// ids and counts.
//
// Every function is pure and thread-safe. A refusal of client input is INVALID_ARGUMENT with a
// message that names the offending value and the limit, so that it can go back to the client as
// is; the only other codes are INTERNAL for ImageLimits that fail Validate() and
// RESOURCE_EXHAUSTED when the decoder runs out of memory. No exception leaves these functions.
#pragma once

#include <cstddef>
#include <cstdint>
#include <opencv2/core/mat.hpp>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace odu::server {

// Limits on one uploaded image, checked from its header before it is decoded.
struct ImageLimits {
  // Pixels (width * height), default 40 MP: a 12000 x 3333 panorama or any phone camera.
  // A decoded 40 MP BGR image takes 120 MB. At most 2^30, OpenCV's own cap (see DecodeChecked).
  int64_t max_pixels = 40'000'000;
  // Longest side in pixels, default 12000. At most 2^20, OpenCV's own cap.
  int max_side = 12000;
  // Encoded size in bytes, default 32 MiB. At most 2^31 - 1: the bytes are handed to the
  // decoder as a cv::Mat, whose column count is an int.
  size_t max_bytes = 32 << 20;

  // INVALID_ARGUMENT naming the field when a limit is outside the range above.
  absl::Status Validate() const;
};

// What an image header says, read without decoding.
struct ImageInfo {
  std::string format;  // "jpeg" or "png"
  int width = 0;       // pixels, >= 1
  int height = 0;      // pixels, >= 1
  // Channels stored in the file: JPEG components (1, 3 or 4); PNG 1 (grey), 2 (grey + alpha),
  // 3 (RGB, and palette: its entries are RGB) or 4 (RGBA). A palette PNG with a tRNS chunk
  // decodes with alpha although this says 3: tRNS is not part of the header.
  int channels = 0;
  int bit_depth = 0;  // JPEG sample precision (8 or 12 in practice); PNG bit depth (1..16)
};

// Reads the format and size from the header and checks them against `limits`.
// JPEG: the SOI marker, then the marker segments (fill bytes and standalone markers skipped,
// every length checked against the data) up to the first frame header (SOF0-3, 5-7, 9-11, 13-15).
// PNG: the signature and the IHDR chunk, with the bit depth / colour type combinations of
// PNG spec 11.2.2 (the IHDR CRC is left to libpng). Cost: O(header), independent of the size of
// the compressed data. Only the header is examined: a file cut short after it passes here and
// is refused by DecodeChecked. `limits` should have passed Validate(); an invalid one gives
// INTERNAL.
absl::StatusOr<ImageInfo> InspectImage(std::string_view bytes, const ImageLimits& limits);

// InspectImage, then cv::imdecode with `flags` (cv::ImreadModes), then a check that the decoded
// size is the one the header announced (or its reduction by an IMREAD_REDUCED_* flag, or its
// transpose when an EXIF orientation was applied).
//
// The limits are checked before cv::imdecode allocates anything: OpenCV's own guard
// (environment variable OPENCV_IO_MAX_IMAGE_PIXELS, default 2^30 pixels, i.e. 3 GB of BGR)
// is a backstop far above what one request may cost, and its refusal is an exception.
//
// A truncated JPEG is refused before decoding. libjpeg decodes one without error, filling the
// missing rows with grey and only printing "Premature end of JPEG file" to stderr. So a JPEG
// needs an EOI marker (FF D9) somewhere after the header of its first scan. Anywhere, not only
// at the end: camera files often carry data after the EOI (a second image in MPF, maker
// trailers), and such a file decodes fine. Stuffing (T.81 B.1.1.5) keeps FF D9 out of
// entropy-coded data, and an EXIF thumbnail's EOI lies before the first scan, so neither can
// stand in for a missing end. The search runs backwards from the end, so a normal file costs a
// few bytes and a truncated one a scan of its data. A truncated PNG needs no such check: libpng
// fails on the missing data and cv::imdecode returns an empty image.
//
// A JPEG decoded to BGR or grey goes through TurboJPEG (jpeg_decode.h), which refuses what
// libjpeg would decode past with a warning (corrupt entropy-coded data, a scan cut short with
// an EOI appended, more than 500 progressive scans): INVALID_ARGUMENT "corrupt JPEG ...". Its
// EXIF orientation is applied as cv::imdecode would. CMYK JPEGs and the other flags go to
// cv::imdecode, where such damage is not detected.
absl::StatusOr<cv::Mat> DecodeChecked(std::string_view bytes, const ImageLimits& limits,
                                      int flags = cv::IMREAD_COLOR);

// Byte limits of the text fields of a request.
inline constexpr int kMaxLabelBytes = 200;
inline constexpr int kMaxRequestIdBytes = 128;
inline constexpr int kMaxRobotIdBytes = 128;
// top_n: 0 asks for kDefaultTopN.
inline constexpr int kDefaultTopN = 10;
inline constexpr int kMaxTopN = 100;

// An object label: 1..kMaxLabelBytes bytes of valid UTF-8 (no overlong forms, surrogates or
// code points above U+10FFFF), no control characters (C0, DEL, C1 U+0080..U+009F), and no
// leading or trailing whitespace (Unicode White_Space, e.g. U+0020, U+00A0, U+3000), and no
// bidirectional controls or zero-width characters (U+061C, U+200B..U+200F, U+202A..U+202E,
// U+2060, U+2066..U+2069, U+180E, U+FEFF), which make two labels look alike or text read
// backwards. Messages
// quote the label with control characters and invalid bytes as \xNN, cut to 64 characters.
absl::Status CheckLabel(std::string_view label);

// A view's source ("robot", "catalog", a file name): empty, or up to kMaxSourceBytes bytes of
// valid UTF-8 without control or invisible format characters.
inline constexpr int kMaxSourceBytes = 128;
absl::Status CheckSource(std::string_view source);

// A Recognize scope: at most kMaxScopeLabels labels, each one a valid label (CheckLabel); the
// message names the offending entry's index.
inline constexpr int kMaxScopeLabels = 10000;
absl::Status CheckScope(const std::vector<std::string_view>& scope);

// A request id: 1..kMaxRequestIdBytes bytes of printable ASCII without space (0x21..0x7E),
// so that it can be logged and grepped as one field.
absl::Status CheckRequestId(std::string_view id);

// A robot id: empty (anonymous) or up to kMaxRobotIdBytes bytes of 0x21..0x7E, as a request id.
absl::Status CheckRobotId(std::string_view id);

// `s` in double quotes, safe in a log line, a terminal and a gRPC status message: control
// characters (C0, DEL, C1) and invalid UTF-8 bytes as \xNN, quote and backslash escaped, cut
// after 64 characters ("..." marks the cut).
std::string QuoteForLog(std::string_view s);
// `s` as one log field: control characters and invalid UTF-8 bytes as \xNN (no raw newline,
// ESC or NUL), cut after `max_chars` characters ("..." marks the cut); quotes kept as they are.
std::string EscapeForLog(std::string_view s, int max_chars = 64);

// top_n: 0 (kDefaultTopN) or 1..kMaxTopN.
absl::Status CheckTopN(int top_n);

// A segmentation mask for an image of width x height: a PNG (a JPEG mask is refused: its
// compression blurs the edges into values that are neither in nor out), single-channel 8-bit
// grey (bit depths 1, 2 and 4 are scaled to 0..255: a 1-bit mask gives 0 and 255), exactly width x
// height. Returned as CV_8UC1, decoded with IMREAD_UNCHANGED so that no EXIF orientation is applied
// to it.
absl::StatusOr<cv::Mat> DecodeMask(std::string_view png_bytes, int width, int height,
                                   const ImageLimits& limits);

}  // namespace odu::server
