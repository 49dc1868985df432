// Clustering the points above the table, and the occlusion merge; see roi_clusters.h.
#include "roi_clusters.h"

#include <pcl/PointIndices.h>
#include <pcl/search/kdtree.h>
#include <pcl/segmentation/euclidean_cluster_comparator.h>
#include <pcl/segmentation/extract_clusters.h>
#include <pcl/segmentation/organized_connected_component_segmentation.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstddef>
#include <deque>
#include <memory>
#include <numbers>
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

// ConcaveCreases: the sums over a window of candidates (about `origin`, so that the second moments
// keep their precision), from an integral image.
struct Moments {
  std::array<double, 10> m{};  // count, x, y, z, xx, xy, xz, yy, yz, zz
  void Add(const Eigen::Vector3d& p) {
    const double v[10] = {1,
                          p.x(),
                          p.y(),
                          p.z(),
                          p.x() * p.x(),
                          p.x() * p.y(),
                          p.x() * p.z(),
                          p.y() * p.y(),
                          p.y() * p.z(),
                          p.z() * p.z()};
    for (int k = 0; k < 10; ++k) m[k] += v[k];
  }
};

// The summed-area table of the candidates' moments over the box [u0, u1) x [v0, v1) of the grid.
class MomentImage {
 public:
  MomentImage(const Cloud& cloud, const std::vector<uint8_t>& candidate, int u0, int v0, int u1,
              int v1, const Eigen::Vector3d& origin)
      : u0_(u0), v0_(v0), w_(u1 - u0 + 1), h_(v1 - v0 + 1), sums_(static_cast<size_t>(w_) * h_) {
    const int width = static_cast<int>(cloud.width);
    for (int v = v0; v < v1; ++v) {
      Moments row;
      for (int u = u0; u < u1; ++u) {
        const int i = v * width + u;
        if (candidate[i]) row.Add(cloud[i].getVector3fMap().cast<double>() - origin);
        const Moments& above = At(u - u0 + 1, v - v0);
        Moments& here = At(u - u0 + 1, v - v0 + 1);
        for (int k = 0; k < 10; ++k) here.m[k] = above.m[k] + row.m[k];
      }
    }
  }
  // The moments of the candidates in [ua, ub) x [va, vb), clamped to the box.
  Moments Window(int ua, int va, int ub, int vb) const {
    ua = std::clamp(ua - u0_, 0, w_ - 1);
    ub = std::clamp(ub - u0_, 0, w_ - 1);
    va = std::clamp(va - v0_, 0, h_ - 1);
    vb = std::clamp(vb - v0_, 0, h_ - 1);
    Moments out;
    const Moments &a = At(ub, vb), &b = At(ua, vb), &c = At(ub, va), &d = At(ua, va);
    for (int k = 0; k < 10; ++k) out.m[k] = a.m[k] - b.m[k] - c.m[k] + d.m[k];
    return out;
  }

 private:
  const Moments& At(int x, int y) const { return sums_[static_cast<size_t>(y) * w_ + x]; }
  Moments& At(int x, int y) { return sums_[static_cast<size_t>(y) * w_ + x]; }
  int u0_, v0_, w_, h_;
  std::vector<Moments> sums_;
};

// The normal of the least-squares plane of a window's points; zero with fewer than 3, or when the
// points' RMS distance to that plane exceeds max_rms (metres): the window then holds more than one
// surface, such as an occluder's and what it hides.
Eigen::Vector3f PlaneNormal(const Moments& s, double max_rms) {
  const double n = s.m[0];
  if (n < 3) return Eigen::Vector3f::Zero();
  const Eigen::Vector3d mean(s.m[1] / n, s.m[2] / n, s.m[3] / n);
  Eigen::Matrix3d cov;
  cov << s.m[4] / n, s.m[5] / n, s.m[6] / n, s.m[5] / n, s.m[7] / n, s.m[8] / n, s.m[6] / n,
      s.m[8] / n, s.m[9] / n;
  cov -= mean * mean.transpose();
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> solver;
  solver.computeDirect(cov);
  if (solver.eigenvalues()(0) > max_rms * max_rms) return Eigen::Vector3f::Zero();
  return solver.eigenvectors().col(0).cast<float>().normalized();
}

}  // namespace

