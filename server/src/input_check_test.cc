#include "input_check.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <sys/resource.h>

#include <climits>
#include <cstdint>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace odu::server {
namespace {

using ::testing::HasSubstr;
using ::testing::Not;

cv::Mat RandomTexture(int width, int height, int type, uint64_t seed = 1) {
  cv::Mat image(height, width, type);
  cv::RNG rng(seed);
  rng.fill(image, cv::RNG::UNIFORM, 0, 256);
  return image;
}

std::string Encode(const cv::Mat& image, const std::string& ext,
                   const std::vector<int>& params = {}) {
  std::vector<uchar> buffer;
  EXPECT_TRUE(cv::imencode(ext, image, buffer, params));
  return std::string(buffer.begin(), buffer.end());
}

std::string ColourJpeg(const std::vector<int>& params = {}) {
  return Encode(RandomTexture(640, 480, CV_8UC3), ".jpg", params);
}

// Offset of the first marker segment FF `marker` in an encoder's output (which has no fill
// bytes), or npos. Walks the segments rather than searching, since table data can hold any
// byte pair.
size_t FindSegment(const std::string& jpeg, uint8_t marker) {
  size_t pos = 2;
  while (pos + 4 <= jpeg.size() && static_cast<uint8_t>(jpeg[pos]) == 0xFF) {
    const auto m = static_cast<uint8_t>(jpeg[pos + 1]);
    if (m == marker) return pos;
    if (m == 0xDA) break;  // entropy-coded data follows
    pos += 2 + ((static_cast<uint8_t>(jpeg[pos + 2]) << 8) | static_cast<uint8_t>(jpeg[pos + 3]));
  }
  return std::string::npos;
}

void PutU16(std::string& s, size_t pos, int v) {
  s[pos] = static_cast<char>(v >> 8);
  s[pos + 1] = static_cast<char>(v & 0xFF);
}

void PutU32(std::string& s, size_t pos, uint32_t v) {
  for (int i = 0; i < 4; ++i) s[pos + i] = static_cast<char>(v >> (24 - 8 * i));
}

// A small, valid grey JPEG whose frame header is patched to announce width x height.
std::string JpegAnnouncing(int width, int height) {
  std::string jpeg = Encode(RandomTexture(8, 8, CV_8UC1), ".jpg");
  const size_t sof = FindSegment(jpeg, 0xC0);
  EXPECT_NE(sof, std::string::npos);
  PutU16(jpeg, sof + 5, height);  // FF C0, length (2), precision (1), then Y, X
  PutU16(jpeg, sof + 7, width);
  return jpeg;
}

// A marker segment FF `marker` with `payload`.
std::string Segment(uint8_t marker, const std::string& payload) {
  std::string s = {'\xFF', static_cast<char>(marker), 0, 0};
  PutU16(s, 2, static_cast<int>(payload.size() + 2));
  return s + payload;
}

// An APP1 EXIF segment holding only orientation `orientation` (TIFF tag 0x0112).
std::string ExifOrientation(int orientation) {
  std::string tiff("Exif\0\0II*\0\x08\0\0\0", 14);
  tiff += std::string("\x01\0", 2);                                // one entry
  tiff += std::string("\x12\x01\x03\0\x01\0\0\0", 8);              // tag, SHORT, count 1
  tiff += std::string({static_cast<char>(orientation), 0, 0, 0});  // value
  tiff += std::string(4, '\0');                                    // no next IFD
  return Segment(0xE1, tiff);
}

long PeakRssKb() {
  rusage usage{};
  getrusage(RUSAGE_SELF, &usage);
  return usage.ru_maxrss;
}

// --- ImageLimits -------------------------------------------------------------------------

TEST(ImageLimitsTest, DefaultsAreValid) { EXPECT_TRUE(ImageLimits().Validate().ok()); }

TEST(ImageLimitsTest, RefusesLimitsOutsideOpenCvsOwn) {
  ImageLimits limits;
  limits.max_pixels = 0;
  EXPECT_THAT(limits.Validate().message(), HasSubstr("max_pixels is 0"));
  limits = ImageLimits();
  limits.max_pixels = int64_t{1} << 31;
  EXPECT_EQ(limits.Validate().code(), absl::StatusCode::kInvalidArgument);
  limits = ImageLimits();
  limits.max_side = (1 << 20) + 1;
  EXPECT_THAT(limits.Validate().message(), HasSubstr("max_side is 1048577"));
  limits = ImageLimits();
  limits.max_bytes = size_t{INT_MAX} + 1;
  EXPECT_THAT(limits.Validate().message(), HasSubstr("max_bytes is 2147483648"));
}

TEST(InspectImageTest, InvalidLimitsAreAnInternalError) {
  ImageLimits limits;
  limits.max_side = 0;
  EXPECT_EQ(InspectImage(ColourJpeg(), limits).status().code(), absl::StatusCode::kInternal);
}

// --- Valid images --------------------------------------------------------------------------

TEST(InspectImageTest, ReadsJpegHeader) {
  absl::StatusOr<ImageInfo> info = InspectImage(ColourJpeg(), ImageLimits());
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->format, "jpeg");
  EXPECT_EQ(info->width, 640);
  EXPECT_EQ(info->height, 480);
  EXPECT_EQ(info->channels, 3);
  EXPECT_EQ(info->bit_depth, 8);

