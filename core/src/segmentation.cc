#include "odu/core/segmentation.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <unordered_map>

#include "absl/strings/str_cat.h"

namespace odu::core {

absl::Status ClusterOptions::Validate() const {
  if (!(r_min > 0) || !(r_max >= r_min)) {
    return absl::InvalidArgumentError(
        absl::StrCat("need 0 < r_min <= r_max, got r_min ", r_min, ", r_max ", r_max));
  }
  if (!(k > 0)) return absl::InvalidArgumentError(absl::StrCat("K must be > 0, got ", k));
  if (reference_diagonal < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("reference_diagonal must be >= 0, got ", reference_diagonal));
  }
  if (min_neighbors < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("min_neighbors must be >= 1, got ", min_neighbors));
  }
  if (min_cluster_size < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("min_cluster_size must be >= 1, got ", min_cluster_size));
  }
  return absl::OkStatus();
}

namespace {
double LogSig(double x) { return 1.0 / (1.0 + std::exp(-x)); }
}  // namespace

double AdaptiveRadius(int num_keypoints, double image_diagonal, const ClusterOptions& o) {
  const double x = num_keypoints;
  double r = 0;
  switch (o.formula) {
    case RadiusFormula::kPaperEq1: {
      double r2 = (o.r_max * o.r_max - o.r_min * o.r_min) * o.k * (1.0 - LogSig(x - o.a)) +
                  o.r_min * o.r_min;
      r = std::sqrt(r2);
      break;
    }
    case RadiusFormula::kOriginalCode: {
      double v = (1.0 - LogSig((x - o.a) * o.k)) * (o.r_max - o.r_min) + o.r_min;
      r = std::sqrt(v);
      break;
    }
  }
  if (o.reference_diagonal > 0 && image_diagonal > 0) r *= image_diagonal / o.reference_diagonal;
  return r;
}

std::vector<std::vector<int>> ClusterKeypoints(std::span<const Keypoint> kps, double radius,
                                               const ClusterOptions& o) {
  const int n = static_cast<int>(kps.size());
  std::vector<std::vector<int>> clusters;
  if (n == 0 || !(radius > 0)) return clusters;
  const double r2 = radius * radius;
  auto cell_of = [&](float v) { return static_cast<int64_t>(std::floor(v / radius)); };
  auto key = [](int64_t cx, int64_t cy) {
    return (static_cast<uint64_t>(cx) << 32) ^ static_cast<uint32_t>(cy);
  };
  std::unordered_map<uint64_t, std::vector<int>> grid;
  grid.reserve(static_cast<size_t>(n));
  for (int i = 0; i < n; ++i) grid[key(cell_of(kps[i].x), cell_of(kps[i].y))].push_back(i);

  auto neighbours = [&](int i, std::vector<int>* out) {
    out->clear();
    const int64_t cx = cell_of(kps[i].x), cy = cell_of(kps[i].y);
    for (int64_t dx = -1; dx <= 1; ++dx) {
      for (int64_t dy = -1; dy <= 1; ++dy) {
        auto it = grid.find(key(cx + dx, cy + dy));
        if (it == grid.end()) continue;
        for (int j : it->second) {
          if (j == i) continue;
          const double ex = kps[j].x - kps[i].x, ey = kps[j].y - kps[i].y;
          if (ex * ex + ey * ey <= r2) out->push_back(j);
        }
      }
    }
  };

  // DBSCAN: core points (>= min_neighbors neighbours) grow the region; others join as border.
  constexpr int kUnset = -1;
  std::vector<int> label(n, kUnset);
  std::vector<int> nb, queue;
  int next = 0;
  for (int i = 0; i < n; ++i) {
    if (label[i] != kUnset) continue;
    neighbours(i, &nb);
    if (static_cast<int>(nb.size()) < o.min_neighbors) continue;
    const int c = next++;
    label[i] = c;
    queue.assign(nb.begin(), nb.end());
    for (int j : nb) label[j] = label[j] == kUnset ? c : label[j];
    for (size_t q = 0; q < queue.size(); ++q) {
      const int p = queue[q];
      if (label[p] != c) continue;
      neighbours(p, &nb);
      if (static_cast<int>(nb.size()) < o.min_neighbors) continue;
      for (int j : nb) {
        if (label[j] == kUnset) {
          label[j] = c;
          queue.push_back(j);
        }
      }
    }
  }
  std::vector<std::vector<int>> all(next);
  for (int i = 0; i < n; ++i) {
    if (label[i] != kUnset) all[label[i]].push_back(i);
  }
  for (auto& c : all) {
    if (static_cast<int>(c.size()) >= o.min_cluster_size) clusters.push_back(std::move(c));
  }
  std::stable_sort(clusters.begin(), clusters.end(),
                   [](const auto& a, const auto& b) { return a.size() > b.size(); });
  return clusters;
}

}  // namespace odu::core
