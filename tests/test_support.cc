#include "test_support.h"

#include <gtest/gtest.h>
#include <sys/wait.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <thread>

namespace odu::testing {

std::optional<std::string> DataDir() {
  const char* env = std::getenv("ODU_DATA");
  std::string dir = env != nullptr && *env != '\0' ? env : ODU_DATA_DIR_DEFAULT;
  if (std::filesystem::exists(std::filesystem::path(dir) / "README.md")) return dir;
  return std::nullopt;
}

std::string OpenCvSamplesDir() { return ODU_OPENCV_SAMPLES; }

cv::Mat LoadSample(const std::string& name) {
  std::string path = OpenCvSamplesDir() + "/" + name;
  cv::Mat img = cv::imread(path, cv::IMREAD_COLOR);
  EXPECT_FALSE(img.empty()) << "missing sample image " << path << " (install opencv-doc)";
  return img;
}

cv::Mat RandomWarp(const cv::Mat& image, uint64_t seed, double strength) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-strength, strength);
  const float w = static_cast<float>(image.cols), h = static_cast<float>(image.rows);
  cv::Point2f src[4] = {{0, 0}, {w, 0}, {w, h}, {0, h}};
  cv::Point2f dst[4];
  for (int i = 0; i < 4; ++i) {
    dst[i] = src[i] + cv::Point2f(static_cast<float>(u(rng) * w), static_cast<float>(u(rng) * h));
  }
  cv::Mat H = cv::getPerspectiveTransform(src, dst);
  cv::Mat out;
  cv::warpPerspective(image, out, H, image.size(), cv::INTER_LINEAR, cv::BORDER_REPLICATE);
  double gain = 1.0 + u(rng), bias = 40.0 * u(rng);
  out.convertTo(out, -1, gain, bias);
  return out;
}

cv::Mat RandomDescriptors(int n, int num_centers, uint64_t seed, int spread) {
  std::mt19937_64 rng(seed);
  std::uniform_int_distribution<int> byte(0, 255);
  std::normal_distribution<double> noise(0.0, spread);
  cv::Mat centers(num_centers, 128, CV_8UC1);
  for (int i = 0; i < num_centers; ++i)
    for (int j = 0; j < 128; ++j) centers.at<uint8_t>(i, j) = static_cast<uint8_t>(byte(rng));
  cv::Mat out(n, 128, CV_8UC1);
  std::uniform_int_distribution<int> pick(0, num_centers - 1);
  for (int i = 0; i < n; ++i) {
    int c = pick(rng);
    for (int j = 0; j < 128; ++j) {
      out.at<uint8_t>(i, j) = cv::saturate_cast<uint8_t>(centers.at<uint8_t>(c, j) + noise(rng));
    }
  }
  return out;
}

bool WaitUntil(const std::function<bool()>& done, double seconds) {
  const auto give_up = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  while (!done()) {
    if (std::chrono::steady_clock::now() > give_up) return done();
    std::this_thread::sleep_for(std::chrono::microseconds(200));
  }
  return true;
}

std::string RunCommand(const std::string& command, int* exit_code) {
  std::string out;
  *exit_code = -1;
  FILE* p = popen(command.c_str(), "r");
  if (p == nullptr) return out;
  char buf[4096];
  size_t n;
  while ((n = fread(buf, 1, sizeof(buf), p)) > 0) out.append(buf, n);
  const int status = pclose(p);
  *exit_code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  return out;
}

}  // namespace odu::testing

namespace odu::testing {

core::ModelOptions SmallModelOptions() {
  core::ModelOptions o;
  o.tree.branching = 8;
  o.tree.levels = 4;
  o.tree.num_threads = 2;
  o.features.max_keypoints = 600;
  o.features.max_image_side = 640;
  return o;
}

const std::vector<std::string>& SampleCatalog() {
  static const std::vector<std::string> names = {
      "graf1.png",   "box.png",    "baboon.jpg", "building.jpg", "starry_night.jpg",
      "leuvenA.jpg", "fruits.jpg", "home.jpg",   "messi5.jpg",   "butterfly.jpg"};
  return names;
}

std::unique_ptr<core::Model> BuildSampleModel(const std::vector<std::string>& names,
                                              const core::ModelOptions& options) {
  std::vector<core::Model::LabelledFeatures> views;
  for (const std::string& name : names) {
    cv::Mat img = LoadSample(name);
    if (img.empty()) return nullptr;
    absl::StatusOr<core::Features> f = core::ExtractFeatures(img, options.features);
    EXPECT_TRUE(f.ok()) << f.status();
    if (!f.ok()) return nullptr;
    views.push_back({name.substr(0, name.find('.')), *std::move(f)});
  }
  absl::StatusOr<std::unique_ptr<core::Model>> model =
      core::Model::Build(std::move(views), options);
  EXPECT_TRUE(model.ok()) << model.status();
  return model.ok() ? *std::move(model) : nullptr;
}

}  // namespace odu::testing
