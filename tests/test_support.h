// Helpers shared by the tests: dataset locations and synthetic inputs.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <opencv2/core.hpp>
#include <optional>
#include <string>

namespace odu::testing {

// ../shared/data (or $ODU_DATA when set), or nullopt when absent: callers GTEST_SKIP.
std::optional<std::string> DataDir();
// The folder of OpenCV's sample images (Debian package opencv-doc).
std::string OpenCvSamplesDir();
// Loads an opencv-doc sample (e.g. "graf1.png"); fails the test when missing.
cv::Mat LoadSample(const std::string& name);
// A random perspective warp of `image` (corners moved by up to `strength` of the side), with
// mild brightness change; deterministic for a seed.
cv::Mat RandomWarp(const cv::Mat& image, uint64_t seed, double strength = 0.12);
// Random uint8 descriptors drawn around `num_centers` random centres (N x 128, CV_8UC1).
cv::Mat RandomDescriptors(int n, int num_centers, uint64_t seed, int spread = 12);
// Runs `command` through the shell and returns its stdout; *exit_code gets its exit status
// (-1 when it did not exit normally, or the shell could not be started).
std::string RunCommand(const std::string& command, int* exit_code);
// Polls `done` (yielding in between) until it returns true or `seconds` passed; its last answer.
bool WaitUntil(const std::function<bool()>& done, double seconds = 10);
// WaitUntil `count` reaches `target` (threads meeting inside a lock or a parallel loop).
inline bool AwaitCount(const std::atomic<int>& count, int target, double seconds = 10) {
  return WaitUntil([&count, target] { return count.load() >= target; }, seconds);
}

}  // namespace odu::testing

#include <memory>
#include <vector>

#include "odu/core/recognizer.h"

namespace odu::testing {

// Small, fast model options for tests (K=8, L=4, 600 keypoints, no upsampling).
core::ModelOptions SmallModelOptions();
// A model whose views are the named opencv-doc samples, labelled by file stem.
std::unique_ptr<core::Model> BuildSampleModel(const std::vector<std::string>& names,
                                              const core::ModelOptions& options);
// Textured sample images used as a catalog by several tests.
const std::vector<std::string>& SampleCatalog();

}  // namespace odu::testing
