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
                                           const std::vector<uint8_t>& candidate, double tolerance,
                                           int window);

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

}  // namespace odu::client::internal
