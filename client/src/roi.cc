// ROI extraction (ODUfinder paper, sec. IV-A): the options' and inputs' validation and the
// stages of ExtractRois, from the range filter to the JPEG crops; see roi.h for the contract. The
// table's geometry is in roi_geometry.cc, the clustering and occlusion merge in roi_clusters.cc,
// PCD reading in pcd_io.cc. PCL and OpenCV stay in these files.
#include "odu/client/roi.h"

#include <pcl/ModelCoefficients.h>
#include <pcl/PointIndices.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/sample_consensus/method_types.h>
#include <pcl/sample_consensus/model_types.h>
#include <pcl/segmentation/sac_segmentation.h>

#include <Eigen/Core>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <exception>
#include <limits>
#include <memory>
#include <new>
#include <numbers>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <utility>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/string_view.h"
#include "roi_clusters.h"
#include "roi_geometry.h"

namespace odu::client {
namespace {

using internal::AngleDeg;
using internal::AttachPending;
using internal::Cloud;
using internal::ConcaveCreases;
using internal::ConvexPolygon;
using internal::FitPlane;
using internal::GridClusters;
using internal::KdTreeClusters;
using internal::kNaN;
using internal::OccludedGroups;
using internal::PclOrganizedClusters;
using internal::Plane;
using internal::PlaneInliers;
using internal::Tolerance;

using Clock = std::chrono::steady_clock;

double MsSince(Clock::time_point start) {
  return std::chrono::duration<double, std::milli>(Clock::now() - start).count();
}

bool Finite(double v) { return std::isfinite(v); }

absl::Status BadOption(absl::string_view field, double value, absl::string_view rule) {
  return absl::InvalidArgumentError(
      absl::StrCat("RoiOptions.", field, " is ", value, "; must be ", rule));
}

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

// --- ExtractRoisUnchecked's stages, in the order it runs them. Each hands its output to the later
// stages as a small struct, which they borrow (or, the clusters, take over): nothing is copied.

// The range filter's output.
struct FilteredCloud {
  // Organized, in the cloud's frame; NaN where there is no point or it is out of the depth range.
  std::shared_ptr<Cloud> cloud;
  std::vector<int> valid;  // the points in range, ascending
  // For the occlusion merge (empty without it): every point's depth along the camera's axis, NaN
  // where there is no point. Points the range filter drops keep theirs: they are "other" (seen
  // between two clusters, they keep them apart).
  std::vector<float> depth;
};

// Range filter, into an organized PCL cloud (NaN = dropped) in the cloud's frame.
FilteredCloud FilterRange(const CloudView& view, const Rigid& camera_from_cloud,
                          const RoiOptions& options) {
  const int width = view.width;
  const int height = view.height;
  const int num_pixels = width * height;
  FilteredCloud filtered;
  pcl::PointXYZ nan_point;
  nan_point.x = nan_point.y = nan_point.z = kNaN;
  filtered.cloud = std::make_shared<Cloud>(width, height, nan_point);
  Cloud& cloud = *filtered.cloud;
  cloud.is_dense = false;
  std::vector<int>& valid = filtered.valid;
  valid.reserve(num_pixels);
  const Eigen::Vector3d depth_row = camera_from_cloud.r.row(2).transpose();
  const double depth_offset = camera_from_cloud.t.z();
  const bool merge = options.occlusion_merge != OcclusionMerge::kOff;
  std::vector<float>& depth = filtered.depth;
  depth.assign(merge ? num_pixels : 0, kNaN);
  for (int i = 0; i < num_pixels; ++i) {
    const float* p = view.xyz + 3 * static_cast<std::ptrdiff_t>(i);
    if (!std::isfinite(p[0]) || !std::isfinite(p[1]) || !std::isfinite(p[2])) continue;
    const double z =
        depth_row.x() * p[0] + depth_row.y() * p[1] + depth_row.z() * p[2] + depth_offset;
    if (merge) depth[i] = static_cast<float>(z);
    if (!(z > 0) || z < options.min_depth || z > options.max_depth) continue;
    pcl::PointXYZ& q = cloud[i];
    q.x = p[0];
    q.y = p[1];
    q.z = p[2];
    valid.push_back(i);
  }
  return filtered;
}

// The table plane's first estimate: RANSAC on every k-th valid point (at most plane_samples), its
// coefficients as they come (FindTable refits them to all the inliers). `up` is unit, or zero when
// options.up is unset. FAILED_PRECONDITION when there are too few points or RANSAC finds no plane.
absl::StatusOr<Plane> RansacPlane(const FilteredCloud& filtered, const Eigen::Vector3d& up,
                                  const RoiOptions& options) {
  const std::vector<int>& valid = filtered.valid;
  const int num_valid = static_cast<int>(valid.size());
  if (num_valid < options.min_table_points) {
    return absl::FailedPreconditionError(absl::StrCat(
        "no table: ", num_valid, " points in the depth range [", options.min_depth, ", ",
        options.max_depth, "] m, fewer than min_table_points (", options.min_table_points, ")"));
  }
  auto sample = std::make_shared<pcl::Indices>();
  const int stride = (num_valid + options.plane_samples - 1) / options.plane_samples;
  for (int k = 0; k < num_valid; k += stride) sample->push_back(valid[k]);

  pcl::SACSegmentation<pcl::PointXYZ> ransac;
  ransac.setOptimizeCoefficients(false);  // FindTable refits on all points, not the sample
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
  ransac.setInputCloud(filtered.cloud);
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
  return plane;
}

// The table found.
struct Table {
  Plane plane;               // its normal points to the objects' side
  std::vector<int> inliers;  // the valid points within plane_distance of it, ascending
};

// Table plane: RANSAC, a least-squares refit to its inliers among all the valid points (kept when
// it is still within max_tilt_deg of `up`), and the normal turned to the objects' side.
// FAILED_PRECONDITION when there is no table.
absl::StatusOr<Table> FindTable(const FilteredCloud& filtered, const Rigid& camera_from_cloud,
                                const RoiOptions& options) {
  Eigen::Vector3d up = Eigen::Vector3d::Zero();
  if (options.up)
    up = Eigen::Vector3d((*options.up)[0], (*options.up)[1], (*options.up)[2]).normalized();
  absl::StatusOr<Plane> ransac_plane = RansacPlane(filtered, up, options);
  if (!ransac_plane.ok()) return ransac_plane.status();

  const Cloud& cloud = *filtered.cloud;
  const std::vector<int>& valid = filtered.valid;
  Table found;
  Plane& plane = found.plane;
  plane = *ransac_plane;
  std::vector<int>& inliers = found.inliers;
  inliers = PlaneInliers(cloud, valid, plane, options.plane_distance);
  if (inliers.size() >= 3) {
    const Plane refit = FitPlane(cloud, inliers);
    if (!options.up || AngleDeg(refit.n, up) <= options.max_tilt_deg) {
      plane = refit;
      inliers = PlaneInliers(cloud, valid, plane, options.plane_distance);
    }
  }
  if (static_cast<int>(inliers.size()) < options.min_table_points) {
    return absl::FailedPreconditionError(absl::StrCat(
        "no table: the best plane", options.up ? " within max_tilt_deg of `up`" : "", " has ",
        inliers.size(), " inliers, fewer than min_table_points (", options.min_table_points, ")"));
  }
  // "Above" is the objects' side: along `up`, or else towards the camera.
  const Eigen::Vector3d camera_centre = -camera_from_cloud.r.transpose() * camera_from_cloud.t;
  const bool flip = options.up ? plane.n.dot(up) < 0 : plane.n.dot(camera_centre) + plane.d < 0;
  if (flip) {
    plane.n = -plane.n;
    plane.d = -plane.d;
  }
  return found;
}

// 2D coordinates (e1, e2) in the table's plane about a point of the table (keeps the floats small).
struct PlaneFrame {
  Eigen::Vector3d origin;
  Eigen::Vector3d e1;
  Eigen::Vector3d e2;
  cv::Point2f ToPlane(const pcl::PointXYZ& p) const {
    const Eigen::Vector3d q = p.getVector3fMap().cast<double>() - origin;
    return cv::Point2f(static_cast<float>(q.dot(e1)), static_cast<float>(q.dot(e2)));
  }
};

// The convex hull of the table's inliers, in `frame`. Only the first and last table point of
// every grid row and column can be a hull vertex: the table is (nearly) a plane seen through a
// perspective camera, a projective map of the plane that keeps it convex, so a vertex of its hull
// is extreme along its row. This gives the hull of <= 2 (width + height) points instead of all of
// them (~150k).
std::vector<cv::Point2f> TableHull(const Cloud& cloud, const std::vector<int>& table,
                                   const PlaneFrame& frame) {
  const int width = static_cast<int>(cloud.width);
  const int height = static_cast<int>(cloud.height);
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
      if (i >= 0) extremes.push_back(frame.ToPlane(cloud[i]));
    }
  }
  std::vector<cv::Point2f> hull;
  cv::convexHull(extremes, hull);
  return hull;
}

