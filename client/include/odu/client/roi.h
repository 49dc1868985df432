// Region-of-interest extraction for table-top scenes (ODUfinder paper, sec. IV-A, "Combined 2D-3D
// Object Candidate Detection"): the dominant, optionally horizontal, plane of an organized point
// cloud is the table; the points above it, inside the prism over the table's convex hull, are
// clustered in 3D, and each cluster is back-projected into the camera image as a box that is
// padded, cropped and JPEG-encoded for the recognition server.
//
// Plain arrays in and out: callers need neither PCL nor OpenCV (both are private to the library).
//
// Thread safety: the functions are re-entrant and keep no state between calls (no caches, no
// globals; RANSAC uses its own generator with a fixed seed, so a call is deterministic): any number
// of threads may call them at once, on their own or on shared read-only inputs. A call runs on the
// calling thread only; run clouds in parallel for throughput. PCL may print to stderr (e.g.
// "RANSAC found no model" when there is no table).
//
// Complexity, N = width * height, V the valid points, n the points above the table, H the hull's
// vertices (~30): filter O(N); RANSAC O(I * S) (I <= plane_iterations, S <= plane_samples) and the
// refit O(V); hull O(V + (width + height) log(width + height)); prism O(V + n H); clusters
// O(n (2 w + 1)^2) on the grid (w = organized_window), O(n k log n) with the k-d tree (k points
// within cluster_tolerance, ~300 at 1 m); occlusion merge O(N); crops O(crop area). Memory O(N).
// The concave-crease cut adds O(n) (normals by integral images over the candidates' bounding box).
// A 640x480 Kinect cloud takes ~40 ms (median of the mOSD clouds on a loaded 2-core machine; issue
// 4's options took 17.8 ms in the same run: the crease cut's normals are most of the difference)
// with the defaults (docs/EVALUATION.md).
//
// Beyond the paper, an object cut in two by a nearer one in front of it is offered whole as well
// as in parts (RoiOptions::occlusion_merge), and objects that touch or stand on one another are
// cut apart where their surfaces meet at a concave edge (RoiOptions::crease_angle_deg).
//
// What the method cannot do (the paper's 2D-3D extraction is meant for objects standing apart):
// objects closer than cluster_tolerance that meet at no concave edge (two boxes side by side with
// flush faces, a box on another with flush fronts) come out as one ROI; two objects side
// by side behind a nearer one that hides the gap between them are also offered as one union ROI
// (besides each alone); an object whose footprint is outside the visible table (cut by the
// image's bottom edge) or that stands beyond the table's edge is dropped.

#pragma once

#include <array>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace odu::client {

// Pinhole intrinsics of the camera the ROIs are cut from, in pixels: a point (x, y, z) of the
// camera frame (metres; x right, y down, z forward) is seen at u = fx * x / z + cx, v = fy * y / z
// + cy, where integer (u, v) is the centre of pixel (u, v) (so cx = 319.5 is the middle of a
// 640-wide image).
struct Intrinsics {
  double fx = 0;
  double fy = 0;
  double cx = 0;
  double cy = 0;
  // INVALID_ARGUMENT unless fx, fy > 0 and all four are finite.
  absl::Status Validate() const;
};

// A rigid transform as a row-major 4x4 matrix (last row 0 0 0 1): p' = R p + t with
// R = {m[0] m[1] m[2]; m[4] m[5] m[6]; m[8] m[9] m[10]}, t = {m[3], m[7], m[11]}.
using Pose = std::array<double, 16>;

// An organized point cloud and its registered colour image as plain arrays, borrowed for the call.
struct CloudView {
  int width = 0;
  int height = 0;  // > 1: an unorganized cloud (height 1) is refused
  // width * height * 3 floats, x y z per point, metres, row-major: point i belongs to pixel
  // (i % width, i / width). NaN (any coordinate) = no point.
  const float* xyz = nullptr;
  // width * height * 3 bytes, R G B per pixel, row-major; may be null (the ROIs then carry no
  // JPEG).
  const uint8_t* rgb = nullptr;
  // The camera's extrinsics when the cloud is in another frame (a robot's base, a depth camera that
  // is not the colour camera): p_camera = camera_from_cloud * p_cloud. Unset: the cloud is in the
  // camera frame. RoiOptions::up and Roi::centroid are in the cloud's frame, the depth range and
  // the projection in the camera's.
  std::optional<Pose> camera_from_cloud;
};

