// Manifests (shared/data/README.md): TSV with the header "path<TAB>label"; paths relative to
// the manifest's folder. The label "__unknown__" marks a query whose right answer is unknown.
#pragma once

#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace odu::cli {

inline constexpr char kUnknownLabel[] = "__unknown__";

struct ManifestEntry {
  std::string path;  // absolute or relative to the working directory
  std::string label;
};

// INVALID_ARGUMENT naming the file and line for a missing header, a row without two fields,
// an empty path or label; NOT_FOUND when the file cannot be opened.
absl::StatusOr<std::vector<ManifestEntry>> ReadManifest(const std::string& manifest_path);

}  // namespace odu::cli
