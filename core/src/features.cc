#include "odu/core/features.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <memory>
#include <numeric>
#include <opencv2/features2d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <system_error>
#include <thread>

#include "absl/strings/str_cat.h"
#include "byte_io.h"
#include "odu/core/mutex.h"
#include "sift.h"

namespace odu::core {

namespace {

// Scales a CV_32F SIFT descriptor row to uint8: RootSIFT is sqrt of the L1-normalized
// descriptor (unit L2 norm), scaled by 255 so its range matches plain SIFT's bytes.
void ToBytes(const float* in, uint8_t* out, bool root_sift) {
  if (!root_sift) {
    for (int j = 0; j < kDescriptorSize; ++j) out[j] = cv::saturate_cast<uint8_t>(in[j]);
    return;
  }
  double l1 = 0;
  for (int j = 0; j < kDescriptorSize; ++j) l1 += std::abs(in[j]);
  if (l1 <= 0) {
    std::fill(out, out + kDescriptorSize, 0);
    return;
  }
  for (int j = 0; j < kDescriptorSize; ++j) {
    out[j] = cv::saturate_cast<uint8_t>(std::sqrt(std::abs(in[j]) / l1) * 255.0);
  }
}

}  // namespace

absl::StatusOr<Features> ExtractFeatures(const cv::Mat& image, const FeatureOptions& options) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  if (image.empty()) return absl::InvalidArgumentError("image is empty");
  if (image.depth() != CV_8U || (image.channels() != 1 && image.channels() != 3)) {
    return absl::InvalidArgumentError(
        absl::StrCat("image must be 8-bit grayscale or BGR, got depth ", image.depth(), " with ",
                     image.channels(), " channels"));
  }
  Features out;
  out.image_width = image.cols;
  out.image_height = image.rows;
  try {
    cv::Mat gray;
    if (image.channels() == 3) {
      cv::cvtColor(image, gray, cv::COLOR_BGR2GRAY);
    } else {
      gray = image;
    }
    const int side = std::max(gray.cols, gray.rows);
    double scale = 1.0;  // working pixels per input pixel
    if (options.max_image_side > 0 && side > options.max_image_side) {
      scale = static_cast<double>(options.max_image_side) / side;
    } else if (options.min_image_side > 0 && side < options.min_image_side) {
      scale = static_cast<double>(options.min_image_side) / side;
    }
    // Without first-octave upsampling, SIFT runs on a half-size copy: OpenCV's doubled octave
    // of that copy is the original resolution, so the octaves match those of the full image
    // minus the doubled one.
    if (!options.upsample_first_octave) scale *= 0.5;
    cv::Mat work = gray;
    if (scale != 1.0) {
      cv::resize(gray, work, cv::Size(), scale, scale,
                 scale < 1.0 ? cv::INTER_AREA : cv::INTER_CUBIC);
    }
    std::vector<cv::KeyPoint> kps;
    cv::Mat desc;
    if (options.extractor == kExtractorOurs) {
      // Strongest first already, and only max_keypoints of them described (sift.h).
      internal::SiftOptions so;
      so.contrast_threshold = options.contrast_threshold;
      so.edge_threshold = options.edge_threshold;
      so.max_keypoints = options.max_keypoints;
      if (absl::Status s = internal::DetectAndComputeSift(work, so, &kps, &desc); !s.ok()) {
        return s;
      }
    } else {
      cv::Ptr<cv::SIFT> sift =
          cv::SIFT::create(0, 3, options.contrast_threshold, options.edge_threshold, 1.6);
      sift->detectAndCompute(work, cv::noArray(), kps, desc);
    }
    std::vector<int> order(kps.size());
    std::iota(order.begin(), order.end(), 0);
    // Strongest first; position breaks ties so the result does not depend on sort internals.
    std::sort(order.begin(), order.end(), [&](int a, int b) {
      if (kps[a].response != kps[b].response) return kps[a].response > kps[b].response;
      if (kps[a].pt.y != kps[b].pt.y) return kps[a].pt.y < kps[b].pt.y;
      return kps[a].pt.x < kps[b].pt.x;
    });
    if (options.max_keypoints > 0 && static_cast<int>(order.size()) > options.max_keypoints) {
      order.resize(options.max_keypoints);
    }
    const float inv = static_cast<float>(1.0 / scale);
    out.keypoints.reserve(order.size());
    out.descriptors.create(static_cast<int>(order.size()), kDescriptorSize, CV_8UC1);
    for (size_t i = 0; i < order.size(); ++i) {
      const cv::KeyPoint& k = kps[order[i]];
      // OpenCV's keypoint centres sit on pixel centres of the working image; map them back.
      out.keypoints.push_back(Keypoint{(k.pt.x + 0.5f) * inv - 0.5f, (k.pt.y + 0.5f) * inv - 0.5f,
                                       k.size * inv, k.angle, k.response});
      ToBytes(desc.ptr<float>(order[i]), out.descriptors.ptr<uint8_t>(static_cast<int>(i)),
              options.root_sift);
    }
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("OpenCV SIFT failed: ", e.what()));
  }
  return out;
}

absl::StatusOr<cv::Mat> DecodeImage(const std::vector<uint8_t>& bytes) {
  if (bytes.empty()) return absl::InvalidArgumentError("image bytes are empty");
  cv::Mat img;
  try {
    img = cv::imdecode(bytes, cv::IMREAD_COLOR);
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat("image could not be decoded: ", e.what()));
  }
  if (img.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat("image could not be decoded (", bytes.size(), " bytes)"));
  }
  return img;
}

absl::StatusOr<Features> ExtractFeaturesCancellable(const cv::Mat& image,
                                                    const FeatureOptions& options,
                                                    const std::function<bool()>& cancelled,
                                                    std::thread* abandoned) {
  struct State {
    Mutex mu;
    CondVar cv;
    bool done ABSL_GUARDED_BY(mu) = false;
    absl::StatusOr<Features> result ABSL_GUARDED_BY(mu);
  };
  auto state = std::make_shared<State>();
  std::thread helper;
  try {
    helper = std::thread([state, image, options] {  // `image` shares the pixels: they stay
      absl::StatusOr<Features> r = ExtractFeatures(image, options);
      MutexLock lock(&state->mu);
      state->result = std::move(r);
      state->done = true;
      state->cv.SignalAll();
    });
  } catch (const std::system_error& e) {
    return absl::ResourceExhaustedError(
        absl::StrCat("cannot start a thread for feature extraction: ", e.what()));
  }
  MutexLock lock(&state->mu);
  while (!state->done) {
    if (cancelled && cancelled()) {
      *abandoned = std::move(helper);
      return absl::CancelledError("cancelled during feature extraction");
    }
    state->cv.WaitUntil(&state->mu,
                        std::chrono::steady_clock::now() + std::chrono::milliseconds(20));
  }
  helper.join();  // done: it only has to return
  return std::move(state->result);
}

}  // namespace odu::core
