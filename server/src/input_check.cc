#include "input_check.h"

#include <algorithm>
#include <climits>
#include <initializer_list>
#include <new>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <string_view>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "jpeg_decode.h"

namespace odu::server {
namespace {

// OpenCV's defaults for OPENCV_IO_MAX_IMAGE_PIXELS and OPENCV_IO_MAX_IMAGE_WIDTH / HEIGHT.
constexpr int64_t kOpenCvMaxPixels = int64_t{1} << 30;
constexpr int kOpenCvMaxSide = 1 << 20;

constexpr std::string_view kPngSignature("\x89PNG\r\n\x1a\n", 8);

uint8_t Byte(std::string_view b, size_t pos) { return static_cast<uint8_t>(b[pos]); }
int ReadU16(std::string_view b, size_t pos) { return (Byte(b, pos) << 8) | Byte(b, pos + 1); }
uint32_t ReadU32(std::string_view b, size_t pos) {
  return (uint32_t{Byte(b, pos)} << 24) | (uint32_t{Byte(b, pos + 1)} << 16) |
         (uint32_t{Byte(b, pos + 2)} << 8) | uint32_t{Byte(b, pos + 3)};
}

std::string Hex(uint8_t v) { return absl::StrFormat("0x%02X", v); }

std::string FirstBytesHex(std::string_view b) {
  std::string out;
  for (size_t i = 0; i < std::min<size_t>(b.size(), 8); ++i) {
    absl::StrAppend(&out, i == 0 ? "" : " ", absl::StrFormat("%02X", Byte(b, i)));
  }
  return out;
}

std::string FormatName(const ImageInfo& info) { return info.format == "jpeg" ? "JPEG" : "PNG"; }

std::string Size(const ImageInfo& info) { return absl::StrCat(info.width, "x", info.height); }

// --- JPEG (ITU-T T.81, annex B) ---------------------------------------------------------

// Frame headers: C4 (DHT), C8 (reserved) and CC (DAC) share the range but are not frames.
bool IsSof(uint8_t marker) {
  return marker >= 0xC0 && marker <= 0xCF && marker != 0xC4 && marker != 0xC8 && marker != 0xCC;
}

// Markers without a length field: TEM, RST0-7, SOI, EOI (T.81 B.1.1.3, table B.1).
bool IsStandalone(uint8_t marker) { return marker == 0x01 || (marker >= 0xD0 && marker <= 0xD9); }

constexpr uint8_t kSoi = 0xD8;
constexpr uint8_t kEoi = 0xD9;
constexpr uint8_t kSos = 0xDA;

std::string MarkerName(uint8_t marker) { return absl::StrFormat("FF %02X", marker); }

struct JpegSegment {
  uint8_t marker = 0;
  size_t offset = 0;        // of the marker's 0xFF
  size_t payload = 0;       // first byte after the length field
  size_t payload_size = 0;  // length field - 2; 0 for standalone markers
  size_t next = 0;          // first byte after the segment
};

absl::Status JpegTruncated(std::string_view b, size_t pos) {
  return absl::InvalidArgumentError(
      absl::StrCat("JPEG header is truncated at byte ", pos, " of ", b.size()));
}

// Reads the marker segment starting at `pos`. Strict where libjpeg is lenient (it skips
// garbage before a marker with a warning): this parse must follow the same path as the
// decoder's, or the size checked here could differ from the size it allocates.
absl::StatusOr<JpegSegment> ReadJpegSegment(std::string_view b, size_t pos) {
  if (pos >= b.size()) return JpegTruncated(b, pos);
  if (Byte(b, pos) != 0xFF) {
    return absl::InvalidArgumentError(absl::StrCat(
        "JPEG header is corrupt: expected a marker at byte ", pos, ", found ", Hex(Byte(b, pos))));
  }
  JpegSegment seg;
  seg.offset = pos;
  // Any number of 0xFF fill bytes may precede a marker (T.81 B.1.1.2).
  while (pos < b.size() && Byte(b, pos) == 0xFF) ++pos;
  if (pos >= b.size()) return JpegTruncated(b, pos);
  seg.marker = Byte(b, pos++);
  if (seg.marker == 0x00) {
    return absl::InvalidArgumentError(
        absl::StrCat("JPEG header is corrupt: stuffed byte FF 00 at byte ", seg.offset,
                     " outside entropy-coded data"));
  }
  if (IsStandalone(seg.marker)) {
    seg.payload = seg.next = pos;
    return seg;
  }
  if (pos + 2 > b.size()) return JpegTruncated(b, pos);
  const int length = ReadU16(b, pos);
  if (length < 2) {
    return absl::InvalidArgumentError(absl::StrCat("JPEG header is corrupt: segment ",
                                                   MarkerName(seg.marker), " at byte ", seg.offset,
                                                   " has length ", length));
  }
  if (pos + length > b.size()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "JPEG header is truncated: segment ", MarkerName(seg.marker), " at byte ", seg.offset,
        " is ", length + 2, " bytes, only ", b.size() - seg.offset, " remain"));
  }
  seg.payload = pos + 2;
  seg.payload_size = length - 2;
  seg.next = pos + length;
  return seg;
}