  info = InspectImage(Encode(RandomTexture(33, 17, CV_8UC1), ".jpg"), ImageLimits());
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->width, 33);
  EXPECT_EQ(info->height, 17);
  EXPECT_EQ(info->channels, 1);
}

TEST(InspectImageTest, ReadsPngHeader) {
  absl::StatusOr<ImageInfo> info =
      InspectImage(Encode(RandomTexture(641, 479, CV_8UC3), ".png"), ImageLimits());
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->format, "png");
  EXPECT_EQ(info->width, 641);
  EXPECT_EQ(info->height, 479);
  EXPECT_EQ(info->channels, 3);
  EXPECT_EQ(info->bit_depth, 8);

  info = InspectImage(Encode(RandomTexture(20, 10, CV_8UC4), ".png"), ImageLimits());
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->channels, 4);
  info = InspectImage(Encode(RandomTexture(20, 10, CV_16UC1), ".png"), ImageLimits());
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->channels, 1);
  EXPECT_EQ(info->bit_depth, 16);
}

TEST(DecodeCheckedTest, DecodesJpegAndPng) {
  absl::StatusOr<cv::Mat> jpeg = DecodeChecked(ColourJpeg(), ImageLimits());
  ASSERT_TRUE(jpeg.ok()) << jpeg.status();
  EXPECT_EQ(jpeg->cols, 640);
  EXPECT_EQ(jpeg->rows, 480);
  EXPECT_EQ(jpeg->type(), CV_8UC3);

  const cv::Mat original = RandomTexture(641, 479, CV_8UC3);
  absl::StatusOr<cv::Mat> png = DecodeChecked(Encode(original, ".png"), ImageLimits());
  ASSERT_TRUE(png.ok()) << png.status();
  ASSERT_EQ(png->size(), original.size());
  EXPECT_EQ(cv::norm(*png, original, cv::NORM_INF), 0);  // lossless

  absl::StatusOr<cv::Mat> grey =
      DecodeChecked(Encode(original, ".png"), ImageLimits(), cv::IMREAD_GRAYSCALE);
  ASSERT_TRUE(grey.ok()) << grey.status();
  EXPECT_EQ(grey->type(), CV_8UC1);
}

TEST(DecodeCheckedTest, AcceptsReducedDecodes) {
  // libjpeg rounds the reduced size up (161x120), OpenCV's resize for PNG down (160x119).
  const cv::Mat original = RandomTexture(641, 479, CV_8UC3);
  for (const std::string ext : {".jpg", ".png"}) {
    absl::StatusOr<cv::Mat> reduced =
        DecodeChecked(Encode(original, ext), ImageLimits(), cv::IMREAD_REDUCED_COLOR_4);
    ASSERT_TRUE(reduced.ok()) << ext << ": " << reduced.status();
    EXPECT_NEAR(reduced->cols, 160, 1) << ext;
    EXPECT_NEAR(reduced->rows, 120, 1) << ext;
  }
}

TEST(DecodeCheckedTest, AcceptsCameraJpegRotatedByExif) {
  // Phones store portrait photos landscape with EXIF orientation 6; OpenCV rotates them.
  const std::string jpeg = ColourJpeg();
  const std::string camera = jpeg.substr(0, 2) + ExifOrientation(6) + jpeg.substr(2);
  absl::StatusOr<cv::Mat> rotated = DecodeChecked(camera, ImageLimits());
  ASSERT_TRUE(rotated.ok()) << rotated.status();
  EXPECT_EQ(rotated->cols, 480);
  EXPECT_EQ(rotated->rows, 640);
  absl::StatusOr<cv::Mat> as_stored =
      DecodeChecked(camera, ImageLimits(), cv::IMREAD_COLOR | cv::IMREAD_IGNORE_ORIENTATION);
  ASSERT_TRUE(as_stored.ok()) << as_stored.status();
  EXPECT_EQ(as_stored->cols, 640);
}

