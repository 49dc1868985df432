// For fuzz targets whose code under test reads a file: the input written to this process's
// temporary file (one per target and process, rewritten for every input).
#pragma once

#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <optional>
#include <string>

namespace odu::fuzz {

// The file's path, or nullopt when it cannot be written.
inline std::optional<std::string> WriteInput(const uint8_t* data, size_t size, const char* name) {
  const std::string path = std::string("/tmp/odu-fuzz-") + name + "-" + std::to_string(getpid());
  FILE* f = std::fopen(path.c_str(), "wb");
  if (f == nullptr) return std::nullopt;
  const bool written = size == 0 || std::fwrite(data, 1, size, f) == size;
  std::fclose(f);
  if (!written) return std::nullopt;
  return path;
}

}  // namespace odu::fuzz