struct JpegHeader {
  ImageInfo info;
  size_t after_sof = 0;  // first byte after the frame header
};

absl::StatusOr<JpegHeader> ParseJpegHeader(std::string_view b) {
  // Each segment advances `pos` by at least 2 bytes, so the walk ends.
  size_t pos = 2;  // after SOI, checked by the caller
  while (true) {
    absl::StatusOr<JpegSegment> seg = ReadJpegSegment(b, pos);
    if (!seg.ok()) return seg.status();
    if (IsSof(seg->marker)) {
      // P, Y, X, Nf, then Nf component specifications of 3 bytes (T.81 B.2.2).
      if (seg->payload_size < 6) {
        return absl::InvalidArgumentError(absl::StrCat("JPEG frame header at byte ", seg->offset,
                                                       " is ", seg->payload_size + 2,
                                                       " bytes, must be at least 8"));
      }
      const size_t p = seg->payload;
      JpegHeader header;
      header.info.format = "jpeg";
      header.info.bit_depth = Byte(b, p);
      header.info.height = ReadU16(b, p + 1);
      header.info.width = ReadU16(b, p + 3);
      header.info.channels = Byte(b, p + 5);
      header.after_sof = seg->next;
      if (seg->payload_size < 6 + 3 * static_cast<size_t>(header.info.channels)) {
        return absl::InvalidArgumentError(absl::StrCat("JPEG frame header at byte ", seg->offset,
                                                       " is too short for its ",
                                                       header.info.channels, " components"));
      }
      // Height 0 defers the height to a DNL marker, which libjpeg does not support.
      if (header.info.width == 0 || header.info.height == 0) {
        return absl::InvalidArgumentError(
            absl::StrCat("JPEG header says ", Size(header.info), ": zero size"));
      }
      // libjpeg converts 1 (grey), 3 (YCbCr, RGB) and 4 (CMYK, YCCK) components only.
      const int c = header.info.channels;
      if (c != 1 && c != 3 && c != 4) {
        return absl::InvalidArgumentError(
            absl::StrCat("JPEG has ", c, " components, must be 1, 3 or 4"));
      }
      if (header.info.bit_depth < 2 || header.info.bit_depth > 16) {
        return absl::InvalidArgumentError(absl::StrCat(
            "JPEG sample precision is ", header.info.bit_depth, " bits, must be 2..16"));
      }
      return header;
    }
    if (seg->marker == kSos || seg->marker == kEoi) {
      return absl::InvalidArgumentError(absl::StrCat("JPEG has no frame header (SOF) before its ",
                                                     seg->marker == kSos ? "first scan" : "end",
                                                     " at byte ", seg->offset));
    }
    if (seg->marker == kSoi) {
      return absl::InvalidArgumentError(
          absl::StrCat("JPEG is corrupt: second start-of-image marker at byte ", seg->offset));
    }
    pos = seg->next;
  }
}

// Offset of the entropy-coded data of the first scan (just past its SOS header).
absl::StatusOr<size_t> FindJpegScanData(std::string_view b, size_t pos) {
  while (true) {
    absl::StatusOr<JpegSegment> seg = ReadJpegSegment(b, pos);
    if (!seg.ok()) return seg.status();
    if (seg->marker == kSos) return seg->next;
    if (IsSof(seg->marker)) {
      return absl::InvalidArgumentError(
          absl::StrCat("JPEG has a second frame header (SOF) at byte ", seg->offset));
    }
    if (seg->marker == kEoi || seg->marker == kSoi) {
      return absl::InvalidArgumentError(absl::StrCat("JPEG has no scan: marker ",
                                                     MarkerName(seg->marker), " at byte ",
                                                     seg->offset, " before any start-of-scan"));
    }
    pos = seg->next;
  }
}