std::vector<uint8_t> ConcaveCreases(const Cloud& cloud, const std::vector<uint8_t>& candidate,
                                    const std::vector<int>& candidates, double fx,
                                    const Eigen::Vector3d& camera, double radius, double angle_deg,
                                    const Tolerance& tolerance) {
  std::vector<uint8_t> crease(candidate.size(), 0);
  if (candidates.empty()) return crease;
  const int width = static_cast<int>(cloud.width);
  const int height = static_cast<int>(cloud.height);
  int u0 = width, v0 = height, u1 = 0, v1 = 0;
  for (int i : candidates) {
    u0 = std::min(u0, i % width);
    u1 = std::max(u1, i % width + 1);
    v0 = std::min(v0, i / width);
    v1 = std::max(v1, i / width + 1);
  }
  const Eigen::Vector3d origin = cloud[candidates.front()].getVector3fMap().cast<double>();
  const MomentImage moments(cloud, candidate, u0, v0, u1, v1, origin);
  const Eigen::Vector3f eye = camera.cast<float>();
  // Each candidate's normal (towards the camera) and pixel radius, over the bounding box only.
  const int box_width = u1 - u0;
  std::vector<Eigen::Vector3f> box_normal(static_cast<std::size_t>(box_width) * (v1 - v0),
                                          Eigen::Vector3f::Zero());
  std::vector<int> box_pixels(box_normal.size(), 0);
  auto slot = [&](int i) {
    return static_cast<std::size_t>(i / width - v0) * box_width + (i % width - u0);
  };
  auto normal = [&](int i) -> Eigen::Vector3f& { return box_normal[slot(i)]; };
  for (int i : candidates) {
    const Eigen::Vector3f p = cloud[i].getVector3fMap();
    const double distance = (p - eye).norm();
    const int r =
        std::clamp(static_cast<int>(std::lround(fx * radius / distance)), 1, kMaxNormalWindow);
    const int u = i % width, v = i / width;
    Eigen::Vector3f n =
        PlaneNormal(moments.Window(u - r, v - r, u + r + 1, v + r + 1), kMaxPlaneRms * radius);
    if (n.dot(eye - p) < 0) n = -n;
    normal(i) = n;
    box_pixels[slot(i)] = r;
  }
  const float bound = static_cast<float>(-2 * std::sin(angle_deg * std::numbers::pi / 360));
  const float max_distance2 = static_cast<float>(16 * radius * radius);
  const int steps[4][2] = {{1, 0}, {0, 1}, {1, 1}, {1, -1}};
  for (int i : candidates) {
    if (normal(i).isZero()) continue;
    const int u = i % width, v = i / width;
    const int s = 2 * box_pixels[slot(i)];
    const Eigen::Vector3f p = cloud[i].getVector3fMap();
    for (const auto& step : steps) {
      const int uu = u + s * step[0], vv = v + s * step[1];
      if (uu < 0 || uu >= width || vv < 0 || vv >= height) continue;
      const int j = vv * width + uu;
      if (!candidate[j] || normal(j).isZero()) continue;
      const Eigen::Vector3f d = p - cloud[j].getVector3fMap();
      const float d2 = d.squaredNorm();
      if (d2 > max_distance2 || d2 == 0) continue;
      if ((normal(i) - normal(j)).dot(d) >= bound * std::sqrt(d2)) continue;
      // Only a crease the clusters could cross: candidates all the way, each within `tolerance` of
      // the last (an occluder's silhouette against what it hides is no crease).
      bool joined = true;
      for (int k = 1; k <= s && joined; ++k) {
        const int a = (v + (k - 1) * step[1]) * width + u + (k - 1) * step[0];
        const int b = (v + k * step[1]) * width + u + k * step[0];
        joined =
            candidate[b] && (cloud[b].getVector3fMap() - cloud[a].getVector3fMap()).squaredNorm() <
                                tolerance.Squared(a, b);
      }
      if (!joined) continue;
      for (int k = 0; k <= s; ++k) crease[(v + k * step[1]) * width + u + k * step[0]] = 1;
    }
  }
  for (std::size_t i = 0; i < crease.size(); ++i) crease[i] = crease[i] && candidate[i];
  return crease;
}

void AttachPending(const Cloud& cloud, const std::vector<uint8_t>& pending,
                   const Tolerance& tolerance, int window,
                   std::vector<std::vector<int>>& clusters) {
  const int width = static_cast<int>(cloud.width);
  const int height = static_cast<int>(cloud.height);
  std::vector<int> label(pending.size(), -1);
  std::deque<int> queue;
  for (int c = 0; c < static_cast<int>(clusters.size()); ++c) {
    for (int i : clusters[c]) {
      label[i] = c;
      queue.push_back(i);
    }
  }
  while (!queue.empty()) {
    const int i = queue.front();
    queue.pop_front();
    const int u = i % width, v = i / width;
    const Eigen::Vector3f p = cloud[i].getVector3fMap();
    for (int vv = std::max(v - window, 0); vv <= std::min(v + window, height - 1); ++vv) {
      for (int uu = std::max(u - window, 0); uu <= std::min(u + window, width - 1); ++uu) {
        const int j = vv * width + uu;
        if (!pending[j] || label[j] >= 0) continue;
        if ((cloud[j].getVector3fMap() - p).squaredNorm() >= tolerance.Squared(i, j)) continue;
        label[j] = label[i];
        clusters[label[i]].push_back(j);
        queue.push_back(j);
      }
    }
  }
  for (std::vector<int>& cluster : clusters) std::sort(cluster.begin(), cluster.end());
}

std::vector<std::vector<int>> GridClusters(const Cloud& cloud,
                                           const std::vector<uint8_t>& candidate,
                                           const Tolerance& tolerance, int window) {
  const int width = static_cast<int>(cloud.width);
  const int height = static_cast<int>(cloud.height);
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
          if ((cloud[j].getVector3fMap() - p).squaredNorm() < tolerance.Squared(i, j)) {
            Unite(parent, i, j);
          }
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