// A depth image (as from a Kinect-class sensor) and its registered colour image, borrowed.
struct DepthView {
  int width = 0;
  int height = 0;  // > 1
  // Exactly one of the two, width * height values, row-major. 0 or NaN = no depth.
  const uint16_t* depth_u16 = nullptr;
  const float* depth_f32 = nullptr;
  // Metres per depth unit: 0.001 for millimetres in uint16 (OpenNI, RealSense), 1 for float metres.
  double metres_per_unit = 0.001;
  // width * height * 3 bytes, R G B, registered to the depth image; may be null.
  const uint8_t* rgb = nullptr;
};

// How a cluster's image box is found.
enum class BoxSource {
  // A point's organized index is its pixel (a cloud registered to the image, as from OpenNI or
  // a depth image): exact, and immune to errors in the intrinsics.
  kPointIndex,
  // Each point is moved into the camera frame (CloudView::camera_from_cloud) and projected with
  // the intrinsics (the paper's back-projection; for clouds whose grid is not the image's, e.g.
  // an unregistered depth camera with the colour camera's extrinsics).
  kProjection,
};

// How the points above the table are grouped into objects. All three join two points when they
// are closer than RoiOptions::cluster_tolerance (Euclidean clustering); they differ in which pairs
// they look at. Measured on the mOSD clouds in docs/EVALUATION.md.
enum class ClusterMethod {
  // Union-find over the pixel grid: a point is compared with the points within organized_window
  // pixels of it. The organized fast path (~2 ms for a 640x480 Kinect cloud).
  kOrganizedGrid,
  // pcl::OrganizedConnectedComponentSegmentation with pcl::EuclideanClusterComparator: the
  // 4-neighbours on the grid only, so a one-pixel gap of missing depth splits an object.
  kOrganizedPcl,
  // pcl::EuclideanClusterExtraction over a k-d tree: every pair in 3D, whatever their pixels.
  kKdTree,
};

// What ExtractRois does with the clusters seen round a nearer object (RoiOptions::occlusion_merge).
enum class OcclusionMerge {
  kOff,       // each cluster is a ROI, nothing more
  kAddUnion,  // each cluster is a ROI, and each group of them seen round an occluder is one more
  kReplace,   // each such group becomes one ROI instead of its parts
};

// Every field has its default, tuned on the 18 mOSD clouds (Kinect, objects on a table 0.6-1.2 m
// away); the concave-crease cut's on the choosing half of them only (issue 11): docs/EVALUATION.md.
struct RoiOptions {
  // --- Range filter: points whose depth (z in the camera frame) is outside [min_depth, max_depth]
  // are dropped before anything else. Metres.
  double min_depth = 0.3;  // below every Kinect-class sensor's minimum range
  double max_depth = 3.0;  // Kinect's depth step (2.85e-3 z^2 m) is 2.6 cm at 3 m

  // --- Table plane: RANSAC (pcl::SACSegmentation) on a regular subsample, then a least-squares
  // refit to the inliers among all points.
  double plane_distance = 0.015;  // inlier distance to the plane, metres
  int plane_iterations = 200;     // at most (RANSAC stops earlier, at 99 % confidence)
  int plane_samples = 20000;      // RANSAC sees at most this many points (every k-th valid one)
  // With fewer inliers than this the scene has no table: FAILED_PRECONDITION.
  int min_table_points = 5000;
  // The cloud frame's "up". Set: the table is the largest plane whose normal is within
  // max_tilt_deg of it (pcl::SACMODEL_PERPENDICULAR_PLANE), and "above" is the side it points to.
  // Unset: the largest plane whatever its orientation, and "above" is the camera's side.
  std::optional<std::array<double, 3>> up;
  double max_tilt_deg = 15;  // degrees, in (0, 90); used only with `up`

  // --- Prism over the table's convex hull: a point is an object candidate when its height above
  // the plane is in [min_height, max_height] (metres) and it projects inside the hull.
  double min_height = 0.015;  // clears the table's depth noise and steps (3 mm at 1 m, 1 cm at 2 m)
  double max_height = 0.40;
  // ... and is at least this far inside the hull (metres): a wall flush with the table's far edge
  // projects onto the hull's border, half of it inside.
  double hull_margin = 0.01;

