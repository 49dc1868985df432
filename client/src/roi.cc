// ROI extraction (ODUfinder paper, sec. IV-A). PCL and OpenCV stay in this file; see roi.h for the
// contract.
#include "odu/client/roi.h"

#include <pcl/ModelCoefficients.h>
#include <pcl/PCLPointCloud2.h>
#include <pcl/PointIndices.h>
#include <pcl/conversions.h>
#include <pcl/io/pcd_io.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/sample_consensus/method_types.h>
#include <pcl/sample_consensus/model_types.h>
#include <pcl/search/kdtree.h>
#include <pcl/segmentation/euclidean_cluster_comparator.h>
#include <pcl/segmentation/extract_clusters.h>
#include <pcl/segmentation/organized_connected_component_segmentation.h>
#include <pcl/segmentation/sac_segmentation.h>

#include <Eigen/Core>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <cstring>
#include <exception>
#include <filesystem>
#include <limits>
#include <memory>
#include <numbers>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <system_error>
#include <type_traits>
#include <utility>

#include "absl/container/flat_hash_map.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/string_view.h"

namespace odu::client {
namespace {

using Clock = std::chrono::steady_clock;
using Cloud = pcl::PointCloud<pcl::PointXYZ>;

double MsSince(Clock::time_point start) {
  return std::chrono::duration<double, std::milli>(Clock::now() - start).count();
}

bool Finite(double v) { return std::isfinite(v); }

absl::Status BadOption(absl::string_view field, double value, absl::string_view rule) {
  return absl::InvalidArgumentError(
      absl::StrCat("RoiOptions.", field, " is ", value, "; must be ", rule));
}

constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

// camera_from_cloud as R, t (identity when unset).
struct Rigid {
  Eigen::Matrix3d r = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
};

Rigid ToRigid(const std::optional<Pose>& pose) {
  Rigid rigid;
  if (!pose) return rigid;
  const Pose& m = *pose;
  rigid.r << m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10];
  rigid.t << m[3], m[7], m[11];
  return rigid;
}

absl::Status ValidatePose(const Pose& m) {
  for (double v : m) {
    if (!Finite(v)) {
      return absl::InvalidArgumentError(
          absl::StrCat("CloudView.camera_from_cloud has a non-finite entry (", v, ")"));
    }
  }
  if (m[12] != 0 || m[13] != 0 || m[14] != 0 || m[15] != 1) {
    return absl::InvalidArgumentError(absl::StrCat("CloudView.camera_from_cloud's last row is (",
                                                   m[12], ", ", m[13], ", ", m[14], ", ", m[15],
                                                   "); must be (0, 0, 0, 1)"));
  }
  const Rigid rigid = ToRigid(m);
  const double orthogonality =
      (rigid.r.transpose() * rigid.r - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
  const double det = rigid.r.determinant();
  if (orthogonality > 1e-4 || det < 0) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "CloudView.camera_from_cloud is not rigid: max |R^T R - I| = %g, det R = %g (must be a "
        "rotation: orthonormal, det +1)",
        orthogonality, det));
  }
  return absl::OkStatus();
}

absl::Status ValidateGrid(absl::string_view what, int width, int height) {
  if (width <= 0 || height <= 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(what, " is ", width, "x", height, "; it must have points"));
  }
  if (height == 1) {
    return absl::InvalidArgumentError(
        absl::StrCat(what, " is ", width,
                     "x1, an unorganized cloud (height 1); ROI extraction needs an "
                     "organized one (point index = pixel)"));
  }
  if (static_cast<int64_t>(width) * height > std::numeric_limits<int>::max() / 3) {
    return absl::InvalidArgumentError(
        absl::StrCat(what, " is ", width, "x", height, "; too many points for int indices"));
  }
  return absl::OkStatus();
}

// The table plane n . p + d = 0 (n unit) and its inliers among the valid points.
struct Plane {
  Eigen::Vector3d n = Eigen::Vector3d::UnitZ();
  double d = 0;
  double Height(const pcl::PointXYZ& p) const {
    return n.x() * p.x + n.y() * p.y + n.z() * p.z + d;
  }
};

std::vector<int> PlaneInliers(const Cloud& cloud, const std::vector<int>& valid, const Plane& plane,
                              double distance) {
  std::vector<int> inliers;
  inliers.reserve(valid.size());
  for (int i : valid) {
    if (std::abs(plane.Height(cloud[i])) <= distance) inliers.push_back(i);
  }
  return inliers;
}

