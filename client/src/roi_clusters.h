// Private to odu_client_roi: grouping the points above the table into objects (roi.cc), by the
// three RoiOptions::cluster_method ways, and the occlusion merge's grouping of those clusters
// (RoiOptions::occlusion_merge). Complexities as in roi.h.
//
// Thread safety: plain functions; no state.

#pragma once

#include <cstdint>
#include <vector>

#include "odu/client/roi.h"
#include "roi_geometry.h"

namespace odu::client::internal {

// The clusters below are lists of point indices (= pixels, row-major), each ascending.

// kOrganizedGrid: a candidate (candidate[i] != 0, one flag per point of `cloud`) joins the
// candidates within `window` pixels (half the window is scanned; the other half scans it) that are
// closer than `tolerance` (metres) in 3D. Clusters in order of their first point; no size filter.
std::vector<std::vector<int>> GridClusters(const Cloud& cloud,
                                           const std::vector<uint8_t>& candidate,
                                           const Tolerance& tolerance, int window);

// kOrganizedPcl: pcl::OrganizedConnectedComponentSegmentation over the candidates' 4-neighbours;
// no size filter.
std::vector<std::vector<int>> PclOrganizedClusters(const Cloud& cloud,
                                                   const std::vector<int>& candidates,
                                                   double tolerance);

// kKdTree: pcl::EuclideanClusterExtraction with options.cluster_tolerance. Unlike the two above it
// already drops the clusters outside [min_cluster_points, max_cluster_points] (PCL's own filter).
std::vector<std::vector<int>> KdTreeClusters(const Cloud::ConstPtr& cloud,
                                             const std::vector<int>& candidates,
                                             const RoiOptions& options);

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
//
// `depth`: width * height depths along the camera's axis (metres), NaN where there is no point.
// O(width * height).
inline constexpr double kFrontShare = 0.8;
inline constexpr int kMaxRunsBetween = 3;

std::vector<std::vector<int>> OccludedGroups(const std::vector<std::vector<int>>& clusters,
                                             const std::vector<float>& depth, int width, int height,
                                             double margin, int min_lines);

// Concave creases (beyond the paper; the convexity criterion of Stein et al., "Object
// Partitioning using Local Convexity", CVPR 2014, on the pixel grid). Where one object stands on
// or against another, their surfaces meet at a concave edge, while an object's own edges (a box's,
// a can's rim) are convex. Each candidate's normal is the least-squares plane of the candidates
// within `radius` metres of it on the grid (pixel radius fx * radius / distance to the camera,
// clamped to [1, kMaxNormalWindow]; integral images, so O(1) a point), turned towards the camera;
// a point has none when the window's RMS distance to its plane is over kMaxPlaneRms * radius (the
// window spans an occluder and what it hides; across a 90-degree crease the RMS is ~0.3 radius).
// Two candidates p, q `2 radius` apart along a row, a column or a diagonal, no farther than
// 4 radius in 3D, meet at a concave edge when (n_p - n_q) . (p - q) / |p - q| < -2 sin(angle / 2)
// (for a sharp crease the left side is -2 sin(bend / 2) times the cosine of the pair's slant to
// it; 0 on a plane, positive across a convex edge), and when the pixels of the segment between
// them are all candidates, each within `tolerance` metres of the last (else the clusters would not
// join them anyway: an occluder's silhouette and the surface it hides meet at no crease). Those
// pixels are flagged: the returned mask (one byte per point of `cloud`, 1 = crease) marks a band
// along each concave edge that clustering must not cross. `camera` is the camera centre in the
// cloud's frame. O(candidates + bounding box of the candidates).
inline constexpr int kMaxNormalWindow = 12;
inline constexpr double kMaxPlaneRms = 0.5;

std::vector<uint8_t> ConcaveCreases(const Cloud& cloud, const std::vector<uint8_t>& candidate,
                                    const std::vector<int>& candidates, double fx,
                                    const Eigen::Vector3d& camera, double radius, double angle_deg,
                                    const Tolerance& tolerance);

// Gives the points of `pending` (one flag per point) to the clusters: a breadth-first growth from
// the clustered points through pending points within `window` pixels and `tolerance` metres, so
// each joins the cluster that reaches it first; pending points no cluster reaches stay out. The
// clusters stay ascending. O(pending (2 window + 1)^2).
void AttachPending(const Cloud& cloud, const std::vector<uint8_t>& pending,
                   const Tolerance& tolerance, int window, std::vector<std::vector<int>>& clusters);
}  // namespace odu::client::internal
