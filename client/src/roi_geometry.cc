// The table's geometry for ROI extraction; see roi_geometry.h.
#include "roi_geometry.h"

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <numbers>

namespace odu::client::internal {

std::vector<int> PlaneInliers(const Cloud& cloud, const std::vector<int>& valid, const Plane& plane,
                              double distance) {
  std::vector<int> inliers;
  inliers.reserve(valid.size());
  for (int i : valid) {
    if (std::abs(plane.Height(cloud[i])) <= distance) inliers.push_back(i);
  }
  return inliers;
}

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

ConvexPolygon::ConvexPolygon(const std::vector<cv::Point2f>& vertices) {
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

}  // namespace odu::client::internal