// Whether FF D9 occurs in b[from, end). Searched from the end, where it usually is.
bool HasEoiAfter(std::string_view b, size_t from) {
  for (size_t i = b.size(); i >= from + 2; --i) {
    if (Byte(b, i - 2) == 0xFF && Byte(b, i - 1) == kEoi) return true;
  }
  return false;
}

// --- PNG (ISO/IEC 15948, section 11.2.2) ------------------------------------------------

absl::StatusOr<ImageInfo> ParsePngHeader(std::string_view b) {
  // Signature (8), IHDR length (4) and type (4), 13 bytes of data, CRC (4).
  constexpr size_t kHeaderSize = 8 + 4 + 4 + 13 + 4;
  if (b.size() < kHeaderSize) {
    return absl::InvalidArgumentError(
        absl::StrCat("PNG header is truncated: ", b.size(), " bytes, IHDR needs ", kHeaderSize));
  }
  if (ReadU32(b, 8) != 13 || b.substr(12, 4) != "IHDR") {
    return absl::InvalidArgumentError("PNG is corrupt: its first chunk is not a 13-byte IHDR");
  }
  const uint32_t width = ReadU32(b, 16);
  const uint32_t height = ReadU32(b, 20);
  const int bit_depth = Byte(b, 24);
  const int colour_type = Byte(b, 25);
  if (width == 0 || height == 0 || width > INT32_MAX || height > INT32_MAX) {
    return absl::InvalidArgumentError(
        absl::StrCat("PNG header says ", width, "x", height, ": each side must be 1..2^31-1"));
  }
  ImageInfo info;
  info.format = "png";
  info.width = static_cast<int>(width);
  info.height = static_cast<int>(height);
  info.bit_depth = bit_depth;
  bool depth_ok = false;
  const auto depth_in = [bit_depth](std::initializer_list<int> allowed) {
    return std::find(allowed.begin(), allowed.end(), bit_depth) != allowed.end();
  };
  switch (colour_type) {
    case 0:
      info.channels = 1;
      depth_ok = depth_in({1, 2, 4, 8, 16});
      break;
    case 2:
      info.channels = 3;
      depth_ok = depth_in({8, 16});
      break;
    case 3:
      info.channels = 3;
      depth_ok = depth_in({1, 2, 4, 8});
      break;
    case 4:
      info.channels = 2;
      depth_ok = depth_in({8, 16});
      break;
    case 6:
      info.channels = 4;
      depth_ok = depth_in({8, 16});
      break;
    default:
      return absl::InvalidArgumentError(
          absl::StrCat("PNG colour type is ", colour_type, ", must be 0, 2, 3, 4 or 6"));
  }
  if (!depth_ok) {
    return absl::InvalidArgumentError(absl::StrCat(
        "PNG bit depth ", bit_depth, " is not allowed with colour type ", colour_type));
  }
  if (Byte(b, 26) != 0 || Byte(b, 27) != 0 || Byte(b, 28) > 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("PNG compression / filter / interlace methods are ", int{Byte(b, 26)}, "/",
                     int{Byte(b, 27)}, "/", int{Byte(b, 28)}, ", must be 0/0/0 or 0/0/1"));
  }
  return info;
}

// --- Text ---------------------------------------------------------------------------------

// Decodes the UTF-8 sequence at b[pos]. Returns its length (1..4), or 0 when it is invalid:
// truncated, overlong, a surrogate or above U+10FFFF (RFC 3629 section 4).
int DecodeUtf8(std::string_view b, size_t pos, char32_t* cp) {
  const uint8_t lead = Byte(b, pos);
  if (lead < 0x80) {
    *cp = lead;
    return 1;
  }
  int len = 0;
  char32_t min = 0;
  if (lead >= 0xC2 && lead <= 0xDF) {
    len = 2;
    min = 0x80;
    *cp = lead & 0x1F;
  } else if (lead >= 0xE0 && lead <= 0xEF) {
    len = 3;
    min = 0x800;
    *cp = lead & 0x0F;
  } else if (lead >= 0xF0 && lead <= 0xF4) {
    len = 4;
    min = 0x10000;
    *cp = lead & 0x07;
  } else {
    return 0;  // a continuation byte, C0/C1 (always overlong) or F5..FF
  }
  if (pos + len > b.size()) return 0;
  for (int i = 1; i < len; ++i) {
    const uint8_t c = Byte(b, pos + i);
    if ((c & 0xC0) != 0x80) return 0;
    *cp = (*cp << 6) | (c & 0x3F);
  }
  if (*cp < min || *cp > 0x10FFFF || (*cp >= 0xD800 && *cp <= 0xDFFF)) return 0;
  return len;
}