  // --- Euclidean clusters of the candidates.
  ClusterMethod cluster_method = ClusterMethod::kOrganizedGrid;
  // Metres; objects closer than this become one cluster. Keep it above the depth step between
  // neighbouring pixels (2.85e-3 z^2 m for a Kinect: 6.4 mm at 1.5 m, 11 mm at 2 m) or sloped
  // surfaces fall apart.
  double cluster_tolerance = 0.01;
  // ... and where the sensor's depth step is coarser, at least tolerance_depth_steps steps:
  // a point at depth z (camera frame) joins neighbours within max(cluster_tolerance,
  // tolerance_depth_steps * depth_step_coefficient * z^2) (kOrganizedGrid; the other two methods
  // keep cluster_tolerance). On a sloped surface neighbouring pixels differ by one depth step plus
  // their spacing (2 px = 7.6 mm at 2 m), so 1.5 steps (17 mm at 2 m, under the floor up to 1.53 m)
  // keeps a far sloped surface in one piece; mOSD's objects (0.6-1.2 m) never reach it. 0 = a fixed
  // cluster_tolerance (issue 4).
  double tolerance_depth_steps = 1.5;
  // The sensor's depth step in metres per metre^2 of depth: a structured-light Kinect's disparity
  // step is 2.85e-3 z^2 (Khoshelham & Elberink 2012; its noise sigma ~1.425e-3 z^2).
  double depth_step_coefficient = 2.85e-3;
  int organized_window = 2;  // kOrganizedGrid: neighbours within this many pixels, [1, 8]
  // --- Concave-crease cut (beyond the paper): objects that touch, or stand on one another, meet
  // at a concave edge, an object's own edges are convex (Stein et al. 2014's local convexity).
  // Where the surface normals of two candidates 2 normal_radius apart bend by more than
  // crease_angle_deg towards each other (concave), the band between them is kept out of the
  // clusters, which are then grown into it; so an object on another's top, a can against a box,
  // two cans side by side become separate clusters. Two boxes side by side with flush faces meet
  // at no crease and stay one. 0 = off. Degrees: far above the normals' noise (a few degrees for a
  // Kinect over a 1 cm radius at 1 m), below a stacked or touching pair's crease (60-90; the
  // smoothed normals see less). 45 was chosen on half of the mOSD clouds (30, 60 lose precision or
  // recall there; docs/EVALUATION.md).
  double crease_angle_deg = 45;
  // Metres: the normals are the least-squares planes of the candidates within this radius (in
  // pixels fx * normal_radius / distance, at most 12). Half the smallest object face worth
  // separating; 1 cm is ~5 px at 1 m.
  double normal_radius = 0.01;
  // --- Occlusion merge (beyond the paper): clusters on either side of a nearer object, with only
  // nearer objects (or missing depth) between them along at least occlusion_min_lines grid rows
  // and columns, may be one object seen round an occluder. "Nearer" means in front of the straight
  // line joining the two sides by more than cluster_tolerance; seeing the table or anything farther
  // between two clusters keeps them apart. Geometry alone cannot tell such an object from two
  // objects standing side by side behind the occluder, so by default the union is offered as a ROI
  // of its own beside its parts (Roi::occlusion_union, Roi::parts).
  OcclusionMerge occlusion_merge = OcclusionMerge::kAddUnion;
  int occlusion_min_lines = 10;     // rows + columns bridged, >= 1
  int min_cluster_points = 300;     // smaller clusters are dropped (noise, object fringes)
  int max_cluster_points = 300000;  // larger clusters are dropped (walls, a second table)

  // --- Image boxes and crops.
  BoxSource box_source = BoxSource::kPointIndex;
  // Each side of the points' box grows by padding_px + padding_fraction * (box side), then the box
  // is clamped to the image. The padding gives the recognizer context at object edges.
  int padding_px = 10;
  double padding_fraction = 0;
  int jpeg_quality = 90;  // cv::IMWRITE_JPEG_QUALITY, [1, 100]