// The object candidates: the valid points in the prism over the table's convex hull.
struct Prism {
  std::vector<uint8_t> candidate;  // one flag per point: 1 = in the prism
  std::vector<int> candidates;     // the same as indices, ascending
  int hull_vertices = 0;
};

// Prism over the table's convex hull, in 2D plane coordinates about the table's first inlier.
Prism PointsAboveTable(const FilteredCloud& filtered, const Table& table,
                       const RoiOptions& options) {
  const Cloud& cloud = *filtered.cloud;
  const Plane& plane = table.plane;
  PlaneFrame frame;
  frame.e1 = plane.n.unitOrthogonal();
  frame.e2 = plane.n.cross(frame.e1);
  frame.origin = cloud[table.inliers.front()].getVector3fMap().cast<double>();
  const std::vector<cv::Point2f> hull = TableHull(cloud, table.inliers, frame);
  Prism prism;
  prism.hull_vertices = static_cast<int>(hull.size());
  const ConvexPolygon hull_test(hull);
  prism.candidate.assign(cloud.size(), 0);
  for (int i : filtered.valid) {
    const double h = plane.Height(cloud[i]);
    if (h < options.min_height || h > options.max_height) continue;
    if (!hull_test.Inside(frame.ToPlane(cloud[i]), options.hull_margin)) continue;
    prism.candidate[i] = 1;
    prism.candidates.push_back(i);
  }
  return prism;
}