bool IsControl(char32_t cp) { return cp < 0x20 || (cp >= 0x7F && cp <= 0x9F); }

// Unicode White_Space (PropList.txt) outside the controls, which are refused anyway.
bool IsWhitespace(char32_t cp) {
  return cp == 0x20 || cp == 0xA0 || cp == 0x1680 || (cp >= 0x2000 && cp <= 0x200A) ||
         cp == 0x2028 || cp == 0x2029 || cp == 0x202F || cp == 0x205F || cp == 0x3000;
}

// Characters that change how the text around them is shown without being seen themselves:
// the bidirectional controls (a label "abc<RLO>gpj.exe" reads "abcexe.jpg") and the zero-width
// characters (two labels that look the same but are not). Unicode's Bidi_Control property and
// the zero-width format characters.
bool IsInvisibleFormat(char32_t cp) {
  return cp == 0x061C || cp == 0x200E || cp == 0x200F || (cp >= 0x202A && cp <= 0x202E) ||
         (cp >= 0x2066 && cp <= 0x2069) || cp == 0x200B || cp == 0x200C || cp == 0x200D ||
         cp == 0x2060 || cp == 0xFEFF || cp == 0x180E;
}

// `s` in double quotes, safe to log and to send as a gRPC status message: control characters
// and invalid bytes as \xNN, quote and backslash escaped, cut after 64 characters.
std::string Escape(std::string_view s, int max_chars, bool quotes) {
  std::string out;
  size_t pos = 0;
  for (int chars = 0; pos < s.size() && chars < max_chars; ++chars) {
    char32_t cp = 0;
    const int len = DecodeUtf8(s, pos, &cp);
    if (len == 0 || IsControl(cp)) {
      for (int i = 0; i < std::max(len, 1); ++i) {
        absl::StrAppend(&out, absl::StrFormat("\\x%02X", Byte(s, pos + i)));
      }
    } else if (IsInvisibleFormat(cp)) {
      absl::StrAppend(&out, absl::StrFormat("\\u%04X", uint32_t{cp}));
    } else if (quotes && (cp == '"' || cp == '\\')) {
      absl::StrAppend(&out, "\\", std::string(1, static_cast<char>(cp)));
    } else {
      out.append(s.substr(pos, len));
    }
    pos += std::max(len, 1);
  }
  if (pos < s.size()) out += "...";
  return out;
}

std::string Quote(std::string_view s) { return "\"" + Escape(s, 64, true) + "\""; }