TEST(InspectImageTest, SkipsAppAndCommentSegmentsAndFillBytes) {
  const std::string jpeg = ColourJpeg();
  // A naive search for FF C0 would find this fake 1x1 frame header inside an APP1 payload.
  const std::string fake_sof("\xFF\xC0\x00\x0B\x08\x00\x01\x00\x01\x01\x01\x11\x00", 13);
  const std::string decorated = jpeg.substr(0, 2) + Segment(0xE1, "XMP " + fake_sof) +
                                "\xFF\xFF" +  // fill bytes before the next marker
                                Segment(0xFE, "made by a test") +
                                Segment(0xED, std::string(300, '\xFF')) + jpeg.substr(2);
  absl::StatusOr<ImageInfo> info = InspectImage(decorated, ImageLimits());
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->width, 640);
  EXPECT_EQ(info->height, 480);
  absl::StatusOr<cv::Mat> image = DecodeChecked(decorated, ImageLimits());
  ASSERT_TRUE(image.ok()) << image.status();
  EXPECT_EQ(image->cols, 640);
}

TEST(InspectImageTest, ReadsProgressiveJpeg) {
  const std::string jpeg = ColourJpeg({cv::IMWRITE_JPEG_PROGRESSIVE, 1});
  ASSERT_NE(FindSegment(jpeg, 0xC2), std::string::npos) << "expected an SOF2 frame header";
  absl::StatusOr<ImageInfo> info = InspectImage(jpeg, ImageLimits());
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->width, 640);
  EXPECT_EQ(info->height, 480);
  absl::StatusOr<cv::Mat> image = DecodeChecked(jpeg, ImageLimits());
  ASSERT_TRUE(image.ok()) << image.status();
  EXPECT_EQ(image->rows, 480);
}

TEST(DecodeCheckedTest, AcceptsDataAfterEndOfImage) {
  // Camera trailers and MPF second images follow the EOI marker.
  const std::string jpeg = ColourJpeg();
  const std::string trailer = "MAKERNOTE" + std::string(4096, '\x55');
  absl::StatusOr<cv::Mat> image = DecodeChecked(jpeg + trailer, ImageLimits());
  ASSERT_TRUE(image.ok()) << image.status();
  EXPECT_EQ(image->cols, 640);
}

// --- Image bombs ---------------------------------------------------------------------------