// Least-squares plane through the points (the eigenvector of the smallest covariance eigenvalue).
Plane FitPlane(const Cloud& cloud, const std::vector<int>& indices) {
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (int i : indices) mean += cloud[i].getVector3fMap().cast<double>();
  mean /= static_cast<double>(indices.size());
  Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
  for (int i : indices) {
    const Eigen::Vector3d q = cloud[i].getVector3fMap().cast<double>() - mean;
    cov += q * q.transpose();
  }
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> solver(cov);
  Plane plane;
  plane.n = solver.eigenvectors().col(0).normalized();
  plane.d = -plane.n.dot(mean);
  return plane;
}

double AngleDeg(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  const double c = std::clamp(std::abs(a.normalized().dot(b.normalized())), 0.0, 1.0);
  return std::acos(c) * 180.0 / std::numbers::pi;
}

// A convex polygon as the intersection of its edges' inner half-planes: a point is inside with a
// margin when it is at least that far inside every edge. O(vertices), exits at the first edge.
class ConvexPolygon {
 public:
  explicit ConvexPolygon(const std::vector<cv::Point2f>& vertices) {
    const size_t n = vertices.size();
    double area2 = 0;
    for (size_t k = 0; k < n; ++k) {
      const cv::Point2f& a = vertices[k];
      const cv::Point2f& b = vertices[(k + 1) % n];
      area2 += static_cast<double>(a.x) * b.y - static_cast<double>(b.x) * a.y;
    }
    const double sign = area2 >= 0 ? 1 : -1;  // counter-clockwise: the inside is on the left
    for (size_t k = 0; k < n && n >= 3; ++k) {
      const cv::Point2f& a = vertices[k];
      const cv::Point2f& b = vertices[(k + 1) % n];
      const double dx = b.x - a.x, dy = b.y - a.y, length = std::hypot(dx, dy);
      if (length == 0) continue;
      Edge e;
      e.nx = -sign * dy / length;  // unit normal pointing inside
      e.ny = sign * dx / length;
      e.c = e.nx * a.x + e.ny * a.y;
      edges_.push_back(e);
    }
  }
  bool Inside(const cv::Point2f& p, double margin) const {
    if (edges_.empty()) return false;
    for (const Edge& e : edges_) {
      if (e.nx * p.x + e.ny * p.y - e.c < margin) return false;
    }
    return true;
  }

 private:
  struct Edge {
    double nx, ny, c;
  };
  std::vector<Edge> edges_;
};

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

// kOrganizedGrid: a candidate joins the candidates within `window` pixels (half the window is
// scanned; the other half scans it) that are closer than the tolerance in 3D.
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

// Occlusion merge (beyond the paper). An object partly hidden behind a nearer one is seen as two
// (or more) clusters, one each side of the occluder. Each grid row and column is cut into runs of
// one label (a cluster, or "other": the table, a point outside the prism or the depth range),
// skipping missing depth (NaN: the sensor's shadow beside an occluder neither proves nor
// disproves anything). Runs A, ..., B of two clusters make a *bridge* between A and B when the
// runs between them (at most kMaxRunsBetween) are of other clusters and at least kFrontShare of
// those points lie in front of the straight line from A's last point to B's first (nearer to the
// camera by more than `margin`). Seeing the table or anything behind between A and B proves they
// are apart; seeing only nearer objects means they may continue behind them. A and B are joined
// when at least `min_lines` rows and columns (each counted once per pair) bridge them. Returns
// the groups of two or more joined clusters (transitively), each ascending, in order of its first
// cluster.
constexpr double kFrontShare = 0.8;
constexpr int kMaxRunsBetween = 3;

struct Run {
  int label = -1;  // cluster, -1 for "other"
  int begin = 0;   // its points in the line's point list: [begin, end)
  int end = 0;
};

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

// kOrganizedPcl. The comparator's label filter is not used: in PCL 1.13 its "exclude" set acts as
// an include set (compare() returns false for labels *not* in it), so the non-candidates are
// masked out as NaN instead, which every comparison rejects.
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

// kKdTree.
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

absl::StatusOr<std::string> EncodeCrop(const CloudView& view, const cv::Rect& rect, int quality) {
  try {
    const cv::Mat image(view.height, view.width, CV_8UC3, const_cast<uint8_t*>(view.rgb));
    cv::Mat bgr;
    cv::cvtColor(image(rect), bgr, cv::COLOR_RGB2BGR);
    std::vector<uchar> buffer;
    if (!cv::imencode(".jpg", bgr, buffer, {cv::IMWRITE_JPEG_QUALITY, quality})) {
      return absl::InternalError(
          absl::StrCat("cv::imencode failed on a ", rect.width, "x", rect.height, " crop"));
    }
    return std::string(buffer.begin(), buffer.end());
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("JPEG encoding of a ", rect.width, "x", rect.height,
                                            " crop failed: ", e.what()));
  }
}