absl::Status CheckAsciiId(const char* name, std::string_view id, size_t min_bytes,
                          size_t max_bytes) {
  if (id.size() < min_bytes) return absl::InvalidArgumentError(absl::StrCat(name, " is empty"));
  if (id.size() > max_bytes) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, " is ", id.size(), " bytes, limit is ", max_bytes, ": ", Quote(id)));
  }
  for (size_t i = 0; i < id.size(); ++i) {
    const uint8_t c = Byte(id, i);
    if (c < 0x21 || c > 0x7E) {
      return absl::InvalidArgumentError(
          absl::StrCat(name, " has byte ", Hex(c), " at offset ", i,
                       ", must be printable ASCII without space (0x21..0x7E): ", Quote(id)));
    }
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status ImageLimits::Validate() const {
  if (max_pixels < 1 || max_pixels > kOpenCvMaxPixels) {
    return absl::InvalidArgumentError(absl::StrCat("ImageLimits.max_pixels is ", max_pixels,
                                                   ", must be 1..", kOpenCvMaxPixels,
                                                   " (2^30, OpenCV's own cap)"));
  }
  if (max_side < 1 || max_side > kOpenCvMaxSide) {
    return absl::InvalidArgumentError(absl::StrCat("ImageLimits.max_side is ", max_side,
                                                   ", must be 1..", kOpenCvMaxSide,
                                                   " (2^20, OpenCV's own cap)"));
  }
  if (max_bytes < 1 || max_bytes > static_cast<size_t>(INT_MAX)) {
    return absl::InvalidArgumentError(
        absl::StrCat("ImageLimits.max_bytes is ", max_bytes, ", must be 1..", INT_MAX));
  }
  return absl::OkStatus();
}

namespace {

// InspectImage; for a JPEG also where its frame header ends (else 0), for DecodeChecked.
absl::StatusOr<ImageInfo> Inspect(std::string_view bytes, const ImageLimits& limits,
                                  size_t* jpeg_after_sof) {
  // Checked per call because the byte limit also keeps the size within the int that
  // cv::imdecode's buffer takes; four comparisons.
  if (absl::Status s = limits.Validate(); !s.ok()) {
    return absl::InternalError(absl::StrCat("invalid ImageLimits: ", s.message()));
  }
  if (bytes.empty()) return absl::InvalidArgumentError("image is empty");
  if (bytes.size() > limits.max_bytes) {
    return absl::InvalidArgumentError(
        absl::StrCat("image is ", bytes.size(), " bytes, limit is ", limits.max_bytes, " bytes"));
  }
  absl::StatusOr<ImageInfo> info;
  if (bytes.size() >= 2 && Byte(bytes, 0) == 0xFF && Byte(bytes, 1) == kSoi) {
    absl::StatusOr<JpegHeader> header = ParseJpegHeader(bytes);
    if (!header.ok()) return header.status();
    info = std::move(header->info);
    *jpeg_after_sof = header->after_sof;
  } else if (bytes.substr(0, kPngSignature.size()) == kPngSignature) {
    info = ParsePngHeader(bytes);
    if (!info.ok()) return info.status();
  } else {
    return absl::InvalidArgumentError(
        absl::StrCat("image is neither JPEG nor PNG (first bytes ", FirstBytesHex(bytes), ")"));
  }
  const int64_t pixels = int64_t{info->width} * info->height;
  if (pixels > limits.max_pixels) {
    return absl::InvalidArgumentError(
        absl::StrFormat("%s is %s (%.1f MP), limit is %.1f MP", FormatName(*info), Size(*info),
                        pixels / 1e6, static_cast<double>(limits.max_pixels) / 1e6));
  }
  if (std::max(info->width, info->height) > limits.max_side) {
    return absl::InvalidArgumentError(
        absl::StrCat(FormatName(*info), " is ", Size(*info), ", side limit is ", limits.max_side));
  }
  return info;
}

}  // namespace

absl::StatusOr<ImageInfo> InspectImage(std::string_view bytes, const ImageLimits& limits) {
  size_t jpeg_after_sof = 0;
  return Inspect(bytes, limits, &jpeg_after_sof);
}

absl::StatusOr<cv::Mat> DecodeChecked(std::string_view bytes, const ImageLimits& limits,
                                      int flags) {
  size_t jpeg_after_sof = 0;
  absl::StatusOr<ImageInfo> info = Inspect(bytes, limits, &jpeg_after_sof);
  if (!info.ok()) return info.status();
  const std::string what = absl::StrCat(FormatName(*info), " of ", Size(*info));
  if (info->format == "jpeg") {
    absl::StatusOr<size_t> scan_data = FindJpegScanData(bytes, jpeg_after_sof);
    if (!scan_data.ok()) return scan_data.status();
    if (!HasEoiAfter(bytes, *scan_data)) {
      return absl::InvalidArgumentError(
          absl::StrCat(what, " is truncated: no end-of-image marker (FF D9) after its scan data (",
                       bytes.size(), " bytes)"));
    }
  }

  cv::Mat image;
  // JPEG into BGR or grey: TurboJPEG, which refuses corrupt data (jpeg_decode.h). CMYK and the
  // other modes go to cv::imdecode.
  const int mode = flags & ~cv::IMREAD_IGNORE_ORIENTATION;
  if (info->format == "jpeg" && flags != cv::IMREAD_UNCHANGED &&
      (mode == cv::IMREAD_COLOR || mode == cv::IMREAD_GRAYSCALE)) {
    absl::StatusOr<cv::Mat> turbo = DecodeJpegTurbo(
        bytes, mode == cv::IMREAD_GRAYSCALE, (flags & cv::IMREAD_IGNORE_ORIENTATION) == 0, what);
    if (turbo.ok()) {
      image = *std::move(turbo);
    } else if (turbo.status().code() != absl::StatusCode::kUnimplemented) {
      return turbo.status();
    }
  }
  if (image.empty()) {
    try {
      // imdecode only reads the buffer; OpenCV has no const Mat constructor over foreign
      // data. JPEG and PNG are decoded from memory, without the temporary file other formats
      // get.
      const cv::Mat buffer(1, static_cast<int>(bytes.size()), CV_8UC1,
                           const_cast<char*>(bytes.data()));
      image = cv::imdecode(buffer, flags);
    } catch (const cv::Exception& e) {
      return absl::InvalidArgumentError(absl::StrCat("cannot decode ", what, ": ", e.err));
    } catch (const std::bad_alloc&) {
      return absl::ResourceExhaustedError(absl::StrCat("out of memory decoding ", what));
    }
  }
  if (image.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat("cannot decode ", what, ": truncated or corrupt"));
  }

  // The sizes OpenCV may legitimately produce: IMREAD_REDUCED_* divides by 2, 4 or 8 (libjpeg
  // rounds up, the resize for PNG rounds down), and an EXIF orientation may transpose, unless
  // IMREAD_IGNORE_ORIENTATION is set (IMREAD_UNCHANGED == -1 has that bit set too).
  int denom = 1;
  if (flags != cv::IMREAD_UNCHANGED) {
    if (flags & cv::IMREAD_REDUCED_GRAYSCALE_2) {
      denom = 2;
    } else if (flags & cv::IMREAD_REDUCED_GRAYSCALE_4) {
      denom = 4;
    } else if (flags & cv::IMREAD_REDUCED_GRAYSCALE_8) {
      denom = 8;
    }
  }
  const auto side_ok = [denom](int decoded, int header) {
    return decoded == header / denom || decoded == (header + denom - 1) / denom;
  };
  const bool may_transpose = (flags & cv::IMREAD_IGNORE_ORIENTATION) == 0;
  const bool size_ok =
      (side_ok(image.cols, info->width) && side_ok(image.rows, info->height)) ||
      (may_transpose && side_ok(image.cols, info->height) && side_ok(image.rows, info->width));
  if (!size_ok) {
    return absl::InvalidArgumentError(absl::StrCat("image is truncated or corrupt: header says ",
                                                   what, ", decoder produced ", image.cols, "x",
                                                   image.rows));
  }
  return image;
}