// Euclidean clusters of the candidates, by options.cluster_method; with the concave-crease cut,
// of the candidates off the creases, which then join the clusters that reach them.
std::vector<std::vector<int>> Clusters(const FilteredCloud& filtered, const Prism& prism,
                                       const Intrinsics& intrinsics, const Rigid& camera_from_cloud,
                                       const RoiOptions& options) {
  const Cloud& cloud = *filtered.cloud;
  Tolerance tolerance(options.cluster_tolerance);
  if (options.tolerance_depth_steps > 0) {
    std::vector<float> per_point2(cloud.size(), 0);
    const Eigen::Vector3d depth_row = camera_from_cloud.r.row(2).transpose();
    const double step = options.tolerance_depth_steps * options.depth_step_coefficient;
    for (int i : prism.candidates) {
      const double z =
          depth_row.dot(cloud[i].getVector3fMap().cast<double>()) + camera_from_cloud.t.z();
      const double t = std::max(options.cluster_tolerance, step * z * z);
      per_point2[i] = static_cast<float>(t * t);
    }
    tolerance = Tolerance(options.cluster_tolerance, std::move(per_point2));
  }
  const std::vector<uint8_t>* candidate = &prism.candidate;
  const std::vector<int>* candidates = &prism.candidates;
  std::vector<uint8_t> crease, off_crease;
  std::vector<int> off_crease_list;
  if (options.crease_angle_deg > 0) {
    const Eigen::Vector3d camera_centre = -camera_from_cloud.r.transpose() * camera_from_cloud.t;
    crease = ConcaveCreases(cloud, prism.candidate, prism.candidates, intrinsics.fx, camera_centre,
                            options.normal_radius, options.crease_angle_deg, tolerance);
    off_crease = prism.candidate;
    for (int i : prism.candidates) {
      if (crease[i]) {
        off_crease[i] = 0;
      } else {
        off_crease_list.push_back(i);
      }
    }
    candidate = &off_crease;
    candidates = &off_crease_list;
  }
  std::vector<std::vector<int>> clusters;
  switch (options.cluster_method) {
    case ClusterMethod::kOrganizedGrid:
      clusters = GridClusters(cloud, *candidate, tolerance, options.organized_window);
      break;
    case ClusterMethod::kOrganizedPcl:
      clusters = PclOrganizedClusters(cloud, *candidates, options.cluster_tolerance);
      break;
    case ClusterMethod::kKdTree:
      clusters = KdTreeClusters(filtered.cloud, *candidates, options);
      break;
  }
  if (!crease.empty()) {
    AttachPending(cloud, crease, tolerance, options.organized_window, clusters);
  }
  return clusters;
}