absl::StatusOr<RoiResult> ExtractRoisUnchecked(const CloudView& view, const Intrinsics& intrinsics,
                                               const RoiOptions& options) {
  const auto start = Clock::now();
  RoiResult result;
  const int width = view.width;
  const int height = view.height;
  const int num_pixels = width * height;
  const Rigid camera_from_cloud = ToRigid(view.camera_from_cloud);

  // --- Range filter, into an organized PCL cloud (NaN = dropped) in the cloud's frame.
  auto stage = Clock::now();
  pcl::PointXYZ nan_point;
  nan_point.x = nan_point.y = nan_point.z = kNaN;
  auto cloud = std::make_shared<Cloud>(width, height, nan_point);
  cloud->is_dense = false;
  std::vector<int> valid;
  valid.reserve(num_pixels);
  const Eigen::Vector3d depth_row = camera_from_cloud.r.row(2).transpose();
  const double depth_offset = camera_from_cloud.t.z();
  // For the occlusion merge: every point's depth along the camera's axis, NaN where there is no
  // point. Points the range filter drops keep theirs: they are "other" (seen between two
  // clusters, they keep them apart).
  const bool merge = options.occlusion_merge != OcclusionMerge::kOff;
  std::vector<float> depth(merge ? num_pixels : 0, kNaN);
  for (int i = 0; i < num_pixels; ++i) {
    const float* p = view.xyz + 3 * static_cast<std::ptrdiff_t>(i);
    if (!std::isfinite(p[0]) || !std::isfinite(p[1]) || !std::isfinite(p[2])) continue;
    const double z =
        depth_row.x() * p[0] + depth_row.y() * p[1] + depth_row.z() * p[2] + depth_offset;
    if (merge) depth[i] = static_cast<float>(z);
    if (!(z > 0) || z < options.min_depth || z > options.max_depth) continue;
    pcl::PointXYZ& q = (*cloud)[i];
    q.x = p[0];
    q.y = p[1];
    q.z = p[2];
    valid.push_back(i);
  }
  result.timings.filter_ms = MsSince(stage);

  // --- Table plane.
  stage = Clock::now();
  const int num_valid = static_cast<int>(valid.size());
  if (num_valid < options.min_table_points) {
    return absl::FailedPreconditionError(absl::StrCat(
        "no table: ", num_valid, " points in the depth range [", options.min_depth, ", ",
        options.max_depth, "] m, fewer than min_table_points (", options.min_table_points, ")"));
  }
  auto sample = std::make_shared<pcl::Indices>();
  const int stride = (num_valid + options.plane_samples - 1) / options.plane_samples;
  for (int k = 0; k < num_valid; k += stride) sample->push_back(valid[k]);
  Eigen::Vector3d up = Eigen::Vector3d::Zero();
  if (options.up)
    up = Eigen::Vector3d((*options.up)[0], (*options.up)[1], (*options.up)[2]).normalized();

  pcl::SACSegmentation<pcl::PointXYZ> ransac;
  ransac.setOptimizeCoefficients(false);  // refit below on all points, not on the sample
  if (options.up) {
    ransac.setModelType(pcl::SACMODEL_PERPENDICULAR_PLANE);  // normal parallel to the axis
    ransac.setAxis(up.cast<float>());
    ransac.setEpsAngle(options.max_tilt_deg * std::numbers::pi / 180.0);
  } else {
    ransac.setModelType(pcl::SACMODEL_PLANE);
  }
  ransac.setMethodType(pcl::SAC_RANSAC);
  ransac.setDistanceThreshold(options.plane_distance);
  ransac.setMaxIterations(options.plane_iterations);
  ransac.setInputCloud(cloud);
  ransac.setIndices(sample);
  pcl::PointIndices sample_inliers;
  pcl::ModelCoefficients coefficients;
  ransac.segment(sample_inliers, coefficients);
  if (sample_inliers.indices.size() < 3 || coefficients.values.size() != 4) {
    return absl::FailedPreconditionError(absl::StrCat(
        "no table: RANSAC found no plane", options.up ? " within max_tilt_deg of `up`" : "",
        " among ", sample->size(), " sampled points"));
  }
  Plane plane;
  plane.n = Eigen::Vector3d(coefficients.values[0], coefficients.values[1], coefficients.values[2]);
  const double norm = plane.n.norm();
  plane.n /= norm;
  plane.d = coefficients.values[3] / norm;
  std::vector<int> table = PlaneInliers(*cloud, valid, plane, options.plane_distance);
  if (table.size() >= 3) {
    const Plane refit = FitPlane(*cloud, table);
    if (!options.up || AngleDeg(refit.n, up) <= options.max_tilt_deg) {
      plane = refit;
      table = PlaneInliers(*cloud, valid, plane, options.plane_distance);
    }
  }
  if (static_cast<int>(table.size()) < options.min_table_points) {
    return absl::FailedPreconditionError(absl::StrCat(
        "no table: the best plane", options.up ? " within max_tilt_deg of `up`" : "", " has ",
        table.size(), " inliers, fewer than min_table_points (", options.min_table_points, ")"));
  }
  // "Above" is the objects' side: along `up`, or else towards the camera.
  const Eigen::Vector3d camera_centre = -camera_from_cloud.r.transpose() * camera_from_cloud.t;
  const bool flip = options.up ? plane.n.dot(up) < 0 : plane.n.dot(camera_centre) + plane.d < 0;
  if (flip) {
    plane.n = -plane.n;
    plane.d = -plane.d;
  }
  result.table.normal = {plane.n.x(), plane.n.y(), plane.n.z()};
  result.table.offset = plane.d;
  result.table.num_inliers = static_cast<int>(table.size());
  result.timings.plane_ms = MsSince(stage);

  // --- Prism over the table's convex hull, in 2D plane coordinates (e1, e2) about the table's
  // first inlier (keeps the floats small).
  stage = Clock::now();
  const Eigen::Vector3d e1 = plane.n.unitOrthogonal();
  const Eigen::Vector3d e2 = plane.n.cross(e1);
  const Eigen::Vector3d origin = (*cloud)[table.front()].getVector3fMap().cast<double>();
  auto to_plane = [&](const pcl::PointXYZ& p) {
    const Eigen::Vector3d q = p.getVector3fMap().cast<double>() - origin;
    return cv::Point2f(static_cast<float>(q.dot(e1)), static_cast<float>(q.dot(e2)));
  };
  // Only the first and last table point of every grid row and column can be a hull vertex: the
  // table is (nearly) a plane seen through a perspective camera, a projective map of the plane
  // that keeps it convex, so a vertex of its hull is extreme along its row. This gives the hull
  // of <= 2 (width + height) points instead of all of them (~150k).
  std::vector<int> row_first(height, -1), row_last(height, -1);
  std::vector<int> col_first(width, -1), col_last(width, -1);
  for (int i : table) {  // ascending: row-major order
    const int u = i % width, v = i / width;
    if (row_first[v] < 0) row_first[v] = i;
    row_last[v] = i;
    if (col_first[u] < 0) col_first[u] = i;
    col_last[u] = i;
  }
  std::vector<cv::Point2f> extremes;
  for (const std::vector<int>* side : {&row_first, &row_last, &col_first, &col_last}) {
    for (int i : *side) {
      if (i >= 0) extremes.push_back(to_plane((*cloud)[i]));
    }
  }
  std::vector<cv::Point2f> hull;
  cv::convexHull(extremes, hull);
  result.table.hull_vertices = static_cast<int>(hull.size());
  const ConvexPolygon hull_test(hull);
  std::vector<uint8_t> candidate(num_pixels, 0);
  std::vector<int> candidates;
  for (int i : valid) {
    const double h = plane.Height((*cloud)[i]);
    if (h < options.min_height || h > options.max_height) continue;
    if (!hull_test.Inside(to_plane((*cloud)[i]), options.hull_margin)) continue;
    candidate[i] = 1;
    candidates.push_back(i);
  }
  result.timings.prism_ms = MsSince(stage);

  // --- Euclidean clusters.
  stage = Clock::now();
  std::vector<std::vector<int>> clusters;
  switch (options.cluster_method) {
    case ClusterMethod::kOrganizedGrid:
      clusters =
          GridClusters(*cloud, candidate, options.cluster_tolerance, options.organized_window);
      break;
    case ClusterMethod::kOrganizedPcl:
      clusters = PclOrganizedClusters(*cloud, candidates, options.cluster_tolerance);
      break;
    case ClusterMethod::kKdTree:
      clusters = KdTreeClusters(cloud, candidates, options);
      break;
  }
  // Occlusion merge: the groups of clusters seen round a nearer object (before the size filter:
  // the parts of an object may each be small).
  std::vector<std::vector<int>> groups;
  if (merge) {
    groups = OccludedGroups(clusters, depth, width, height, options.cluster_tolerance,
                            options.occlusion_min_lines);
  }
  // What becomes a ROI: each cluster (unless replaced by its group's union), and each group's
  // union; `parts` are the clusters a union joins.
  struct Candidate {
    std::vector<int> indices;
    std::vector<int> parts;  // a union's clusters
    int cluster = -1;        // the cluster it is; -1 for a union
  };
  std::vector<Candidate> chosen;
  std::vector<uint8_t> replaced(clusters.size(), 0);
  for (const std::vector<int>& group : groups) {
    Candidate joined;
    for (int c : group) {
      joined.indices.insert(joined.indices.end(), clusters[c].begin(), clusters[c].end());
      if (options.occlusion_merge == OcclusionMerge::kReplace) replaced[c] = 1;
    }
    std::sort(joined.indices.begin(), joined.indices.end());
    joined.parts = group;
    chosen.push_back(std::move(joined));
  }
  for (std::size_t c = 0; c < clusters.size(); ++c) {
    if (!replaced[c]) chosen.push_back({std::move(clusters[c]), {}, static_cast<int>(c)});
  }
  std::erase_if(chosen, [&](const Candidate& c) {
    const int n = static_cast<int>(c.indices.size());
    return n < options.min_cluster_points || n > options.max_cluster_points;
  });
  // Largest first; a union before its parts; then the order of the first point.
  std::sort(chosen.begin(), chosen.end(), [](const Candidate& a, const Candidate& b) {
    if (a.indices.size() != b.indices.size()) return a.indices.size() > b.indices.size();
    return a.indices.front() < b.indices.front();
  });
  result.timings.clusters_ms = MsSince(stage);

  // --- Boxes, crops.
  stage = Clock::now();
  std::vector<int> roi_of_cluster(clusters.size(), -1);
  std::vector<std::vector<int>> parts_of_roi;
  for (Candidate& chosen_one : chosen) {
    std::vector<int>& cluster = chosen_one.indices;
    int u0 = std::numeric_limits<int>::max(), v0 = u0;
    int u1 = std::numeric_limits<int>::min(), v1 = u1;
    Eigen::Vector3d sum = Eigen::Vector3d::Zero();
    for (int i : cluster) {
      const Eigen::Vector3d p = (*cloud)[i].getVector3fMap().cast<double>();
      sum += p;
      int u = i % width;
      int v = i / width;
      if (options.box_source == BoxSource::kProjection) {
        const Eigen::Vector3d c = camera_from_cloud.r * p + camera_from_cloud.t;
        // z >= min_depth > 0 here; clamp before the int conversion so far-off points stay defined.
        const double pu = std::clamp(intrinsics.fx * c.x() / c.z() + intrinsics.cx, -1e6, 1e6);
        const double pv = std::clamp(intrinsics.fy * c.y() / c.z() + intrinsics.cy, -1e6, 1e6);
        u = static_cast<int>(std::lround(pu));
        v = static_cast<int>(std::lround(pv));
      }
      u0 = std::min(u0, u);
      u1 = std::max(u1, u);
      v0 = std::min(v0, v);
      v1 = std::max(v1, v);
    }
    // The tight box, clamped (projected points may fall outside the image).
    const int bx0 = std::max(u0, 0), by0 = std::max(v0, 0);
    const int bx1 = std::min(u1 + 1, width), by1 = std::min(v1 + 1, height);
    if (bx1 <= bx0 || by1 <= by0) continue;  // the cluster is not in the image
    Roi roi;
    roi.points_box = {bx0, by0, bx1 - bx0, by1 - by0};
    const int pad_x = options.padding_px +
                      static_cast<int>(std::lround(options.padding_fraction * (u1 + 1 - u0)));
    const int pad_y = options.padding_px +
                      static_cast<int>(std::lround(options.padding_fraction * (v1 + 1 - v0)));
    roi.x = std::max(bx0 - pad_x, 0);
    roi.y = std::max(by0 - pad_y, 0);
    roi.width = std::min(bx1 + pad_x, width) - roi.x;
    roi.height = std::min(by1 + pad_y, height) - roi.y;
    roi.num_points = static_cast<int>(cluster.size());
    const Eigen::Vector3d centroid = sum / static_cast<double>(cluster.size());
    roi.centroid = {static_cast<float>(centroid.x()), static_cast<float>(centroid.y()),
                    static_cast<float>(centroid.z())};
    roi.indices = std::move(cluster);
    if (view.rgb != nullptr) {
      absl::StatusOr<std::string> jpeg =
          EncodeCrop(view, cv::Rect(roi.x, roi.y, roi.width, roi.height), options.jpeg_quality);
      if (!jpeg.ok()) return jpeg.status();
      roi.jpeg = *std::move(jpeg);
    }
    if (chosen_one.cluster >= 0) {
      roi_of_cluster[chosen_one.cluster] = static_cast<int>(result.rois.size());
    }
    roi.occlusion_union = chosen_one.cluster < 0;
    parts_of_roi.push_back(std::move(chosen_one.parts));
    result.rois.push_back(std::move(roi));
  }
  // A union's parts as ROI indices (parts dropped by the size filter are not listed).
  for (std::size_t r = 0; r < result.rois.size(); ++r) {
    for (int c : parts_of_roi[r]) {
      if (roi_of_cluster[c] >= 0) result.rois[r].parts.push_back(roi_of_cluster[c]);
    }
    std::sort(result.rois[r].parts.begin(), result.rois[r].parts.end());
  }
  result.timings.crop_ms = MsSince(stage);
  result.timings.total_ms = MsSince(start);
  return result;
}