  // INVALID_ARGUMENT naming the first bad field and its value ("RoiOptions.max_depth is 0.2; must
  // be > min_depth (0.3)").
  absl::Status Validate() const;
};

// A box in image pixels: columns [x, x + width), rows [y, y + height).
struct PixelBox {
  int x = 0;
  int y = 0;
  int width = 0;
  int height = 0;
};

// One object candidate.
struct Roi {
  // The crop: points_box padded and clamped to the image; the JPEG is exactly this size.
  int x = 0;
  int y = 0;
  int width = 0;
  int height = 0;
  PixelBox points_box;  // the tight box of the cluster's pixels, no padding
  int num_points = 0;
  std::array<float, 3> centroid = {0, 0, 0};  // mean of the cluster's points, cloud frame, metres
  std::vector<int> indices;  // the cluster's point indices (= pixels, row-major), ascending
  std::string jpeg;          // baseline JPEG of the crop; empty when the view has no rgb
  // True for the union of clusters seen round a nearer object (RoiOptions::occlusion_merge);
  // `parts` are the indices in RoiResult::rois of the ROIs it joins when they are offered too
  // (kAddUnion; empty with kReplace, or when the parts were too small to be ROIs). A caller that
  // recognizes every ROI can keep the union when its answer covers the parts' answers.
  bool occlusion_union = false;
  std::vector<int> parts;
};

// The table found: n . p + d = 0 in the cloud frame, n a unit vector pointing to the objects' side.
struct TablePlane {
  std::array<double, 3> normal = {0, 0, 0};
  double offset = 0;  // d, metres
  int num_inliers = 0;
  int hull_vertices = 0;
};

// Wall-clock time of each stage of one call, milliseconds (std::chrono::steady_clock).
struct RoiTimings {
  double filter_ms = 0;    // range filter (and, from depth, the back-projection to 3D)
  double plane_ms = 0;     // RANSAC, refit
  double prism_ms = 0;     // convex hull, points above the table
  double clusters_ms = 0;  // Euclidean clusters, size filter
  double crop_ms = 0;      // boxes, crops, JPEG encoding
  double total_ms = 0;
};

struct RoiResult {
  std::vector<Roi> rois;  // largest first (a union before its parts)
  TablePlane table;
  RoiTimings timings;
};

// ROIs of an organized cloud. Errors: INVALID_ARGUMENT for bad options, intrinsics, extrinsics or
// view (null xyz, an empty or unorganized (height 1) cloud); FAILED_PRECONDITION when there is no
// table (fewer than min_table_points points on the best plane, which includes an all-NaN cloud).
// A table with nothing on it is OK with no ROIs. Objects closer than cluster_tolerance to each
// other come out as one ROI unless they meet at a concave edge (RoiOptions::crease_angle_deg).
absl::StatusOr<RoiResult> ExtractRois(const CloudView& cloud, const Intrinsics& intrinsics,
                                      const RoiOptions& options = {});

// The same from a depth image: each pixel with depth becomes the camera-frame point
// ((u - cx) z / fx, (v - cy) z / fy, z); then as ExtractRois on that cloud (which has no
// camera_from_cloud: give `up` in the camera frame).
absl::StatusOr<RoiResult> ExtractRoisFromDepth(const DepthView& depth, const Intrinsics& intrinsics,
                                               const RoiOptions& options = {});

// A PCD file read into plain arrays.
struct LoadedCloud {
  int width = 0;
  int height = 0;
  std::vector<float> xyz;        // width * height * 3, NaN = no point
  std::vector<uint8_t> rgb;      // width * height * 3 R G B; empty when the file has no rgb/rgba
  std::vector<uint32_t> labels;  // width * height; empty when the file has no `label` field
  // A view of the arrays above (valid while this object lives and is not moved), no extrinsics.
  CloudView View() const;
};

// Reads an organized PCD (fields x y z, optionally rgb or rgba and label; ascii, binary or
// binary_compressed) with pcl::io. Errors: NOT_FOUND (no such file), FAILED_PRECONDITION for an
// unorganized cloud (HEIGHT 1) or one without x y z, DATA_LOSS when PCL cannot parse it.
absl::StatusOr<LoadedCloud> LoadPcd(const std::string& path);

}  // namespace odu::client