std::string QuoteForLog(std::string_view s) { return Quote(s); }
std::string EscapeForLog(std::string_view s, int max_chars) { return Escape(s, max_chars, false); }

absl::Status CheckLabel(std::string_view label) {
  if (label.empty()) return absl::InvalidArgumentError("label is empty");
  if (label.size() > static_cast<size_t>(kMaxLabelBytes)) {
    return absl::InvalidArgumentError(absl::StrCat("label is ", label.size(), " bytes, limit is ",
                                                   kMaxLabelBytes, ": ", Quote(label)));
  }
  char32_t first = 0;
  char32_t last = 0;
  for (size_t pos = 0; pos < label.size();) {
    char32_t cp = 0;
    const int len = DecodeUtf8(label, pos, &cp);
    if (len == 0) {
      return absl::InvalidArgumentError(absl::StrCat("label is not valid UTF-8 (byte ",
                                                     Hex(Byte(label, pos)), " at offset ", pos,
                                                     "): ", Quote(label)));
    }
    if (IsControl(cp)) {
      return absl::InvalidArgumentError(absl::StrCat("label has control character ",
                                                     absl::StrFormat("U+%04X", uint32_t{cp}),
                                                     " at offset ", pos, ": ", Quote(label)));
    }
    if (IsInvisibleFormat(cp)) {
      return absl::InvalidArgumentError(absl::StrCat(
          "label has invisible format character ", absl::StrFormat("U+%04X", uint32_t{cp}),
          " (a bidirectional control or a zero-width character) at offset ", pos, ": ",
          Quote(label)));
    }
    if (pos == 0) first = cp;
    last = cp;
    pos += len;
  }
  if (IsWhitespace(first)) {
    return absl::InvalidArgumentError(absl::StrCat("label has leading whitespace: ", Quote(label)));
  }
  if (IsWhitespace(last)) {
    return absl::InvalidArgumentError(
        absl::StrCat("label has trailing whitespace: ", Quote(label)));
  }
  return absl::OkStatus();
}