// The `label` field, whatever its integer type (mOSD's is U4; other tools write U2 or F4).
absl::Status ReadLabels(const pcl::PCLPointCloud2& blob, std::vector<uint32_t>& labels) {
  const auto field = std::find_if(blob.fields.begin(), blob.fields.end(),
                                  [](const pcl::PCLPointField& f) { return f.name == "label"; });
  const std::size_t n = static_cast<std::size_t>(blob.width) * blob.height;
  labels.assign(n, 0);
  const uint8_t* data = blob.data.data() + field->offset;
  auto read = [&]<typename T>(T) {
    for (std::size_t i = 0; i < n; ++i) {
      T value;
      std::memcpy(&value, data + i * blob.point_step, sizeof(T));
      // Negative and NaN labels read as 0, "no label".
      if constexpr (std::is_floating_point_v<T>) {
        labels[i] = value >= 0 && value < 4e9f ? static_cast<uint32_t>(value) : 0;
      } else if constexpr (std::is_signed_v<T>) {
        labels[i] = value >= 0 ? static_cast<uint32_t>(value) : 0;
      } else {
        labels[i] = value;
      }
    }
  };
  switch (field->datatype) {
    case pcl::PCLPointField::UINT8:
      read(uint8_t{});
      break;
    case pcl::PCLPointField::UINT16:
      read(uint16_t{});
      break;
    case pcl::PCLPointField::UINT32:
      read(uint32_t{});
      break;
    case pcl::PCLPointField::INT8:
      read(int8_t{});
      break;
    case pcl::PCLPointField::INT16:
      read(int16_t{});
      break;
    case pcl::PCLPointField::INT32:
      read(int32_t{});
      break;
    case pcl::PCLPointField::FLOAT32:
      read(float{});
      break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("the label field has PCL datatype ",
                                                     static_cast<int>(field->datatype),
                                                     "; expected an integer or float32"));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status Intrinsics::Validate() const {
  const std::pair<const char*, double> fields[] = {{"fx", fx}, {"fy", fy}, {"cx", cx}, {"cy", cy}};
  for (const auto& [name, value] : fields) {
    if (!Finite(value)) {
      return absl::InvalidArgumentError(
          absl::StrCat("Intrinsics.", name, " is ", value, "; must be finite"));
    }
  }
  if (!(fx > 0))
    return absl::InvalidArgumentError(absl::StrCat("Intrinsics.fx is ", fx, "; must be > 0"));
  if (!(fy > 0))
    return absl::InvalidArgumentError(absl::StrCat("Intrinsics.fy is ", fy, "; must be > 0"));
  return absl::OkStatus();
}

absl::Status RoiOptions::Validate() const {
  if (!(Finite(min_depth) && min_depth >= 0)) return BadOption("min_depth", min_depth, ">= 0");
  if (!(Finite(max_depth) && max_depth > min_depth)) {
    return BadOption("max_depth", max_depth, absl::StrCat("> min_depth (", min_depth, ")"));
  }
  if (!(Finite(plane_distance) && plane_distance > 0)) {
    return BadOption("plane_distance", plane_distance, "> 0");
  }
  if (plane_iterations < 1) return BadOption("plane_iterations", plane_iterations, ">= 1");
  if (plane_samples < 3) return BadOption("plane_samples", plane_samples, ">= 3");
  if (min_table_points < 3) return BadOption("min_table_points", min_table_points, ">= 3");

  if (up) {
    const auto& u = *up;
    const double norm2 = u[0] * u[0] + u[1] * u[1] + u[2] * u[2];
    if (!(Finite(norm2) && norm2 > 0)) {
      return absl::InvalidArgumentError(absl::StrCat("RoiOptions.up is (", u[0], ", ", u[1], ", ",
                                                     u[2], "); must be finite and non-zero"));
    }
  }
  if (!(Finite(max_tilt_deg) && max_tilt_deg > 0 && max_tilt_deg < 90)) {
    return BadOption("max_tilt_deg", max_tilt_deg, "in (0, 90)");
  }
  if (!(Finite(min_height) && min_height >= 0)) return BadOption("min_height", min_height, ">= 0");
  if (!(Finite(max_height) && max_height > min_height)) {
    return BadOption("max_height", max_height, absl::StrCat("> min_height (", min_height, ")"));
  }
  if (!(Finite(hull_margin) && hull_margin >= 0))
    return BadOption("hull_margin", hull_margin, ">= 0");
  switch (cluster_method) {
    case ClusterMethod::kOrganizedGrid:
    case ClusterMethod::kOrganizedPcl:
    case ClusterMethod::kKdTree:
      break;
    default:
      return BadOption("cluster_method", static_cast<int>(cluster_method), "a ClusterMethod");
  }
  if (!(Finite(cluster_tolerance) && cluster_tolerance > 0)) {
    return BadOption("cluster_tolerance", cluster_tolerance, "> 0");
  }
  if (organized_window < 1 || organized_window > 8) {
    return BadOption("organized_window", organized_window, "in [1, 8]");
  }
  switch (occlusion_merge) {
    case OcclusionMerge::kOff:
    case OcclusionMerge::kAddUnion:
    case OcclusionMerge::kReplace:
      break;
    default:
      return BadOption("occlusion_merge", static_cast<int>(occlusion_merge), "an OcclusionMerge");
  }
  if (occlusion_min_lines < 1) {
    return BadOption("occlusion_min_lines", occlusion_min_lines, ">= 1");
  }
  if (min_cluster_points < 1) return BadOption("min_cluster_points", min_cluster_points, ">= 1");
  if (max_cluster_points < min_cluster_points) {
    return BadOption("max_cluster_points", max_cluster_points,
                     absl::StrCat(">= min_cluster_points (", min_cluster_points, ")"));
  }
  switch (box_source) {
    case BoxSource::kPointIndex:
    case BoxSource::kProjection:
      break;
    default:
      return BadOption("box_source", static_cast<int>(box_source), "a BoxSource");
  }
  if (padding_px < 0) return BadOption("padding_px", padding_px, ">= 0");
  if (!(Finite(padding_fraction) && padding_fraction >= 0)) {
    return BadOption("padding_fraction", padding_fraction, ">= 0");
  }
  if (jpeg_quality < 1 || jpeg_quality > 100) {
    return BadOption("jpeg_quality", jpeg_quality, "in [1, 100]");
  }
  return absl::OkStatus();
}

absl::StatusOr<RoiResult> ExtractRois(const CloudView& cloud, const Intrinsics& intrinsics,
                                      const RoiOptions& options) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  if (absl::Status s = intrinsics.Validate(); !s.ok()) return s;
  if (absl::Status s = ValidateGrid("CloudView", cloud.width, cloud.height); !s.ok()) return s;
  if (cloud.xyz == nullptr) return absl::InvalidArgumentError("CloudView.xyz is null");
  if (cloud.camera_from_cloud) {
    if (absl::Status s = ValidatePose(*cloud.camera_from_cloud); !s.ok()) return s;
  }
  try {
    return ExtractRoisUnchecked(cloud, intrinsics, options);
  } catch (const std::exception& e) {  // PCL throws (pcl::PCLException, std::bad_alloc)
    return absl::InternalError(absl::StrCat("ROI extraction failed: ", e.what()));
  }
}

