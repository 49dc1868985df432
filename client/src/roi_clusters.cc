// Clustering the points above the table, and the occlusion merge; see roi_clusters.h.
#include "roi_clusters.h"

#include <pcl/PointIndices.h>
#include <pcl/search/kdtree.h>
#include <pcl/segmentation/euclidean_cluster_comparator.h>
#include <pcl/segmentation/extract_clusters.h>
#include <pcl/segmentation/organized_connected_component_segmentation.h>

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <memory>
#include <utility>

#include "absl/container/flat_hash_map.h"

namespace odu::client::internal {
namespace {

// Union-find with path halving, over point indices.
int FindRoot(std::vector<int>& parent, int i) {
  while (parent[i] != i) {
    parent[i] = parent[parent[i]];
    i = parent[i];
  }
  return i;
}

void Unite(std::vector<int>& parent, int a, int b) {
  a = FindRoot(parent, a);
  b = FindRoot(parent, b);
  if (a == b) return;
  if (a < b) std::swap(a, b);
  parent[a] = b;  // the smaller index is the root: clusters come out in scan order
}

// OccludedGroups: a run of one label along a grid row or column.
struct Run {
  int label = -1;  // cluster, -1 for "other"
  int begin = 0;   // its points in the line's point list: [begin, end)
  int end = 0;
};

}  // namespace

std::vector<std::vector<int>> GridClusters(const Cloud& cloud,
                                           const std::vector<uint8_t>& candidate, double tolerance,
                                           int window) {
  const int width = static_cast<int>(cloud.width);
  const int height = static_cast<int>(cloud.height);
  const float tol2 = static_cast<float>(tolerance * tolerance);
  std::vector<int> parent(candidate.size(), -1);
  for (std::size_t i = 0; i < candidate.size(); ++i) {
    if (candidate[i]) parent[i] = static_cast<int>(i);
  }
  for (int v = 0; v < height; ++v) {
    for (int u = 0; u < width; ++u) {
      const int i = v * width + u;
      if (!candidate[i]) continue;
      const Eigen::Vector3f p = cloud[i].getVector3fMap();
      for (int dv = 0; dv <= window && v + dv < height; ++dv) {
        for (int du = dv == 0 ? 1 : -window; du <= window; ++du) {
          const int uu = u + du;
          if (uu < 0 || uu >= width) continue;
          const int j = i + dv * width + du;
          if (!candidate[j]) continue;
          if ((cloud[j].getVector3fMap() - p).squaredNorm() < tol2) Unite(parent, i, j);
        }
      }
    }
  }
  std::vector<std::vector<int>> clusters;
  std::vector<int> cluster_of(candidate.size(), -1);
  for (std::size_t i = 0; i < candidate.size(); ++i) {
    if (!candidate[i]) continue;
    const int root = FindRoot(parent, static_cast<int>(i));
    if (cluster_of[root] < 0) {
      cluster_of[root] = static_cast<int>(clusters.size());
      clusters.emplace_back();
    }
    clusters[cluster_of[root]].push_back(static_cast<int>(i));
  }
  return clusters;
}

std::vector<std::vector<int>> OccludedGroups(const std::vector<std::vector<int>>& clusters,
                                             const std::vector<float>& depth, int width, int height,
                                             double margin, int min_lines) {
  const int n = static_cast<int>(clusters.size());
  if (n < 2) return {};
  std::vector<int> label(depth.size(), -1);
  for (int c = 0; c < n; ++c) {
    for (int i : clusters[c]) label[i] = c;
  }
  absl::flat_hash_map<std::pair<int, int>, int> bridges;
  std::vector<std::pair<int, float>> points;  // (position along the line, depth), valid only
  std::vector<Run> runs;
  std::vector<std::pair<int, int>> line_pairs;  // the pairs one line bridges
  // One row (step 1) or column (step width) of `length` pixels from `first`.
  auto scan_line = [&](int first, int step, int length) {
    points.clear();
    runs.clear();
    line_pairs.clear();
    for (int pos = 0; pos < length; ++pos) {
      const int i = first + pos * step;
      if (!std::isfinite(depth[i])) continue;
      const int c = label[i];
      if (runs.empty() || runs.back().label != c) {
        runs.push_back({c, static_cast<int>(points.size()), static_cast<int>(points.size())});
      }
      points.emplace_back(pos, depth[i]);
      runs.back().end = static_cast<int>(points.size());
    }
    const int num_runs = static_cast<int>(runs.size());
    for (int a = 0; a < num_runs; ++a) {
      if (runs[a].label < 0) continue;
      for (int b = a + 2; b < num_runs && b <= a + 1 + kMaxRunsBetween; ++b) {
        const int la = runs[a].label, lb = runs[b].label;
        const int lprev = runs[b - 1].label;
        if (lprev < 0 || lprev == la) break;  // the table, or A again, in between
        if (lb < 0) break;
        if (lb == la) break;
        bool between_ok = true;
        for (int k = a + 1; k < b; ++k) between_ok = between_ok && runs[k].label != lb;
        if (!between_ok) break;  // B seen before: the first sighting was the pair
        const auto [pa, za] = points[runs[a].end - 1];
        const auto [pb, zb] = points[runs[b].begin];
        const double slope = static_cast<double>(zb - za) / static_cast<double>(pb - pa);
        int front = 0;
        const int gap_begin = runs[a].end, gap_end = runs[b].begin;
        for (int g = gap_begin; g < gap_end; ++g) {
          const double line = za + slope * (points[g].first - pa);
          if (points[g].second < line - margin) ++front;
        }
        if (front >= kFrontShare * (gap_end - gap_begin)) line_pairs.push_back(std::minmax(la, lb));
      }
    }
    std::sort(line_pairs.begin(), line_pairs.end());
    line_pairs.erase(std::unique(line_pairs.begin(), line_pairs.end()), line_pairs.end());
    for (const auto& pair : line_pairs) ++bridges[pair];
  };
  for (int v = 0; v < height; ++v) scan_line(v * width, 1, width);
  for (int u = 0; u < width; ++u) scan_line(u, width, height);

  std::vector<int> parent(n);
  for (int c = 0; c < n; ++c) parent[c] = c;
  for (const auto& [pair, count] : bridges) {
    if (count >= min_lines) Unite(parent, pair.first, pair.second);
  }
  std::vector<std::vector<int>> groups;
  std::vector<int> slot(n, -1);
  for (int c = 0; c < n; ++c) {
    const int root = FindRoot(parent, c);
    if (root == c) continue;
    if (slot[root] < 0) {
      slot[root] = static_cast<int>(groups.size());
      groups.push_back({root});
    }
    groups[slot[root]].push_back(c);
  }
  return groups;
}

// The comparator's label filter is not used: in PCL 1.13 its "exclude" set acts as an include set
// (compare() returns false for labels *not* in it), so the non-candidates are masked out as NaN
// instead, which every comparison rejects.
std::vector<std::vector<int>> PclOrganizedClusters(const Cloud& cloud,
                                                   const std::vector<int>& candidates,
                                                   double tolerance) {
  pcl::PointXYZ nan_point;
  nan_point.x = nan_point.y = nan_point.z = kNaN;
  auto masked = std::make_shared<Cloud>(cloud.width, cloud.height, nan_point);
  for (int i : candidates) (*masked)[i] = cloud[i];
  auto comparator = std::make_shared<pcl::EuclideanClusterComparator<pcl::PointXYZ, pcl::Label>>();
  comparator->setInputCloud(masked);
  comparator->setDistanceThreshold(static_cast<float>(tolerance), /*depth_dependent=*/false);
  pcl::OrganizedConnectedComponentSegmentation<pcl::PointXYZ, pcl::Label> segmentation(comparator);
  segmentation.setInputCloud(masked);
  pcl::PointCloud<pcl::Label> labels;
  std::vector<pcl::PointIndices> label_indices;
  segmentation.segment(labels, label_indices);
  std::vector<std::vector<int>> clusters;
  for (auto& indices : label_indices) {
    if (!indices.indices.empty()) clusters.push_back(std::move(indices.indices));
  }
  return clusters;
}

std::vector<std::vector<int>> KdTreeClusters(const Cloud::ConstPtr& cloud,
                                             const std::vector<int>& candidates,
                                             const RoiOptions& options) {
  auto indices = std::make_shared<pcl::Indices>(candidates.begin(), candidates.end());
  auto tree = std::make_shared<pcl::search::KdTree<pcl::PointXYZ>>();
  pcl::EuclideanClusterExtraction<pcl::PointXYZ> extraction;
  extraction.setClusterTolerance(options.cluster_tolerance);
  extraction.setMinClusterSize(options.min_cluster_points);
  extraction.setMaxClusterSize(options.max_cluster_points);
  extraction.setSearchMethod(tree);
  extraction.setInputCloud(cloud);
  extraction.setIndices(indices);
  std::vector<pcl::PointIndices> found;
  extraction.extract(found);
  std::vector<std::vector<int>> clusters;
  clusters.reserve(found.size());
  for (auto& c : found) {
    std::sort(c.indices.begin(), c.indices.end());
    clusters.push_back(std::move(c.indices));
  }
  return clusters;
}

}  // namespace odu::client::internal
