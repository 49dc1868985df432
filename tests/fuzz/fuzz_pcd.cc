// libFuzzer: the PCD reader (client/roi.h, LoadPcd, over pcl::io) on arbitrary file contents,
// written to a temporary file per input. PCL itself is Debian's (not instrumented): what it
// would mishandle must be refused before it reads (pcd_io.cc, CheckHeaderText and CheckBlob);
// checked here: no crash, and sizes consistent.
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>

#include "fuzz_file.h"
#include "odu/client/roi.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::optional<std::string> path = odu::fuzz::WriteInput(data, size, "cloud.pcd");
  if (!path) return 0;
  absl::StatusOr<odu::client::LoadedCloud> cloud = odu::client::LoadPcd(*path);
  if (cloud.ok()) {
    const size_t n = static_cast<size_t>(cloud->width) * static_cast<size_t>(cloud->height);
    if (cloud->xyz.size() != 3 * n) __builtin_trap();
    if (!cloud->rgb.empty() && cloud->rgb.size() != 3 * n) __builtin_trap();
    if (!cloud->labels.empty() && cloud->labels.size() != n) __builtin_trap();
  }
  return 0;
}