absl::StatusOr<RoiResult> ExtractRoisFromDepth(const DepthView& depth, const Intrinsics& intrinsics,
                                               const RoiOptions& options) {
  const auto start = Clock::now();
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  if (absl::Status s = intrinsics.Validate(); !s.ok()) return s;
  if (absl::Status s = ValidateGrid("DepthView", depth.width, depth.height); !s.ok()) return s;
  if ((depth.depth_u16 == nullptr) == (depth.depth_f32 == nullptr)) {
    return absl::InvalidArgumentError(
        "DepthView needs exactly one of depth_u16 and depth_f32 (both are null or both are set)");
  }
  if (!(Finite(depth.metres_per_unit) && depth.metres_per_unit > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("DepthView.metres_per_unit is ", depth.metres_per_unit, "; must be > 0"));
  }
  std::vector<float> xyz;
  try {
    xyz.assign(3 * static_cast<std::size_t>(depth.width) * depth.height, kNaN);
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError(
        absl::StrCat("no memory for a ", depth.width, "x", depth.height, " cloud"));
  }
  for (int v = 0; v < depth.height; ++v) {
    const double y_per_z = (v - intrinsics.cy) / intrinsics.fy;
    for (int u = 0; u < depth.width; ++u) {
      const size_t i = static_cast<size_t>(v) * depth.width + u;
      const double raw = depth.depth_u16 != nullptr ? depth.depth_u16[i] : depth.depth_f32[i];
      if (!(raw > 0) || !Finite(raw)) continue;
      const double z = raw * depth.metres_per_unit;
      xyz[3 * i] = static_cast<float>((u - intrinsics.cx) / intrinsics.fx * z);
      xyz[3 * i + 1] = static_cast<float>(y_per_z * z);
      xyz[3 * i + 2] = static_cast<float>(z);
    }
  }
  const double conversion_ms = MsSince(start);
  CloudView view;
  view.width = depth.width;
  view.height = depth.height;
  view.xyz = xyz.data();
  view.rgb = depth.rgb;
  absl::StatusOr<RoiResult> result = ExtractRois(view, intrinsics, options);
  if (result.ok()) {
    result->timings.filter_ms += conversion_ms;
    result->timings.total_ms += conversion_ms;
  }
  return result;
}

