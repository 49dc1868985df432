// Private to odu_client_roi: the table's geometry for ROI extraction (roi.cc). The plane n . p + d
// = 0 of the table, its least-squares refit, and the convex polygon of its hull that decides which
// points stand over the table. PCL and OpenCV types are fine here: this header never leaves src/.
//
// Thread safety: plain functions and immutable values; no state.

#pragma once

#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <Eigen/Core>
#include <algorithm>
#include <limits>
#include <opencv2/core.hpp>
#include <utility>
#include <vector>

namespace odu::client::internal {

// An organized cloud (point index = pixel, row-major); NaN = no point.
using Cloud = pcl::PointCloud<pcl::PointXYZ>;

inline constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

// A plane n . p + d = 0, n a unit vector (the cloud's frame, metres).
struct Plane {
  Eigen::Vector3d n = Eigen::Vector3d::UnitZ();
  double d = 0;
  // Signed distance of p from the plane, metres; positive on n's side.
  double Height(const pcl::PointXYZ& p) const {
    return n.x() * p.x + n.y() * p.y + n.z() * p.z + d;
  }
};

// The distance under which two candidates are joined into one cluster, squared (metres^2):
// RoiOptions::cluster_tolerance, or per point max(cluster_tolerance, tolerance_depth_steps *
// depth_step_coefficient * z^2) (z its depth along the camera's axis), and for a pair the larger of
// its two points'.
class Tolerance {
 public:
  explicit Tolerance(double metres) : fixed2_(static_cast<float>(metres * metres)) {}
  // One squared tolerance per point of the cloud (only the candidates' are read).
  Tolerance(double metres, std::vector<float> per_point2)
      : fixed2_(static_cast<float>(metres * metres)), per_point2_(std::move(per_point2)) {}
  float Squared(int i, int j) const {
    return per_point2_.empty() ? fixed2_ : std::max(per_point2_[i], per_point2_[j]);
  }

 private:
  float fixed2_;
  std::vector<float> per_point2_;
};

// The points of `valid` (indices into `cloud`) whose |Height| <= distance, in the order of
// `valid`. O(|valid|).
std::vector<int> PlaneInliers(const Cloud& cloud, const std::vector<int>& valid, const Plane& plane,
                              double distance);

// Least-squares plane through the points (the eigenvector of the smallest covariance eigenvalue).
// `indices` must not be empty. O(|indices|).
Plane FitPlane(const Cloud& cloud, const std::vector<int>& indices);

// The angle between the lines along a and b (not the vectors: 0 for a = -b), degrees in [0, 90].
double AngleDeg(const Eigen::Vector3d& a, const Eigen::Vector3d& b);

// A convex polygon as the intersection of its edges' inner half-planes: a point is inside with a
// margin when it is at least that far inside every edge. O(vertices), exits at the first edge.
class ConvexPolygon {
 public:
  // The vertices in order, either orientation (as cv::convexHull gives them). Fewer than 3: a
  // polygon nothing is inside of.
  explicit ConvexPolygon(const std::vector<cv::Point2f>& vertices);

  // Inline: the prism test calls it once per valid point (~300k for a Kinect cloud).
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

}  // namespace odu::client::internal