// What becomes a ROI: each cluster (unless replaced by its group's union), and each group's
// union; `parts` are the clusters a union joins.
struct Candidate {
  std::vector<int> indices;
  std::vector<int> parts;  // a union's clusters
  int cluster = -1;        // the cluster it is; -1 for a union
};

// Occlusion merge and size filter: the candidates, largest first; a union before its parts; then
// in the order of the first point. Consumes the clusters.
std::vector<Candidate> ChooseCandidates(std::vector<std::vector<int>> clusters,
                                        const FilteredCloud& filtered, const RoiOptions& options) {
  // The groups of clusters seen round a nearer object (before the size filter: the parts of an
  // object may each be small).
  std::vector<std::vector<int>> groups;
  if (options.occlusion_merge != OcclusionMerge::kOff) {
    groups = OccludedGroups(clusters, filtered.depth, static_cast<int>(filtered.cloud->width),
                            static_cast<int>(filtered.cloud->height), options.cluster_tolerance,
                            options.occlusion_min_lines);
  }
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
  std::sort(chosen.begin(), chosen.end(), [](const Candidate& a, const Candidate& b) {
    if (a.indices.size() != b.indices.size()) return a.indices.size() > b.indices.size();
    return a.indices.front() < b.indices.front();
  });
  return chosen;
}