CloudView LoadedCloud::View() const {
  CloudView view;
  view.width = width;
  view.height = height;
  view.xyz = xyz.data();
  view.rgb = rgb.empty() ? nullptr : rgb.data();
  return view;
}

absl::StatusOr<LoadedCloud> LoadPcd(const std::string& path) {
  std::error_code error;
  if (!std::filesystem::is_regular_file(path, error)) {
    return absl::NotFoundError(absl::StrCat("no PCD file at ", path));
  }
  try {
    pcl::PCDReader reader;
    pcl::PCLPointCloud2 header;
    Eigen::Vector4f origin;
    Eigen::Quaternionf orientation;
    int version = 0, data_type = 0;
    unsigned int data_index = 0;
    // The header first: an unorganized cloud is refused without reading its points.
    if (reader.readHeader(path, header, origin, orientation, version, data_type, data_index) < 0) {
      return absl::DataLossError(absl::StrCat(path, ": not a readable PCD header"));
    }
    if (header.fields.empty() || header.width == 0 || header.height == 0) {
      return absl::DataLossError(absl::StrCat(path, ": no fields or no points in the PCD header (",
                                              header.fields.size(), " fields, WIDTH ", header.width,
                                              " HEIGHT ", header.height, ")"));
    }
    if (header.height == 1) {
      return absl::FailedPreconditionError(absl::StrCat(
          path, " is unorganized (WIDTH ", header.width, " HEIGHT ", header.height,
          "): ROI extraction needs an organized cloud, whose point index is its pixel"));
    }
    auto has_field = [&](absl::string_view name) {
      return std::any_of(header.fields.begin(), header.fields.end(),
                         [&](const pcl::PCLPointField& f) { return f.name == name; });
    };
    if (!has_field("x") || !has_field("y") || !has_field("z")) {
      return absl::FailedPreconditionError(absl::StrCat(path, " has no x y z fields"));
    }
    pcl::PCLPointCloud2 blob;
    if (reader.read(path, blob) < 0) {
      return absl::DataLossError(absl::StrCat(path, ": PCL could not read the points"));
    }
    LoadedCloud loaded;
    loaded.width = static_cast<int>(blob.width);
    loaded.height = static_cast<int>(blob.height);
    const std::size_t n = static_cast<std::size_t>(blob.width) * blob.height;
    loaded.xyz.resize(3 * n);
    if (has_field("rgb") || has_field("rgba")) {
      pcl::PointCloud<pcl::PointXYZRGBA> points;
      pcl::fromPCLPointCloud2(blob, points);
      loaded.rgb.resize(3 * n);
      for (std::size_t i = 0; i < n; ++i) {
        const auto& p = points[i];
        loaded.xyz[3 * i] = p.x;
        loaded.xyz[3 * i + 1] = p.y;
        loaded.xyz[3 * i + 2] = p.z;
        loaded.rgb[3 * i] = p.r;
        loaded.rgb[3 * i + 1] = p.g;
        loaded.rgb[3 * i + 2] = p.b;
      }
    } else {
      pcl::PointCloud<pcl::PointXYZ> points;
      pcl::fromPCLPointCloud2(blob, points);
      for (std::size_t i = 0; i < n; ++i) {
        loaded.xyz[3 * i] = points[i].x;
        loaded.xyz[3 * i + 1] = points[i].y;
        loaded.xyz[3 * i + 2] = points[i].z;
      }
    }
    if (has_field("label")) {
      absl::Status s = ReadLabels(blob, loaded.labels);
      if (!s.ok()) return absl::Status(s.code(), absl::StrCat(path, ": ", s.message()));
    }
    return loaded;
  } catch (const std::exception& e) {
    return absl::DataLossError(absl::StrCat(path, ": reading failed: ", e.what()));
  }
}

}  // namespace odu::client