absl::Status CheckSource(std::string_view source) {
  if (source.size() > static_cast<size_t>(kMaxSourceBytes)) {
    return absl::InvalidArgumentError(absl::StrCat("source is ", source.size(), " bytes, limit is ",
                                                   kMaxSourceBytes, ": ", Quote(source)));
  }
  for (size_t pos = 0; pos < source.size();) {
    char32_t cp = 0;
    const int len = DecodeUtf8(source, pos, &cp);
    if (len == 0 || IsControl(cp) || IsInvisibleFormat(cp)) {
      return absl::InvalidArgumentError(absl::StrCat(
          "source has ", len == 0 ? "invalid UTF-8" : "a control or invisible character",
          " at offset ", pos, ", must be printable text: ", Quote(source)));
    }
    pos += len;
  }
  return absl::OkStatus();
}

absl::Status CheckScope(const std::vector<std::string_view>& scope) {
  if (scope.size() > static_cast<size_t>(kMaxScopeLabels)) {
    return absl::InvalidArgumentError(
        absl::StrCat("scope has ", scope.size(), " labels, at most ", kMaxScopeLabels));
  }
  for (size_t i = 0; i < scope.size(); ++i) {
    if (absl::Status s = CheckLabel(scope[i]); !s.ok()) {
      return absl::InvalidArgumentError(absl::StrCat("scope[", i, "]: ", s.message()));
    }
  }
  return absl::OkStatus();
}

absl::Status CheckRequestId(std::string_view id) {
  return CheckAsciiId("request_id", id, 1, kMaxRequestIdBytes);
}

absl::Status CheckRobotId(std::string_view id) {
  return CheckAsciiId("robot_id", id, 0, kMaxRobotIdBytes);
}

absl::Status CheckTopN(int top_n) {
  if (top_n >= 0 && top_n <= kMaxTopN) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrCat("top_n is ", top_n, ", must be 1..", kMaxTopN,
                                                 " (0 = default ", kDefaultTopN, ")"));
}

absl::StatusOr<cv::Mat> DecodeMask(std::string_view png_bytes, int width, int height,
                                   const ImageLimits& limits) {
  if (width < 1 || height < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("mask requested for an image of ", width, "x", height));
  }
  if (png_bytes.size() >= 2 && Byte(png_bytes, 0) == 0xFF && Byte(png_bytes, 1) == kSoi) {
    return absl::InvalidArgumentError(
        "mask is a JPEG; send masks as PNG (JPEG compression blurs a mask's edges)");
  }
  absl::StatusOr<ImageInfo> info = InspectImage(png_bytes, limits);
  if (!info.ok()) {
    return absl::Status(info.status().code(), absl::StrCat("mask: ", info.status().message()));
  }
  if (info->width != width || info->height != height) {
    return absl::InvalidArgumentError(
        absl::StrCat("mask is ", Size(*info), ", must match the image's ", width, "x", height));
  }
  if (info->channels != 1 || info->bit_depth > 8) {
    return absl::InvalidArgumentError(
        absl::StrCat("mask has ", info->channels, " channel(s) of ", info->bit_depth,
                     " bits, must be single-channel grey of at most 8 bits"));
  }
  absl::StatusOr<cv::Mat> mask = DecodeChecked(png_bytes, limits, cv::IMREAD_UNCHANGED);
  if (!mask.ok()) {
    return absl::Status(mask.status().code(), absl::StrCat("mask: ", mask.status().message()));
  }
  // The header said grey of at most 8 bits, which OpenCV 4.6 decodes as CV_8UC1 (with or
  // without tRNS); checked again because the type is the PNG reader's choice, not this parse's.
  if (mask->type() != CV_8UC1) {
    return absl::InvalidArgumentError(absl::StrCat("mask decodes to ", mask->channels(),
                                                   " channel(s) of depth ", mask->depth(),
                                                   ", must be single-channel 8-bit"));
  }
  if (mask->cols != width || mask->rows != height) {
    return absl::InvalidArgumentError(absl::StrCat("mask decodes to ", mask->cols, "x", mask->rows,
                                                   ", must match the image's ", width, "x",
                                                   height));
  }
  return mask;
}

}  // namespace odu::server
