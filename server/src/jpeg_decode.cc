#include "jpeg_decode.h"

#include <turbojpeg.h>

#include <cstdint>
#include <memory>
#include <new>
#include <string>

#include "absl/strings/str_cat.h"

namespace odu::server {
namespace {

uint8_t At(std::string_view b, size_t i) { return static_cast<uint8_t>(b[i]); }

// A TIFF integer at `pos` of `tiff` in its byte order; false when out of bounds.
bool ReadTiff(std::string_view tiff, size_t pos, int bytes, bool little, uint32_t* out) {
  if (pos > tiff.size() || tiff.size() - pos < static_cast<size_t>(bytes)) return false;
  uint32_t v = 0;
  for (int i = 0; i < bytes; ++i) {
    const uint32_t byte = At(tiff, pos + i);
    v |= little ? byte << (8 * i) : byte << (8 * (bytes - 1 - i));
  }
  *out = v;
  return true;
}

std::optional<int> OrientationInTiff(std::string_view tiff) {
  if (tiff.size() < 8) return std::nullopt;
  bool little;
  if (tiff.substr(0, 4) == std::string_view("II\x2a\x00", 4)) {
    little = true;
  } else if (tiff.substr(0, 4) == std::string_view("MM\x00\x2a", 4)) {
    little = false;
  } else {
    return std::nullopt;
  }
  uint32_t ifd = 0, count = 0;
  if (!ReadTiff(tiff, 4, 4, little, &ifd) || !ReadTiff(tiff, ifd, 2, little, &count)) {
    return std::nullopt;
  }
  for (uint32_t i = 0; i < count && i < 1000; ++i) {
    const size_t entry = size_t{ifd} + 2 + 12 * size_t{i};
    uint32_t tag = 0, type = 0, value = 0;
    if (!ReadTiff(tiff, entry, 2, little, &tag) || !ReadTiff(tiff, entry + 2, 2, little, &type)) {
      return std::nullopt;
    }
    if (tag != 0x0112) continue;
    if (type != 3 || !ReadTiff(tiff, entry + 8, 2, little, &value)) return std::nullopt;  // SHORT
    if (value < 1 || value > 8) return std::nullopt;
    return static_cast<int>(value);
  }
  return std::nullopt;
}

struct TjDeleter {
  void operator()(void* h) const { tjDestroy(h); }
};

}  // namespace

std::optional<int> JpegExifOrientation(std::string_view b) {
  if (b.size() < 4 || At(b, 0) != 0xFF || At(b, 1) != 0xD8) return std::nullopt;
  size_t pos = 2;
  while (pos + 4 <= b.size()) {
    if (At(b, pos) != 0xFF) return std::nullopt;
    const uint8_t marker = At(b, pos + 1);
    if (marker == 0xFF) {  // fill byte
      ++pos;
      continue;
    }
    if (marker == 0xDA || marker == 0xD9) return std::nullopt;   // scan or end: no Exif before
    if (marker == 0x01 || (marker >= 0xD0 && marker <= 0xD7)) {  // standalone markers
      pos += 2;
      continue;
    }
    const size_t length = (size_t{At(b, pos + 2)} << 8) | At(b, pos + 3);
    if (length < 2 || pos + 2 + length > b.size()) return std::nullopt;
    if (marker == 0xE1 && length >= 2 + 6 + 8 &&
        b.substr(pos + 4, 6) == std::string_view("Exif\0\0", 6)) {
      return OrientationInTiff(b.substr(pos + 10, length - 8));
    }
    pos += 2 + length;
  }
  return std::nullopt;
}

cv::Mat ApplyExifOrientation(const cv::Mat& image, int orientation) {
  cv::Mat out;
  switch (orientation) {
    case 2:
      cv::flip(image, out, 1);
      return out;
    case 3:
      cv::rotate(image, out, cv::ROTATE_180);
      return out;
    case 4:
      cv::flip(image, out, 0);
      return out;
    case 5:
      cv::transpose(image, out);
      return out;
    case 6:
      cv::rotate(image, out, cv::ROTATE_90_CLOCKWISE);
      return out;
    case 7:
      cv::transpose(image, out);
      cv::rotate(out, out, cv::ROTATE_180);
      return out;
    case 8:
      cv::rotate(image, out, cv::ROTATE_90_COUNTERCLOCKWISE);
      return out;
    default:
      return image;
  }
}

absl::StatusOr<cv::Mat> DecodeJpegTurbo(std::string_view bytes, bool grey, bool apply_orientation,
                                        std::string_view what) {
  std::unique_ptr<void, TjDeleter> tj(tjInitDecompress());
  if (tj == nullptr) return absl::ResourceExhaustedError("cannot start the JPEG decoder");
  const auto* data = reinterpret_cast<const unsigned char*>(bytes.data());
  const auto size = static_cast<unsigned long>(bytes.size());  // NOLINT(google-runtime-int)
  int width = 0, height = 0, subsampling = 0, colorspace = 0;
  if (tjDecompressHeader3(tj.get(), data, size, &width, &height, &subsampling, &colorspace) != 0) {
    return absl::InvalidArgumentError(absl::StrCat("cannot decode ",
                                                   absl::string_view(what.data(), what.size()),
                                                   ": ", tjGetErrorStr2(tj.get())));
  }
  if (colorspace == TJCS_CMYK || colorspace == TJCS_YCCK) {
    return absl::UnimplementedError(absl::StrCat(absl::string_view(what.data(), what.size()),
                                                 " is CMYK: not decoded by TurboJPEG"));
  }
  cv::Mat image;
  try {
    image.create(height, width, grey ? CV_8UC1 : CV_8UC3);
  } catch (const cv::Exception&) {
    return absl::ResourceExhaustedError(
        absl::StrCat("out of memory decoding ", absl::string_view(what.data(), what.size())));
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError(
        absl::StrCat("out of memory decoding ", absl::string_view(what.data(), what.size())));
  }
  if (tjDecompress2(tj.get(), data, size, image.data, width, static_cast<int>(image.step[0]),
                    height, grey ? TJPF_GRAY : TJPF_BGR,
                    TJFLAG_STOPONWARNING | TJFLAG_LIMITSCANS) != 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "corrupt ", absl::string_view(what.data(), what.size()), ": ", tjGetErrorStr2(tj.get())));
  }
  if (apply_orientation) {
    if (std::optional<int> o = JpegExifOrientation(bytes); o && *o != 1) {
      return ApplyExifOrientation(image, *o);
    }
  }
  return image;
}

}  // namespace odu::server