// The ROI of one candidate's points, without its JPEG, occlusion_union or parts: the box of their
// pixels (kPointIndex) or projections (kProjection), padded and clamped to the image. Takes the
// indices; nullopt (and the indices left alone) when the box misses the image.
std::optional<Roi> BoxRoi(const Cloud& cloud, std::vector<int>& cluster, int width, int height,
                          const Intrinsics& intrinsics, const Rigid& camera_from_cloud,
                          const RoiOptions& options) {
  int u0 = std::numeric_limits<int>::max(), v0 = u0;
  int u1 = std::numeric_limits<int>::min(), v1 = u1;
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  for (int i : cluster) {
    const Eigen::Vector3d p = cloud[i].getVector3fMap().cast<double>();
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
  if (bx1 <= bx0 || by1 <= by0) return std::nullopt;  // the cluster is not in the image
  Roi roi;
  roi.points_box = {bx0, by0, bx1 - bx0, by1 - by0};
  const int pad_x =
      options.padding_px + static_cast<int>(std::lround(options.padding_fraction * (u1 + 1 - u0)));
  const int pad_y =
      options.padding_px + static_cast<int>(std::lround(options.padding_fraction * (v1 + 1 - v0)));
  roi.x = std::max(bx0 - pad_x, 0);
  roi.y = std::max(by0 - pad_y, 0);
  roi.width = std::min(bx1 + pad_x, width) - roi.x;
  roi.height = std::min(by1 + pad_y, height) - roi.y;
  roi.num_points = static_cast<int>(cluster.size());
  const Eigen::Vector3d centroid = sum / static_cast<double>(cluster.size());
  roi.centroid = {static_cast<float>(centroid.x()), static_cast<float>(centroid.y()),
                  static_cast<float>(centroid.z())};
  roi.indices = std::move(cluster);
  return roi;
}

// Boxes, crops: the ROIs of the chosen candidates in their order (those outside the image are
// none), each with its JPEG when the view has rgb, and each union's parts as ROI indices.
// `num_clusters`: how many clusters the candidates came from.
absl::StatusOr<std::vector<Roi>> CropRois(const CloudView& view, const Intrinsics& intrinsics,
                                          const Rigid& camera_from_cloud, const Cloud& cloud,
                                          std::vector<Candidate>& chosen, int num_clusters,
                                          const RoiOptions& options) {
  std::vector<Roi> rois;
  std::vector<int> roi_of_cluster(num_clusters, -1);
  std::vector<std::vector<int>> parts_of_roi;
  for (Candidate& chosen_one : chosen) {
    std::optional<Roi> roi = BoxRoi(cloud, chosen_one.indices, view.width, view.height, intrinsics,
                                    camera_from_cloud, options);
    if (!roi) continue;
    if (view.rgb != nullptr) {
      absl::StatusOr<std::string> jpeg =
          EncodeCrop(view, cv::Rect(roi->x, roi->y, roi->width, roi->height), options.jpeg_quality);
      if (!jpeg.ok()) return jpeg.status();
      roi->jpeg = *std::move(jpeg);
    }
    if (chosen_one.cluster >= 0) {
      roi_of_cluster[chosen_one.cluster] = static_cast<int>(rois.size());
    }
    roi->occlusion_union = chosen_one.cluster < 0;
    parts_of_roi.push_back(std::move(chosen_one.parts));
    rois.push_back(*std::move(roi));
  }
  // A union's parts as ROI indices (parts dropped by the size filter are not listed).
  for (std::size_t r = 0; r < rois.size(); ++r) {
    for (int c : parts_of_roi[r]) {
      if (roi_of_cluster[c] >= 0) rois[r].parts.push_back(roi_of_cluster[c]);
    }
    std::sort(rois[r].parts.begin(), rois[r].parts.end());
  }
  return rois;
}

absl::StatusOr<RoiResult> ExtractRoisUnchecked(const CloudView& view, const Intrinsics& intrinsics,
                                               const RoiOptions& options) {
  const auto start = Clock::now();
  RoiResult result;
  const Rigid camera_from_cloud = ToRigid(view.camera_from_cloud);

  auto stage = Clock::now();
  const FilteredCloud filtered = FilterRange(view, camera_from_cloud, options);
  result.timings.filter_ms = MsSince(stage);

  stage = Clock::now();
  absl::StatusOr<Table> table = FindTable(filtered, camera_from_cloud, options);
  if (!table.ok()) return table.status();
  result.table.normal = {table->plane.n.x(), table->plane.n.y(), table->plane.n.z()};
  result.table.offset = table->plane.d;
  result.table.num_inliers = static_cast<int>(table->inliers.size());
  result.timings.plane_ms = MsSince(stage);

  stage = Clock::now();
  const Prism prism = PointsAboveTable(filtered, *table, options);
  result.table.hull_vertices = prism.hull_vertices;
  result.timings.prism_ms = MsSince(stage);

  stage = Clock::now();
  std::vector<std::vector<int>> clusters =
      Clusters(filtered, prism, intrinsics, camera_from_cloud, options);
  const int num_clusters = static_cast<int>(clusters.size());
  std::vector<Candidate> chosen = ChooseCandidates(std::move(clusters), filtered, options);
  result.timings.clusters_ms = MsSince(stage);

  stage = Clock::now();
  absl::StatusOr<std::vector<Roi>> rois =
      CropRois(view, intrinsics, camera_from_cloud, *filtered.cloud, chosen, num_clusters, options);
  if (!rois.ok()) return rois.status();
  result.rois = *std::move(rois);
  result.timings.crop_ms = MsSince(stage);
  result.timings.total_ms = MsSince(start);
  return result;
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
  if (!(Finite(crease_angle_deg) && crease_angle_deg >= 0 && crease_angle_deg < 180)) {
    return BadOption("crease_angle_deg", crease_angle_deg, "in [0, 180)");
  }
  if (!(Finite(normal_radius) && normal_radius > 0)) {
    return BadOption("normal_radius", normal_radius, "> 0");
  }
  if (!(Finite(tolerance_depth_steps) && tolerance_depth_steps >= 0)) {
    return BadOption("tolerance_depth_steps", tolerance_depth_steps, ">= 0");
  }
  if (!(Finite(depth_step_coefficient) && depth_step_coefficient > 0)) {
    return BadOption("depth_step_coefficient", depth_step_coefficient, "> 0");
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

}  // namespace odu::client
