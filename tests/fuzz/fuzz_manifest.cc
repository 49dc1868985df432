// libFuzzer: the catalog manifest reader (cli/catalog.h, ReadManifest) on arbitrary file
// contents, written to a temporary file per input.
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>

#include "catalog.h"
#include "fuzz_file.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::optional<std::string> path = odu::fuzz::WriteInput(data, size, "manifest.tsv");
  if (!path) return 0;
  absl::StatusOr<std::vector<odu::cli::ManifestEntry>> entries = odu::cli::ReadManifest(*path);
  if (entries.ok()) {
    for (const odu::cli::ManifestEntry& e : *entries) {
      if (e.path.empty() || e.label.empty()) __builtin_trap();
    }
  }
  return 0;
}
