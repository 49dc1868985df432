#include "catalog.h"

#include <filesystem>
#include <fstream>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"

namespace odu::cli {

absl::StatusOr<std::vector<ManifestEntry>> ReadManifest(const std::string& manifest_path) {
  std::ifstream in(manifest_path);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open manifest ", manifest_path));
  const std::filesystem::path base = std::filesystem::path(manifest_path).parent_path();
  std::vector<ManifestEntry> out;
  std::string line;
  int line_no = 0;
  while (std::getline(in, line)) {
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    if (line_no == 1) {
      if (line != "path\tlabel") {
        return absl::InvalidArgumentError(absl::StrCat(
            manifest_path, ":1: expected the header \"path<TAB>label\", got \"", line, "\""));
      }
      continue;
    }
    if (line.empty()) continue;
    std::vector<std::string> fields = absl::StrSplit(line, '\t');
    if (fields.size() != 2 || fields[0].empty() || fields[1].empty()) {
      return absl::InvalidArgumentError(absl::StrCat(
          manifest_path, ":", line_no, ": expected \"path<TAB>label\", got \"", line, "\""));
    }
    std::filesystem::path p(fields[0]);
    if (p.is_relative()) p = base / p;
    out.push_back({p.string(), fields[1]});
  }
  if (line_no == 0) {
    return absl::InvalidArgumentError(absl::StrCat(manifest_path, " is empty (no header)"));
  }
  return out;
}

}  // namespace odu::cli