TEST(InspectImageTest, RefusesJpegBomb) {
  const std::string bomb = JpegAnnouncing(30000, 30000);
  EXPECT_LT(bomb.size(), 1000u);
  absl::StatusOr<ImageInfo> info = InspectImage(bomb, ImageLimits());
  EXPECT_EQ(info.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(info.status().message(), "JPEG is 30000x30000 (900.0 MP), limit is 40.0 MP");
}

TEST(DecodeCheckedTest, RefusesJpegBombWithoutAllocating) {
  const std::string bomb = JpegAnnouncing(30000, 30000);
  // Unchecked, cv::imdecode allocates and fills 30000 x 30000 x 3 bytes = 2.7 GB for it.
  const long peak_before_kb = PeakRssKb();
  absl::StatusOr<cv::Mat> image = DecodeChecked(bomb, ImageLimits());
  const long peak_after_kb = PeakRssKb();
  EXPECT_EQ(image.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(image.status().message(), HasSubstr("30000x30000"));
  EXPECT_LE(peak_after_kb - peak_before_kb, 10 * 1024);
}

TEST(InspectImageTest, RefusesLongSide) {
  absl::StatusOr<ImageInfo> info = InspectImage(JpegAnnouncing(13000, 100), ImageLimits());
  EXPECT_EQ(info.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(info.status().message(), "JPEG is 13000x100, side limit is 12000");
}

TEST(InspectImageTest, RefusesPngBomb) {
  std::string png = Encode(RandomTexture(8, 8, CV_8UC1), ".png");
  PutU32(png, 16, 100000);  // IHDR width
  PutU32(png, 20, 1);       // IHDR height
  absl::StatusOr<ImageInfo> info = InspectImage(png, ImageLimits());
  EXPECT_EQ(info.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(info.status().message(), "PNG is 100000x1, side limit is 12000");
  EXPECT_EQ(DecodeChecked(png, ImageLimits()).status().message(),
            "PNG is 100000x1, side limit is 12000");
}

TEST(InspectImageTest, RefusesTooManyBytes) {
  ImageLimits limits;
  limits.max_bytes = 1000;
  const std::string jpeg = ColourJpeg();
  absl::StatusOr<ImageInfo> info = InspectImage(jpeg, limits);
  EXPECT_EQ(info.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(info.status().message(),
            "image is " + std::to_string(jpeg.size()) + " bytes, limit is 1000 bytes");
}

// --- Broken images -------------------------------------------------------------------------

TEST(DecodeCheckedTest, RefusesTruncatedJpeg) {
  const std::string jpeg = ColourJpeg();
  const std::string truncated = jpeg.substr(0, jpeg.size() * 6 / 10);
  // The header is intact: only the decode, where libjpeg would fill the rest with grey, fails.
  EXPECT_TRUE(InspectImage(truncated, ImageLimits()).ok());
  absl::StatusOr<cv::Mat> image = DecodeChecked(truncated, ImageLimits());
  EXPECT_EQ(image.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(image.status().message(), HasSubstr("JPEG of 640x480 is truncated"));

  // Progressive: the first scans are complete, later ones are missing.
  const std::string progressive = ColourJpeg({cv::IMWRITE_JPEG_PROGRESSIVE, 1});
  EXPECT_EQ(DecodeChecked(progressive.substr(0, progressive.size() * 6 / 10), ImageLimits())
                .status()
                .code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(DecodeCheckedTest, EoiOfAnExifThumbnailDoesNotHideTruncation) {
  const std::string jpeg = ColourJpeg();
  const std::string thumbnail = Encode(RandomTexture(16, 16, CV_8UC3), ".jpg");
  const std::string with_thumbnail =
      jpeg.substr(0, 2) + Segment(0xE1, std::string("Exif\0\0", 6) + thumbnail) + jpeg.substr(2);
  EXPECT_TRUE(DecodeChecked(with_thumbnail, ImageLimits()).ok());
  EXPECT_EQ(DecodeChecked(with_thumbnail.substr(0, with_thumbnail.size() - 1000), ImageLimits())
                .status()
                .code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(InspectImageTest, RefusesTruncatedJpegHeader) {
  const std::string jpeg = ColourJpeg();
  for (size_t size : {2, 3, 4, 30, 100}) {
    absl::StatusOr<ImageInfo> info = InspectImage(jpeg.substr(0, size), ImageLimits());
    EXPECT_EQ(info.status().code(), absl::StatusCode::kInvalidArgument) << size;
    EXPECT_THAT(info.status().message(), HasSubstr("truncated")) << size;
  }
}

TEST(InspectImageTest, RefusesJpegWithoutFrameHeader) {
  const std::string jpeg = ColourJpeg();
  const size_t sof = FindSegment(jpeg, 0xC0);
  ASSERT_NE(sof, std::string::npos);
  std::string no_sof = jpeg;
  no_sof[sof + 1] = '\xE5';  // the frame header becomes an APP5 segment
  EXPECT_THAT(InspectImage(no_sof, ImageLimits()).status().message(),
              HasSubstr("no frame header (SOF) before its first scan"));
  EXPECT_THAT(InspectImage(std::string("\xFF\xD8\xFF\xD9", 4), ImageLimits()).status().message(),
              HasSubstr("no frame header"));
}

TEST(InspectImageTest, RefusesZeroSize) {
  absl::StatusOr<ImageInfo> info = InspectImage(JpegAnnouncing(0, 100), ImageLimits());
  EXPECT_EQ(info.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(info.status().message(), HasSubstr("0x100"));
  std::string png = Encode(RandomTexture(8, 8, CV_8UC1), ".png");
  PutU32(png, 20, 0);
  EXPECT_THAT(InspectImage(png, ImageLimits()).status().message(), HasSubstr("8x0"));
}

TEST(DecodeCheckedTest, RefusesTruncatedPng) {
  const std::string png = Encode(RandomTexture(640, 480, CV_8UC3), ".png");
  for (size_t size : {png.size() * 6 / 10, png.size() - 12 /* no IEND */}) {
    absl::StatusOr<cv::Mat> image = DecodeChecked(png.substr(0, size), ImageLimits());
    EXPECT_EQ(image.status().code(), absl::StatusCode::kInvalidArgument) << size;
    EXPECT_EQ(image.status().message(), "cannot decode PNG of 640x480: truncated or corrupt")
        << size;
  }
  EXPECT_THAT(InspectImage(png.substr(0, 20), ImageLimits()).status().message(),
              HasSubstr("PNG header is truncated"));
}

TEST(InspectImageTest, RefusesBadPngHeader) {
  const std::string png = Encode(RandomTexture(8, 8, CV_8UC3), ".png");
  std::string bad_depth = png;
  bad_depth[24] = 4;  // RGB (colour type 2) allows 8 and 16 bits only
  EXPECT_THAT(InspectImage(bad_depth, ImageLimits()).status().message(),
              HasSubstr("bit depth 4 is not allowed with colour type 2"));
  std::string bad_type = png;
  bad_type[25] = 5;
  EXPECT_THAT(InspectImage(bad_type, ImageLimits()).status().message(),
              HasSubstr("colour type is 5"));
  std::string bad_chunk = png;
  bad_chunk[12] = 'X';
  EXPECT_THAT(InspectImage(bad_chunk, ImageLimits()).status().message(),
              HasSubstr("not a 13-byte IHDR"));
}

TEST(InspectImageTest, RefusesGarbage) {
  std::string gif = "GIF89a";
  gif += std::string(100, '\x07');
  absl::StatusOr<ImageInfo> info = InspectImage(gif, ImageLimits());
  EXPECT_EQ(info.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(info.status().message(),
            "image is neither JPEG nor PNG (first bytes 47 49 46 38 39 61 07 07)");
  EXPECT_EQ(InspectImage("x", ImageLimits()).status().message(),
            "image is neither JPEG nor PNG (first bytes 78)");

  // A JPEG start followed by noise: no marker where one must be.
  std::string noise(2000, '\0');
  cv::RNG rng(7);
  for (char& c : noise) c = static_cast<char>(rng.uniform(0, 255));  // 255 excluded: never FF
  const std::string fake = std::string("\xFF\xD8", 2) + noise;
  EXPECT_THAT(InspectImage(fake, ImageLimits()).status().message(),
              HasSubstr("expected a marker at byte 2"));
  EXPECT_EQ(DecodeChecked(fake, ImageLimits()).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(InspectImageTest, RefusesEmpty) {
  EXPECT_EQ(InspectImage("", ImageLimits()).status(), absl::InvalidArgumentError("image is empty"));
  EXPECT_EQ(DecodeChecked("", ImageLimits()).status(),
            absl::InvalidArgumentError("image is empty"));
}

TEST(DecodeCheckedTest, RefusesCorruptScanData) {
  // A valid header and EOI around entropy data that libjpeg cannot use at all.
  std::string jpeg = Encode(RandomTexture(64, 64, CV_8UC3), ".jpg");
  const size_t sos = FindSegment(jpeg, 0xDA);
  ASSERT_NE(sos, std::string::npos);
  std::string corrupt = jpeg;
  corrupt[sos + 5] = '\x7F';  // the scan's first component id: no such component
  absl::StatusOr<cv::Mat> image = DecodeChecked(corrupt, ImageLimits());
  EXPECT_EQ(image.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(image.status().message(), HasSubstr("JPEG of 64x64"));
}

// TurboJPEG decodes what cv::imdecode decodes, pixel for pixel (both are libjpeg-turbo), with
// the same EXIF rotations.
TEST(DecodeCheckedTest, JpegPixelsAreCvImdecodesWithEveryExifOrientation) {
  const std::string jpeg = Encode(RandomTexture(160, 96, CV_8UC3, 5), ".jpg");
  for (int orientation = 1; orientation <= 8; ++orientation) {
    const std::string camera = jpeg.substr(0, 2) + ExifOrientation(orientation) + jpeg.substr(2);
    for (int flags : {int{cv::IMREAD_COLOR}, int{cv::IMREAD_GRAYSCALE},
                      cv::IMREAD_COLOR | cv::IMREAD_IGNORE_ORIENTATION}) {
      absl::StatusOr<cv::Mat> ours = DecodeChecked(camera, ImageLimits(), flags);
      ASSERT_TRUE(ours.ok()) << ours.status();
      const cv::Mat theirs = cv::imdecode(
          cv::Mat(1, static_cast<int>(camera.size()), CV_8UC1, const_cast<char*>(camera.data())),
          flags);
      ASSERT_EQ(ours->size(), theirs.size()) << "orientation " << orientation << " flags " << flags;
      ASSERT_EQ(ours->type(), theirs.type());
      EXPECT_EQ(cv::norm(*ours, theirs, cv::NORM_INF), 0)
          << "orientation " << orientation << " flags " << flags;
    }
  }
}

// What cv::imdecode decodes past and hands back with grey rows: a scan cut short with an EOI
// appended (the FF D9 check alone passes it), and scan data with a marker in the middle.
TEST(DecodeCheckedTest, RefusesCorruptDataThatLibjpegOnlyWarnsAbout) {
  const std::string jpeg = ColourJpeg();
  const std::string cut = jpeg.substr(0, jpeg.size() * 6 / 10) + "\xFF\xD9";
  const size_t sos = FindSegment(jpeg, 0xDA);
  ASSERT_NE(sos, std::string::npos);
  std::string marker_inside = jpeg;
  const size_t middle = sos + (jpeg.size() - sos) / 2;
  marker_inside[middle] = '\xFF';
  marker_inside[middle + 1] = '\xD3';  // RST3 where no restart interval was declared
  for (const std::string& bad : {cut, marker_inside}) {
    const cv::Mat opencv = cv::imdecode(
        cv::Mat(1, static_cast<int>(bad.size()), CV_8UC1, const_cast<char*>(bad.data())),
        cv::IMREAD_COLOR);
    EXPECT_FALSE(opencv.empty()) << "cv::imdecode refuses this one itself";
    absl::StatusOr<cv::Mat> image = DecodeChecked(bad, ImageLimits());
    EXPECT_EQ(image.status().code(), absl::StatusCode::kInvalidArgument) << image.status();
    EXPECT_THAT(image.status().message(), HasSubstr("corrupt JPEG of 640x480"));
  }
}

// --- Labels and ids --------------------------------------------------------------------------

TEST(CheckLabelTest, AcceptsLabels) {
  for (const std::string label :
       {"a", "Milk", "Müsli Kölln 500 g", "日本茶 500ml", "Kaffee \"Krönung\"", "emoji 🍫"}) {
    EXPECT_TRUE(CheckLabel(label).ok()) << label << ": " << CheckLabel(label);
  }
  EXPECT_TRUE(CheckLabel(std::string(200, 'x')).ok());
}

TEST(CheckLabelTest, RefusesEmptyAndLong) {
  EXPECT_EQ(CheckLabel("").code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(CheckLabel("").message(), "label is empty");
  const absl::Status long_label = CheckLabel(std::string(201, 'x'));
  EXPECT_EQ(long_label.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(long_label.message(),
            "label is 201 bytes, limit is 200: \"" + std::string(64, 'x') + "...\"");
}

TEST(CheckLabelTest, RefusesControlCharacters) {
  const absl::Status s = CheckLabel(
      "\x01"
      "abc");
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(s.message(), "label has control character U+0001 at offset 0: \"\\x01abc\"");
  EXPECT_THAT(CheckLabel("a\tb").message(), HasSubstr("U+0009"));
  EXPECT_THAT(CheckLabel("ab\x7F").message(), HasSubstr("U+007F"));
  EXPECT_THAT(CheckLabel("ab\xC2\x85").message(),
              HasSubstr("U+0085 at offset 2: \"ab\\xC2\\x85\""));
  EXPECT_THAT(CheckLabel(std::string("a\0b", 3)).message(), HasSubstr("U+0000"));
}

TEST(CheckLabelTest, RefusesInvalidUtf8) {
  const absl::Status s = CheckLabel("\xC3\x28");
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(s.message(), "label is not valid UTF-8 (byte 0xC3 at offset 0): \"\\xC3(\"");
  for (const std::string bad : {"\xC0\xAF",          // overlong '/'
                                "\xE0\x80\xAF",      // overlong '/'
                                "\xED\xA0\x80",      // surrogate U+D800
                                "\xF4\x90\x80\x80",  // U+110000
                                "abc\xE2\x82",       // cut short
                                "\x80"
                                "abc",
                                "\xFF"}) {
    EXPECT_THAT(CheckLabel(bad).message(), HasSubstr("not valid UTF-8")) << bad;
  }
}

TEST(CheckLabelTest, RefusesSurroundingWhitespace) {
  EXPECT_EQ(CheckLabel(" Milk").message(), "label has leading whitespace: \" Milk\"");
  EXPECT_EQ(CheckLabel("Milk ").message(), "label has trailing whitespace: \"Milk \"");
  EXPECT_THAT(CheckLabel("\xC2\xA0Milk").message(), HasSubstr("leading"));       // NBSP
  EXPECT_THAT(CheckLabel("Milk\xE3\x80\x80").message(), HasSubstr("trailing"));  // U+3000
  EXPECT_THAT(CheckLabel(" ").message(), HasSubstr("leading"));
}

TEST(CheckLabelTest, QuotesSafely) {
  const std::string long_label = "\"\\" + std::string(300, '\x02');
  const std::string message(CheckLabel(long_label).message());
  EXPECT_THAT(message, HasSubstr("\"\\\"\\\\\\x02\\x02"));
  EXPECT_LT(message.size(), 400u);
  for (char c : message) EXPECT_GE(static_cast<unsigned char>(c), 0x20);
}

TEST(CheckLabelTest, RefusesBidiControlsAndZeroWidthCharacters) {
  EXPECT_TRUE(CheckLabel("\xD8\xB9\xD8\xB1\xD8\xA8\xD9\x8A").ok()) << "right-to-left text is fine";
  for (const std::string& cp : {std::string("\xE2\x80\xAE"),  // U+202E RLO
                                std::string("\xE2\x81\xA6"),  // U+2066 LRI
                                std::string("\xE2\x80\x8F"),  // U+200F RLM
                                std::string("\xE2\x80\x8B"),  // U+200B ZWSP
                                std::string("\xE2\x80\x8D"),  // U+200D ZWJ
                                std::string("\xEF\xBB\xBF"),  // U+FEFF BOM
                                std::string("\xD8\x9C")}) {   // U+061C ALM
    const absl::Status s = CheckLabel("cereal" + cp + "box");
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(s.message(), HasSubstr("invisible format character U+"));
    EXPECT_THAT(s.message(), HasSubstr("at offset 6"));
    EXPECT_THAT(std::string(s.message()), Not(HasSubstr(cp))) << "escaped in the message";
    EXPECT_THAT(s.message(), HasSubstr("\\u"));
  }
}

TEST(CheckSourceTest, AllowsPrintableTextOnly) {
  EXPECT_TRUE(CheckSource("").ok());
  EXPECT_TRUE(CheckSource("catalog 2026/12, photo #3 \xC3\xA9").ok());
  EXPECT_EQ(CheckSource(std::string(129, 'a')).code(), absl::StatusCode::kInvalidArgument);
  for (const std::string& bad :
       {std::string("a\nb"), std::string("a\x1B[2Jb"), std::string("a\0b", 3),
        std::string("a\xFF"
                    "b"),
        std::string("a\xE2\x80\xAE"
                    "b")}) {
    const absl::Status s = CheckSource(bad);
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << bad;
    EXPECT_THAT(s.message(), HasSubstr("at offset 1"));
  }
}

TEST(CheckScopeTest, ChecksEveryLabelAndNamesTheEntry) {
  EXPECT_TRUE(CheckScope({}).ok());
  EXPECT_TRUE(CheckScope({"box", "cereal"}).ok());
  const absl::Status s = CheckScope({"box", "bad\nlabel"});
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(s.message(), HasSubstr("scope[1]: label has control character U+000A"));
  std::vector<std::string_view> many(kMaxScopeLabels + 1, "x");
  EXPECT_THAT(CheckScope(many).message(), HasSubstr("at most 10000"));
}

TEST(EscapeForLogTest, NothingRawReachesALogLine) {
  EXPECT_EQ(EscapeForLog("plain \"text\""), "plain \"text\"");
  EXPECT_EQ(EscapeForLog("a\nb\x1B[31mc", 64), "a\\x0Ab\\x1B[31mc");
  EXPECT_EQ(EscapeForLog(std::string("a\0b", 3)), "a\\x00b");
  EXPECT_EQ(EscapeForLog("x\xE2\x80\xAEy"), "x\\u202Ey");
  EXPECT_EQ(EscapeForLog("\xC3"), "\\xC3") << "invalid UTF-8 as bytes";
  const std::string cut = EscapeForLog(std::string(100000, 'a'));
  EXPECT_EQ(cut, std::string(64, 'a') + "...") << "a 100 KB string is cut";
  EXPECT_EQ(EscapeForLog(std::string(600, 'b'), 512).size(), 515u);
}

TEST(CheckRequestIdTest, ChecksPrintableAscii) {
  EXPECT_TRUE(CheckRequestId("req-2024-05-01T12:00:00Z_0007").ok());
  EXPECT_TRUE(CheckRequestId(std::string(128, 'r')).ok());
  EXPECT_EQ(CheckRequestId("").message(), "request_id is empty");
  EXPECT_THAT(CheckRequestId(std::string(129, 'r')).message(),
              HasSubstr("request_id is 129 bytes, limit is 128"));
  EXPECT_THAT(CheckRequestId("a b").message(), HasSubstr("byte 0x20 at offset 1"));
  EXPECT_EQ(CheckRequestId("ab\n").message(),
            "request_id has byte 0x0A at offset 2, must be printable ASCII without space "
            "(0x21..0x7E): \"ab\\x0A\"");
  EXPECT_THAT(CheckRequestId("caf\xC3\xA9").message(), HasSubstr("byte 0xC3"));
  EXPECT_EQ(CheckRequestId("\x7F").code(), absl::StatusCode::kInvalidArgument);
}

TEST(CheckRobotIdTest, AllowsEmpty) {
  EXPECT_TRUE(CheckRobotId("").ok());
  EXPECT_TRUE(CheckRobotId("pr2-kitchen").ok());
  EXPECT_TRUE(CheckRobotId(std::string(128, 'r')).ok());
  EXPECT_THAT(CheckRobotId(std::string(129, 'r')).message(), HasSubstr("robot_id is 129 bytes"));
  EXPECT_EQ(CheckRobotId("pr2 kitchen").code(), absl::StatusCode::kInvalidArgument);
}

TEST(CheckTopNTest, AcceptsZeroToHundred) {
  for (int top_n : {0, 1, 10, 100}) EXPECT_TRUE(CheckTopN(top_n).ok()) << top_n;
  for (int top_n : {101, -1, INT_MIN, INT_MAX}) {
    EXPECT_EQ(CheckTopN(top_n).code(), absl::StatusCode::kInvalidArgument) << top_n;
  }
  EXPECT_EQ(CheckTopN(500).message(), "top_n is 500, must be 1..100 (0 = default 10)");
}

// --- Masks ---------------------------------------------------------------------------------

TEST(DecodeMaskTest, DecodesGreyPng) {
  cv::Mat mask = RandomTexture(64, 48, CV_8UC1);
  absl::StatusOr<cv::Mat> decoded = DecodeMask(Encode(mask, ".png"), 64, 48, ImageLimits());
  ASSERT_TRUE(decoded.ok()) << decoded.status();
  EXPECT_EQ(decoded->type(), CV_8UC1);
  EXPECT_EQ(cv::norm(*decoded, mask, cv::NORM_INF), 0);

  // One bit per pixel is the natural encoding of a binary mask.
  cv::Mat binary = mask > 128;
  decoded = DecodeMask(Encode(binary, ".png", {cv::IMWRITE_PNG_BILEVEL, 1}), 64, 48, ImageLimits());
  ASSERT_TRUE(decoded.ok()) << decoded.status();
  EXPECT_EQ(decoded->type(), CV_8UC1);
  EXPECT_EQ(cv::norm(*decoded, binary, cv::NORM_INF), 0);  // 0 and 255, not 0 and 1
}

TEST(DecodeMaskTest, RefusesWrongSize) {
  const std::string png = Encode(RandomTexture(320, 240, CV_8UC1), ".png");
  const absl::StatusOr<cv::Mat> mask = DecodeMask(png, 640, 480, ImageLimits());
  EXPECT_EQ(mask.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(mask.status().message(), "mask is 320x240, must match the image's 640x480");
}

TEST(DecodeMaskTest, RefusesColourAndDeepMasks) {
  const absl::StatusOr<cv::Mat> colour =
      DecodeMask(Encode(RandomTexture(64, 48, CV_8UC3), ".png"), 64, 48, ImageLimits());
  EXPECT_EQ(colour.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(colour.status().message(), HasSubstr("mask has 3 channel(s) of 8 bits"));
  const absl::StatusOr<cv::Mat> deep =
      DecodeMask(Encode(RandomTexture(64, 48, CV_16UC1), ".png"), 64, 48, ImageLimits());
  EXPECT_THAT(deep.status().message(), HasSubstr("mask has 1 channel(s) of 16 bits"));
}

TEST(DecodeMaskTest, RefusesJpeg) {
  const absl::StatusOr<cv::Mat> mask =
      DecodeMask(Encode(RandomTexture(64, 48, CV_8UC1), ".jpg"), 64, 48, ImageLimits());
  EXPECT_EQ(mask.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(mask.status().message(), HasSubstr("send masks as PNG"));
}

TEST(DecodeMaskTest, RefusesBrokenPng) {
  const std::string png = Encode(RandomTexture(64, 48, CV_8UC1), ".png");
  EXPECT_EQ(DecodeMask("", 64, 48, ImageLimits()).status().message(), "mask: image is empty");
  EXPECT_EQ(DecodeMask(png.substr(0, png.size() / 2), 64, 48, ImageLimits()).status().message(),
            "mask: cannot decode PNG of 64x48: truncated or corrupt");
  EXPECT_EQ(DecodeMask(png, 0, 48, ImageLimits()).status().code(),
            absl::StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace odu::server
