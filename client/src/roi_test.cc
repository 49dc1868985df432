// Unit tests of ROI extraction on synthetic scenes: a pinhole camera ~1 m above a table, looking
// down at 45 degrees, boxes standing on it, depth noise; ray cast here, so the truth is known.
#include "odu/client/roi.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <fstream>
#include <limits>
#include <numbers>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <optional>
#include <random>
#include <string>
#include <thread>
#include <vector>

namespace odu::client {
namespace {

constexpr int kWidth = 640;
constexpr int kHeight = 480;
constexpr size_t kPixels = size_t{kWidth} * kHeight;
constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();
const Intrinsics kIntrinsics = {525, 525, 319.5, 239.5};

struct Vec3 {
  double x = 0, y = 0, z = 0;
};
Vec3 operator+(Vec3 a, Vec3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
Vec3 operator-(Vec3 a, Vec3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
Vec3 operator*(double s, Vec3 a) { return {s * a.x, s * a.y, s * a.z}; }
double Dot(Vec3 a, Vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
Vec3 Cross(Vec3 a, Vec3 b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
Vec3 Normalized(Vec3 a) { return (1 / std::sqrt(Dot(a, a))) * a; }

// A rigid transform p' = R p + t; R's rows.
struct Rigid {
  Vec3 r0{1, 0, 0}, r1{0, 1, 0}, r2{0, 0, 1};
  Vec3 t;
  Vec3 Apply(Vec3 p) const { return Vec3{Dot(r0, p), Dot(r1, p), Dot(r2, p)} + t; }
  Vec3 Rotate(Vec3 p) const { return {Dot(r0, p), Dot(r1, p), Dot(r2, p)}; }
  Rigid Inverse() const {
    Rigid inv;
    inv.r0 = {r0.x, r1.x, r2.x};
    inv.r1 = {r0.y, r1.y, r2.y};
    inv.r2 = {r0.z, r1.z, r2.z};
    inv.t = -1 * inv.Rotate(t);
    return inv;
  }
  Pose ToPose() const {
    return {r0.x, r0.y, r0.z, t.x, r1.x, r1.y, r1.z, t.y, r2.x, r2.y, r2.z, t.z, 0, 0, 0, 1};
  }
};

// A box standing on the table (world z = 0 is the table top, z up), turned by `yaw` about z.
struct Box {
  double cx, cy;          // centre of its footprint, world metres
  double sx, sy, height;  // size, metres
  double yaw = 0;         // radians
  std::array<uint8_t, 3> rgb;
  double z0 = 0;  // its bottom's height above the table (> 0: it stands on another box)
};

struct Scene {
  std::vector<Box> boxes;
  double table_half_x = 0.6, table_y0 = -0.3, table_y1 = 1.2;  // the table top, world
  // A vertical wall at world y = wall_y behind the table, when set.
  std::optional<double> wall_y;
  double noise = 0.0015;  // depth noise sigma at 1 m, metres (grows with z^2, as a Kinect's)
  // When > 0, depth is quantized in disparity as a Kinect's: steps of depth_step * z^2 metres.
  double depth_step = 0;
  uint32_t seed = 7;
};

// The camera: at world (0, -0.45, 0.85), looking at (0, 0.4, 0); camera x right, y down.
Rigid WorldFromCamera(Vec3 position = {0, -0.45, 0.85}, Vec3 target = {0, 0.4, 0}) {
  const Vec3 forward = Normalized(target - position);
  const Vec3 right = Normalized(Cross(forward, {0, 0, 1}));
  const Vec3 down = Cross(forward, right);
  Rigid w;  // columns right, down, forward
  w.r0 = {right.x, down.x, forward.x};
  w.r1 = {right.y, down.y, forward.y};
  w.r2 = {right.z, down.z, forward.z};
  w.t = position;
  return w;
}

struct Rendered {
  std::vector<float> xyz;  // camera frame
  std::vector<uint8_t> rgb;
  std::vector<int> label;  // -1 nothing, 0 table, 1 + k box k, 100 wall
  CloudView View() const {
    CloudView v;
    v.width = kWidth;
    v.height = kHeight;
    v.xyz = xyz.data();
    v.rgb = rgb.data();
    return v;
  }
};

// Ray p = o + t d against a box: the slab test in the box's frame. Returns t or infinity.
double HitBox(const Box& b, Vec3 o, Vec3 d) {
  const double c = std::cos(b.yaw), s = std::sin(b.yaw);
  auto to_box = [&](Vec3 p) { return Vec3{c * p.x + s * p.y, -s * p.x + c * p.y, p.z}; };
  const Vec3 ob = to_box(o - Vec3{b.cx, b.cy, 0});
  const Vec3 db = to_box(d);
  double t0 = 0, t1 = std::numeric_limits<double>::infinity();
  const double lo[3] = {-b.sx / 2, -b.sy / 2, b.z0};
  const double hi[3] = {b.sx / 2, b.sy / 2, b.z0 + b.height};
  const double oo[3] = {ob.x, ob.y, ob.z}, dd[3] = {db.x, db.y, db.z};
  for (int k = 0; k < 3; ++k) {
    if (std::abs(dd[k]) < 1e-12) {
      if (oo[k] < lo[k] || oo[k] > hi[k]) return std::numeric_limits<double>::infinity();
      continue;
    }
    double a = (lo[k] - oo[k]) / dd[k], e = (hi[k] - oo[k]) / dd[k];
    if (a > e) std::swap(a, e);
    t0 = std::max(t0, a);
    t1 = std::min(t1, e);
  }
  return t0 <= t1 ? t0 : std::numeric_limits<double>::infinity();
}

Rendered Render(const Scene& scene, const Rigid& world_from_camera = WorldFromCamera()) {
  Rendered r;
  r.xyz.assign(3 * kPixels, kNaN);
  r.rgb.assign(3 * kPixels, 0);
  r.label.assign(kPixels, -1);
  std::mt19937 rng(scene.seed);
  std::normal_distribution<double> gauss(0, 1);
  const Vec3 o = world_from_camera.t;
  for (int v = 0; v < kHeight; ++v) {
    for (int u = 0; u < kWidth; ++u) {
      const size_t i = static_cast<size_t>(v) * kWidth + u;
      const Vec3 dc{(u - kIntrinsics.cx) / kIntrinsics.fx, (v - kIntrinsics.cy) / kIntrinsics.fy,
                    1};
      const Vec3 d = world_from_camera.Rotate(dc);
      double best = std::numeric_limits<double>::infinity();
      int label = -1;
      std::array<uint8_t, 3> colour = {0, 0, 0};
      if (d.z < 0) {  // the table top
        const double t = -o.z / d.z;
        const Vec3 p = o + t * d;
        if (std::abs(p.x) <= scene.table_half_x && p.y >= scene.table_y0 && p.y <= scene.table_y1) {
          best = t;
          label = 0;
          colour = {200, 180, 150};
        }
      }
      if (scene.wall_y && d.y > 0) {
        const double t = (*scene.wall_y - o.y) / d.y;
        if (t < best) {
          best = t;
          label = 100;
          colour = {120, 120, 140};
        }
      }
      for (size_t k = 0; k < scene.boxes.size(); ++k) {
        const double t = HitBox(scene.boxes[k], o, d);
        if (t < best) {
          best = t;
          label = 1 + static_cast<int>(k);
          colour = scene.boxes[k].rgb;
        }
      }
      r.rgb[3 * i] = colour[0];
      r.rgb[3 * i + 1] = colour[1];
      r.rgb[3 * i + 2] = colour[2];
      if (label < 0) continue;
      // t is the camera-frame depth (dc has z = 1); the noise is along the ray.
      double z = best * (1 + scene.noise * best * gauss(rng));
      if (scene.depth_step > 0) z = 1 / (std::round(1 / (z * scene.depth_step)) * scene.depth_step);
      r.xyz[3 * i] = static_cast<float>(dc.x * z);
      r.xyz[3 * i + 1] = static_cast<float>(dc.y * z);
      r.xyz[3 * i + 2] = static_cast<float>(z);
      r.label[i] = label;
    }
  }
  return r;
}

// The image box of a box's 8 corners (from z_min up), projected: the truth for its ROI.
PixelBox ProjectedBox(const Box& b, double z_min = 0,
                      const Rigid& world_from_camera = WorldFromCamera()) {
  const Rigid camera_from_world = world_from_camera.Inverse();
  double u0 = 1e9, v0 = 1e9, u1 = -1e9, v1 = -1e9;
  const double c = std::cos(b.yaw), s = std::sin(b.yaw);
  for (double ex : {-0.5, 0.5}) {
    for (double ey : {-0.5, 0.5}) {
      for (double z : {b.z0 + z_min, b.z0 + b.height}) {
        const double lx = ex * b.sx, ly = ey * b.sy;
        const Vec3 p{b.cx + c * lx - s * ly, b.cy + s * lx + c * ly, z};
        const Vec3 q = camera_from_world.Apply(p);
        const double u = kIntrinsics.fx * q.x / q.z + kIntrinsics.cx;
        const double v = kIntrinsics.fy * q.y / q.z + kIntrinsics.cy;
        u0 = std::min(u0, u);
        u1 = std::max(u1, u);
        v0 = std::min(v0, v);
        v1 = std::max(v1, v);
      }
    }
  }
  // Pixel centres are integers: the pixels whose centres lie in [u0, u1] x [v0, v1], in the image.
  const int x0 = std::max(static_cast<int>(std::ceil(u0)), 0);
  const int x1 = std::min(static_cast<int>(std::floor(u1)), kWidth - 1);
  const int y0 = std::max(static_cast<int>(std::ceil(v0)), 0);
  const int y1 = std::min(static_cast<int>(std::floor(v1)), kHeight - 1);
  return {x0, y0, x1 - x0 + 1, y1 - y0 + 1};
}

double Iou(const PixelBox& a, const PixelBox& b) {
  const int x0 = std::max(a.x, b.x), y0 = std::max(a.y, b.y);
  const int x1 = std::min(a.x + a.width, b.x + b.width);
  const int y1 = std::min(a.y + a.height, b.y + b.height);
  if (x1 <= x0 || y1 <= y0) return 0;
  const double inter = static_cast<double>(x1 - x0) * (y1 - y0);
  return inter / (static_cast<double>(a.width) * a.height +
                  static_cast<double>(b.width) * b.height - inter);
}

std::string Str(const PixelBox& b) {
  return std::to_string(b.x) + "," + std::to_string(b.y) + " " + std::to_string(b.width) + "x" +
         std::to_string(b.height);
}

// The ROI whose tight box best overlaps `truth`, and that IoU.
std::pair<const Roi*, double> BestMatch(const RoiResult& result, const PixelBox& truth) {
  const Roi* best = nullptr;
  double best_iou = 0;
  for (const Roi& roi : result.rois) {
    const double iou = Iou(roi.points_box, truth);
    if (iou > best_iou) {
      best_iou = iou;
      best = &roi;
    }
  }
  return {best, best_iou};
}

Scene ThreeBoxes() {
  Scene scene;
  scene.boxes = {
      {-0.22, 0.35, 0.08, 0.08, 0.12, 0.0, {255, 0, 0}},  // a tea box
      {0.02, 0.50, 0.15, 0.10, 0.06, 0.5, {0, 255, 0}},   // a flat box, turned
      {0.24, 0.30, 0.06, 0.06, 0.20, 0.0, {0, 0, 255}},   // a tall carton
  };
  return scene;
}

void ExpectSameBoxes(const RoiResult& a, const RoiResult& b, int tolerance_px) {
  ASSERT_EQ(a.rois.size(), b.rois.size());
  for (size_t k = 0; k < a.rois.size(); ++k) {
    const PixelBox& p = a.rois[k].points_box;
    const PixelBox& q = b.rois[k].points_box;
    EXPECT_NEAR(p.x, q.x, tolerance_px) << k;
    EXPECT_NEAR(p.y, q.y, tolerance_px) << k;
    EXPECT_NEAR(p.x + p.width, q.x + q.width, tolerance_px) << k;
    EXPECT_NEAR(p.y + p.height, q.y + q.height, tolerance_px) << k;
  }
}

TEST(RoiTest, ThreeBoxesApartGiveOneRoiEach) {
  const Scene scene = ThreeBoxes();
  const Rendered r = Render(scene);
  const RoiOptions options;
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, options);
  ASSERT_TRUE(result.ok()) << result.status();
  ASSERT_EQ(result->rois.size(), 3u);
  for (const Box& box : scene.boxes) {
    const PixelBox truth = ProjectedBox(box);
    const auto [roi, iou] = BestMatch(*result, truth);
    ASSERT_NE(roi, nullptr);
    EXPECT_GE(iou, 0.8) << "truth " << Str(truth) << " roi " << Str(roi->points_box);
    // The crop is the tight box padded by padding_px on each side, inside the image.
    const PixelBox& t = roi->points_box;
    EXPECT_EQ(roi->x, std::max(t.x - options.padding_px, 0));
    EXPECT_EQ(roi->y, std::max(t.y - options.padding_px, 0));
    EXPECT_EQ(roi->x + roi->width, std::min(t.x + t.width + options.padding_px, kWidth));
    EXPECT_EQ(roi->y + roi->height, std::min(t.y + t.height + options.padding_px, kHeight));
    EXPECT_EQ(roi->num_points, static_cast<int>(roi->indices.size()));
    EXPECT_TRUE(std::is_sorted(roi->indices.begin(), roi->indices.end()));
    // Every point of the cluster is on this box (the renderer's labels).
    const int label = r.label[roi->indices.front()];
    EXPECT_GE(label, 1);
    for (int i : roi->indices) ASSERT_EQ(r.label[i], label);
  }
  // Largest first.
  for (size_t k = 1; k < result->rois.size(); ++k) {
    EXPECT_GE(result->rois[k - 1].num_points, result->rois[k].num_points);
  }
  // The table: its normal is the world's up in the camera frame.
  const Vec3 up_in_camera = WorldFromCamera().Inverse().Rotate({0, 0, 1});
  const auto& n = result->table.normal;
  EXPECT_GT(n[0] * up_in_camera.x + n[1] * up_in_camera.y + n[2] * up_in_camera.z, 0.999);
  EXPECT_GT(result->table.num_inliers, 100000);
}

TEST(RoiTest, CentroidsAreInsideTheirBoxes) {
  const Scene scene = ThreeBoxes();
  Rendered r = Render(scene);
  const Rigid world_from_camera = WorldFromCamera();
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(result.ok()) << result.status();
  for (const Roi& roi : result->rois) {
    const Box& box = scene.boxes[r.label[roi.indices.front()] - 1];
    const Vec3 c = world_from_camera.Apply({roi.centroid[0], roi.centroid[1], roi.centroid[2]});
    EXPECT_LT(std::hypot(c.x - box.cx, c.y - box.cy), std::hypot(box.sx, box.sy) / 2);
    EXPECT_GT(c.z, 0);
    EXPECT_LT(c.z, box.height);
  }
}

// Objects closer than cluster_tolerance are one cluster: the method cannot split them (the
// paper's 2D-3D extraction is for objects standing apart). The ROI then covers both.
TEST(RoiTest, TouchingBoxesBecomeOneRoi) {
  Scene scene;
  scene.boxes = {
      {-0.05, 0.40, 0.10, 0.10, 0.12, 0.0, {255, 0, 0}},
      {0.053, 0.40, 0.10, 0.10, 0.08, 0.0, {0, 255, 0}},  // 3 mm to the right of the first
  };
  const Rendered r = Render(scene);
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(result.ok()) << result.status();
  ASSERT_EQ(result->rois.size(), 1u);
  const PixelBox a = ProjectedBox(scene.boxes[0]), b = ProjectedBox(scene.boxes[1]);
  const int x0 = std::min(a.x, b.x), y0 = std::min(a.y, b.y);
  const PixelBox both = {x0, y0, std::max(a.x + a.width, b.x + b.width) - x0,
                         std::max(a.y + a.height, b.y + b.height) - y0};
  EXPECT_GE(Iou(result->rois[0].points_box, both), 0.8);

  // Moved 3 cm apart they are two.
  scene.boxes[1].cx = 0.08;
  absl::StatusOr<RoiResult> apart = ExtractRois(Render(scene).View(), kIntrinsics, {});
  ASSERT_TRUE(apart.ok()) << apart.status();
  EXPECT_EQ(apart->rois.size(), 2u);
}

// A box standing on a larger, flat one: the lower box's top meets the upper box's sides at a
// concave edge, so the concave-crease cut gives each its ROI; without it they are one cluster.
TEST(RoiTest, BoxStandingOnAnotherIsCutAtTheConcaveEdge) {
  Scene scene;
  scene.boxes = {
      {0.0, 0.45, 0.24, 0.16, 0.05, 0.0, {200, 150, 0}},        // flat, 5 cm high
      {0.02, 0.46, 0.08, 0.06, 0.14, 0.3, {0, 90, 200}, 0.05},  // on its top, turned
  };
  const Rendered r = Render(scene);
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(result.ok()) << result.status();
  ASSERT_EQ(result->rois.size(), 2u);
  for (int k = 0; k < 2; ++k) {
    const PixelBox truth = ProjectedBox(scene.boxes[k]);
    const auto [roi, iou] = BestMatch(*result, truth);
    ASSERT_NE(roi, nullptr);
    EXPECT_GE(iou, 0.8) << k << ": truth " << Str(truth) << " roi " << Str(roi->points_box);
    // Nearly all of the ROI's points are on that box (the crease band is shared out by growth).
    const long on_box = std::count_if(roi->indices.begin(), roi->indices.end(),
                                      [&](int i) { return r.label[i] == 1 + k; });
    EXPECT_GE(on_box, 0.97 * static_cast<double>(roi->indices.size())) << k;
  }
  RoiOptions no_cut;
  no_cut.crease_angle_deg = 0;
  absl::StatusOr<RoiResult> joined = ExtractRois(r.View(), kIntrinsics, no_cut);
  ASSERT_TRUE(joined.ok()) << joined.status();
  EXPECT_EQ(joined->rois.size(), 1u);
}

// Two thin boxes meeting at an angle, a V that opens towards the camera: their faces meet at a
// concave edge and the cut parts them (without it they are one cluster). Their heights differ:
// flush tops would join them past the crease, as flush faces do in TouchingBoxesBecomeOneRoi. The
// same two turned into a V that points at the camera meet at a convex edge, like one object's own
// corner: one ROI.
TEST(RoiTest, BoxesMeetingAtAConcaveEdgeAreTwoAtAConvexOneStayOne) {
  const double yaw = std::numbers::pi / 4;  // the faces meet at a right angle
  const double half = 0.06;                 // half of each box's 12 cm width
  auto v_shape = [&](double sign) {         // sign +1: the V opens towards the camera
    Scene scene;
    const double cx = half * std::cos(yaw), cy = 0.45 - sign * half * std::sin(yaw);
    scene.boxes = {
        {-cx, cy, 0.12, 0.01, 0.10, sign * yaw, {220, 0, 0}},
        {cx, cy, 0.12, 0.01, 0.14, -sign * yaw, {0, 200, 0}},  // taller: the tops are not flush
    };
    return scene;
  };
  const Scene concave = v_shape(+1);
  const Rendered r = Render(concave);
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(result.ok()) << result.status();
  ASSERT_EQ(result->rois.size(), 2u);
  for (int k = 0; k < 2; ++k) {
    const auto [roi, iou] = BestMatch(*result, ProjectedBox(concave.boxes[k]));
    ASSERT_NE(roi, nullptr);
    EXPECT_GE(iou, 0.7) << k;
  }
  RoiOptions no_cut;
  no_cut.crease_angle_deg = 0;
  absl::StatusOr<RoiResult> joined = ExtractRois(r.View(), kIntrinsics, no_cut);
  ASSERT_TRUE(joined.ok()) << joined.status();
  EXPECT_EQ(joined->rois.size(), 1u);

  absl::StatusOr<RoiResult> convex = ExtractRois(Render(v_shape(-1)).View(), kIntrinsics, {});
  ASSERT_TRUE(convex.ok()) << convex.status();
  EXPECT_EQ(convex->rois.size(), 1u);
}

// A box 2.2 m away, turned 45 degrees so that both visible faces slope away, seen by a Kinect-like
// sensor (noise sigma 1.425e-3 z^2, depth quantized in steps of 2.85e-3 z^2 = 1.4 cm there): a
// fixed 1 cm tolerance cannot join neighbours across a step, so each face falls apart into strips;
// the tolerance that grows with the depth step (1.5 steps = 2.1 cm there) keeps the box whole.
TEST(RoiTest, DepthScaledToleranceKeepsAFarSlopedBoxWhole) {
  Scene scene;
  scene.boxes = {{0.0, 0.6, 0.2, 0.2, 0.2, std::numbers::pi / 4, {0, 120, 200}}};
  scene.table_y0 = 0.1;
  scene.table_y1 = 1.0;
  scene.noise = 1.425e-3;
  scene.depth_step = 2.85e-3;
  const Rigid far_camera = WorldFromCamera({0, -1.2, 1.3}, {0, 0.6, 0});
  const Rendered r = Render(scene, far_camera);
  const PixelBox truth = ProjectedBox(scene.boxes[0], 0, far_camera);
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(result.ok()) << result.status();
  ASSERT_EQ(result->rois.size(), 1u);
  EXPECT_GE(Iou(result->rois[0].points_box, truth), 0.8)
      << "truth " << Str(truth) << " roi " << Str(result->rois[0].points_box);

  RoiOptions fixed;
  fixed.tolerance_depth_steps = 0;
  absl::StatusOr<RoiResult> broken = ExtractRois(r.View(), kIntrinsics, fixed);
  ASSERT_TRUE(broken.ok()) << broken.status();
  EXPECT_LT(BestMatch(*broken, truth).second, 0.8) << broken->rois.size() << " ROIs";
}

// A long low box lying behind a tall narrow one that hides its middle: the paper's extraction
// sees the long box as two clusters, one each side of the occluder.
Scene OccludedLongBox() {
  Scene scene;
  scene.boxes = {
      {0.0, 0.52, 0.34, 0.06, 0.07, 0.0, {200, 120, 0}},  // lying behind
      {0.0, 0.36, 0.06, 0.06, 0.22, 0.0, {0, 0, 255}},    // standing in front, 10 cm nearer
  };
  return scene;
}

// The ROIs holding only points of box `label` (the renderer's labels).
std::vector<int> RoisOf(const RoiResult& result, const Rendered& r, int label) {
  std::vector<int> out;
  for (size_t k = 0; k < result.rois.size(); ++k) {
    const auto& idx = result.rois[k].indices;
    if (std::all_of(idx.begin(), idx.end(), [&](int i) { return r.label[i] == label; })) {
      out.push_back(static_cast<int>(k));
    }
  }
  return out;
}

TEST(RoiTest, ObjectCutInTwoByANearerOneIsOfferedWhole) {
  const Scene scene = OccludedLongBox();
  Rendered r = Render(scene);
  const PixelBox long_box = ProjectedBox(scene.boxes[0]);

  RoiOptions off;
  off.occlusion_merge = OcclusionMerge::kOff;
  absl::StatusOr<RoiResult> parts = ExtractRois(r.View(), kIntrinsics, off);
  ASSERT_TRUE(parts.ok()) << parts.status();
  ASSERT_EQ(parts->rois.size(), 3u);  // the occluder and two halves
  EXPECT_EQ(RoisOf(*parts, r, 1).size(), 2u);
  EXPECT_LT(BestMatch(*parts, long_box).second, 0.5);  // neither half is the box

  // Default (kAddUnion): the halves and, besides them, their union.
  absl::StatusOr<RoiResult> added = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(added.ok()) << added.status();
  ASSERT_EQ(added->rois.size(), 4u);
  const std::vector<int> of_long = RoisOf(*added, r, 1);
  ASSERT_EQ(of_long.size(), 3u);
  const Roi* whole = nullptr;
  for (int k : of_long) {
    if (added->rois[k].occlusion_union) whole = &added->rois[k];
  }
  ASSERT_NE(whole, nullptr);
  EXPECT_GE(Iou(whole->points_box, long_box), 0.8)
      << "truth " << Str(long_box) << " union " << Str(whole->points_box);
  std::vector<int> halves;
  for (int k : of_long) {
    if (!added->rois[k].occlusion_union) halves.push_back(k);
  }
  EXPECT_EQ(whole->parts, halves);
  // At least the halves' points (a fragment under min_cluster_points joins the union unlisted).
  EXPECT_GE(whole->num_points,
            added->rois[halves[0]].num_points + added->rois[halves[1]].num_points);
  EXPECT_TRUE(std::is_sorted(whole->indices.begin(), whole->indices.end()));
  for (const Roi& roi : added->rois) {
    if (&roi != whole) {
      EXPECT_FALSE(roi.occlusion_union);
      EXPECT_TRUE(roi.parts.empty());
    }
  }
  EXPECT_GE(added->rois[0].num_points, added->rois[1].num_points);  // still largest first

  // kReplace: the union instead of the halves.
  RoiOptions replace;
  replace.occlusion_merge = OcclusionMerge::kReplace;
  absl::StatusOr<RoiResult> replaced = ExtractRois(r.View(), kIntrinsics, replace);
  ASSERT_TRUE(replaced.ok()) << replaced.status();
  ASSERT_EQ(replaced->rois.size(), 2u);
  const std::vector<int> one = RoisOf(*replaced, r, 1);
  ASSERT_EQ(one.size(), 1u);
  EXPECT_TRUE(replaced->rois[one[0]].occlusion_union);
  EXPECT_TRUE(replaced->rois[one[0]].parts.empty());
  EXPECT_GE(Iou(replaced->rois[one[0]].points_box, long_box), 0.8);

  // A depth camera's shadow: no depth for 6 pixels left of the occluder on every row. Missing
  // depth neither joins nor parts, so the union is still offered.
  for (int v = 0; v < kHeight; ++v) {
    for (int u = 6; u < kWidth; ++u) {
      if (r.label[v * kWidth + u] != 2 || r.label[v * kWidth + u - 1] == 2) continue;
      for (int k = u - 6; k < u; ++k) {
        for (int c = 0; c < 3; ++c) r.xyz[3 * (static_cast<size_t>(v) * kWidth + k) + c] = kNaN;
      }
    }
  }
  absl::StatusOr<RoiResult> shadowed = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(shadowed.ok()) << shadowed.status();
  EXPECT_EQ(shadowed->rois.size(), 4u);
  EXPECT_EQ(std::count_if(shadowed->rois.begin(), shadowed->rois.end(),
                          [](const Roi& roi) { return roi.occlusion_union; }),
            1);

  // Fewer bridged rows and columns than occlusion_min_lines: no union.
  RoiOptions strict;
  strict.occlusion_min_lines = 100000;
  absl::StatusOr<RoiResult> none = ExtractRois(Render(scene).View(), kIntrinsics, strict);
  ASSERT_TRUE(none.ok()) << none.status();
  EXPECT_EQ(none->rois.size(), 3u);
}

// Two boxes side by side with a narrow one in front of the gap between them, the table visible on
// either side of it: the table proves the two apart, so no union is offered.
TEST(RoiTest, TableSeenBetweenTwoBoxesKeepsThemApart) {
  Scene scene;
  scene.boxes = {
      {-0.09, 0.52, 0.12, 0.06, 0.07, 0.0, {200, 120, 0}},
      {0.09, 0.52, 0.12, 0.06, 0.07, 0.0, {0, 200, 120}},  // 6 cm gap between the two
      {0.0, 0.36, 0.02, 0.02, 0.22, 0.0, {0, 0, 255}},     // 2 cm wide, in front of the gap
  };
  const Rendered r = Render(scene);
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(result.ok()) << result.status();
  EXPECT_EQ(result->rois.size(), 3u);
  for (const Roi& roi : result->rois) EXPECT_FALSE(roi.occlusion_union);
}

TEST(RoiTest, EmptyTableIsOkWithNoRois) {
  absl::StatusOr<RoiResult> result = ExtractRois(Render(Scene{}).View(), kIntrinsics, {});
  ASSERT_TRUE(result.ok()) << result.status();
  EXPECT_TRUE(result->rois.empty());
  EXPECT_GT(result->table.num_inliers, 100000);
}

// No table is FAILED_PRECONDITION (not an empty list): the caller can tell "nothing on the table"
// from "no table in view".
TEST(RoiTest, NoTableIsFailedPrecondition) {
  // The camera faces a wall: with `up` no plane is horizontal.
  Scene wall;
  wall.table_half_x = 0;  // no table
  wall.wall_y = 1.2;
  const Rigid world_from_camera = WorldFromCamera({0, 0, 0.5}, {0, 1, 0.45});
  const Rendered r = Render(wall, world_from_camera);
  RoiOptions options;
  const Vec3 up = world_from_camera.Inverse().Rotate({0, 0, 1});
  options.up = std::array<double, 3>{up.x, up.y, up.z};
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, options);
  EXPECT_EQ(result.status().code(), absl::StatusCode::kFailedPrecondition) << result.status();
  EXPECT_NE(result.status().message().find("no table"), std::string::npos) << result.status();
  // Without `up` the wall is the "table" (the largest plane); nothing stands on it.
  absl::StatusOr<RoiResult> largest = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(largest.ok()) << largest.status();
  EXPECT_TRUE(largest->rois.empty());

  // A patch of table smaller than min_table_points.
  Scene patch;
  patch.table_half_x = 0.03;
  patch.table_y0 = 0.3;
  patch.table_y1 = 0.36;
  result = ExtractRois(Render(patch).View(), kIntrinsics, {});
  EXPECT_EQ(result.status().code(), absl::StatusCode::kFailedPrecondition) << result.status();
  EXPECT_NE(result.status().message().find("min_table_points"), std::string::npos)
      << result.status();
}

TEST(RoiTest, AllNanCloudIsFailedPrecondition) {
  const std::vector<float> xyz(3 * kPixels, kNaN);
  CloudView view;
  view.width = kWidth;
  view.height = kHeight;
  view.xyz = xyz.data();
  absl::StatusOr<RoiResult> result = ExtractRois(view, kIntrinsics, {});
  EXPECT_EQ(result.status().code(), absl::StatusCode::kFailedPrecondition) << result.status();
  EXPECT_NE(result.status().message().find("0 points"), std::string::npos) << result.status();
}

TEST(RoiTest, EmptyNullOrUnorganizedViewIsInvalidArgument) {
  const std::vector<float> xyz(300, 0.5f);  // 100 points
  CloudView empty;
  EXPECT_EQ(ExtractRois(empty, kIntrinsics, {}).status().code(),
            absl::StatusCode::kInvalidArgument);
  CloudView null_xyz;
  null_xyz.width = 10;
  null_xyz.height = 10;
  absl::Status s = ExtractRois(null_xyz, kIntrinsics, {}).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("xyz"), std::string::npos) << s;
  CloudView row;
  row.width = 100;
  row.height = 1;
  row.xyz = xyz.data();
  s = ExtractRois(row, kIntrinsics, {}).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("height 1"), std::string::npos) << s;
}

TEST(RoiTest, BadOptionsAreInvalidArgumentNamingTheField) {
  struct Case {
    const char* field;
    void (*set)(RoiOptions&);
  };
  const Case cases[] = {
      {"min_depth", [](RoiOptions& o) { o.min_depth = -1; }},
      {"max_depth", [](RoiOptions& o) { o.max_depth = 0.2; }},
      {"plane_distance", [](RoiOptions& o) { o.plane_distance = 0; }},
      {"plane_iterations", [](RoiOptions& o) { o.plane_iterations = 0; }},
      {"plane_samples", [](RoiOptions& o) { o.plane_samples = 2; }},
      {"min_table_points", [](RoiOptions& o) { o.min_table_points = 0; }},
      {"hull_margin", [](RoiOptions& o) { o.hull_margin = -0.01; }},
      {"crease_angle_deg", [](RoiOptions& o) { o.crease_angle_deg = -1; }},
      {"crease_angle_deg", [](RoiOptions& o) { o.crease_angle_deg = 180; }},
      {"normal_radius", [](RoiOptions& o) { o.normal_radius = 0; }},
      {"tolerance_depth_steps", [](RoiOptions& o) { o.tolerance_depth_steps = -1; }},
      {"depth_step_coefficient", [](RoiOptions& o) { o.depth_step_coefficient = 0; }},
      {"up",
       [](RoiOptions& o) {
         o.up = std::array<double, 3>{0, 0, 0};
       }},
      {"max_tilt_deg", [](RoiOptions& o) { o.max_tilt_deg = 90; }},
      {"min_height", [](RoiOptions& o) { o.min_height = std::nan(""); }},
      {"max_height", [](RoiOptions& o) { o.max_height = 0.01; }},
      {"cluster_method", [](RoiOptions& o) { o.cluster_method = static_cast<ClusterMethod>(7); }},
      {"cluster_tolerance", [](RoiOptions& o) { o.cluster_tolerance = -0.01; }},
      {"organized_window", [](RoiOptions& o) { o.organized_window = 0; }},
      {"occlusion_merge",
       [](RoiOptions& o) { o.occlusion_merge = static_cast<OcclusionMerge>(9); }},
      {"occlusion_min_lines", [](RoiOptions& o) { o.occlusion_min_lines = 0; }},
      {"min_cluster_points", [](RoiOptions& o) { o.min_cluster_points = 0; }},
      {"max_cluster_points", [](RoiOptions& o) { o.max_cluster_points = 10; }},
      {"box_source", [](RoiOptions& o) { o.box_source = static_cast<BoxSource>(5); }},
      {"padding_px", [](RoiOptions& o) { o.padding_px = -1; }},
      {"padding_fraction", [](RoiOptions& o) { o.padding_fraction = -0.5; }},
      {"jpeg_quality", [](RoiOptions& o) { o.jpeg_quality = 101; }},
  };
  EXPECT_TRUE(RoiOptions{}.Validate().ok());
  const Rendered r = Render(ThreeBoxes());
  for (const Case& c : cases) {
    RoiOptions options;
    c.set(options);
    const absl::Status s = options.Validate();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << c.field;
    EXPECT_NE(s.message().find(std::string("RoiOptions.") + c.field + " is"), std::string::npos)
        << s;
    EXPECT_EQ(ExtractRois(r.View(), kIntrinsics, options).status(), s);
  }
  RoiOptions max_depth;
  max_depth.max_depth = 0.2;
  EXPECT_EQ(max_depth.Validate().message(),
            "RoiOptions.max_depth is 0.2; must be > min_depth (0.3)");

  Intrinsics bad = kIntrinsics;
  bad.fx = 0;
  absl::Status s = ExtractRois(r.View(), bad, {}).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(s.message(), "Intrinsics.fx is 0; must be > 0");
  bad = kIntrinsics;
  bad.cy = std::numeric_limits<double>::infinity();
  EXPECT_EQ(ExtractRois(r.View(), bad, {}).status().code(), absl::StatusCode::kInvalidArgument);

  CloudView scaled = r.View();
  scaled.camera_from_cloud = Pose{2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  s = ExtractRois(scaled, kIntrinsics, {}).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("camera_from_cloud is not rigid"), std::string::npos) << s;
}

TEST(RoiTest, CropJpegDecodesToTheRoiSizeAndColour) {
  const Scene scene = ThreeBoxes();
  const Rendered r = Render(scene);
  RoiOptions options;
  options.padding_px = 0;  // the crop is then mostly the box's own colour
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, options);
  ASSERT_TRUE(result.ok()) << result.status();
  ASSERT_EQ(result->rois.size(), 3u);
  for (const Roi& roi : result->rois) {
    ASSERT_FALSE(roi.jpeg.empty());
    const std::vector<uchar> bytes(roi.jpeg.begin(), roi.jpeg.end());
    const cv::Mat bgr = cv::imdecode(bytes, cv::IMREAD_COLOR);
    ASSERT_FALSE(bgr.empty());
    EXPECT_EQ(bgr.cols, roi.width);
    EXPECT_EQ(bgr.rows, roi.height);
    // The colour of the cluster's first point, read back from the JPEG (BGR) at its pixel.
    const int i = roi.indices[roi.indices.size() / 2];
    const cv::Vec3b got = bgr.at<cv::Vec3b>(i / kWidth - roi.y, i % kWidth - roi.x);
    const auto& want = scene.boxes[r.label[i] - 1].rgb;
    EXPECT_NEAR(got[2], want[0], 40);
    EXPECT_NEAR(got[1], want[1], 40);
    EXPECT_NEAR(got[0], want[2], 40);
  }
  // Without colour there is no JPEG, the boxes are the same.
  CloudView no_rgb = r.View();
  no_rgb.rgb = nullptr;
  absl::StatusOr<RoiResult> plain = ExtractRois(no_rgb, kIntrinsics, options);
  ASSERT_TRUE(plain.ok()) << plain.status();
  for (const Roi& roi : plain->rois) EXPECT_TRUE(roi.jpeg.empty());
  ExpectSameBoxes(*result, *plain, 0);
}

TEST(RoiTest, PaddingFractionAndClampingToTheImage) {
  Scene scene;
  // A box at the right edge of the view: its ROI is cut at the image border.
  scene.table_half_x = 1.5;
  scene.boxes = {{0.70, 0.55, 0.10, 0.10, 0.10, 0.0, {255, 255, 0}}};
  const Rendered r = Render(scene);
  RoiOptions options;
  options.padding_px = 4;
  options.padding_fraction = 0.25;
  absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, options);
  ASSERT_TRUE(result.ok()) << result.status();
  ASSERT_EQ(result->rois.size(), 1u);
  const Roi& roi = result->rois[0];
  const PixelBox& t = roi.points_box;
  const int pad_x = 4 + static_cast<int>(std::lround(0.25 * t.width));
  const int pad_y = 4 + static_cast<int>(std::lround(0.25 * t.height));
  EXPECT_EQ(t.x + t.width, kWidth) << "the box should reach the right border: " << Str(t);
  EXPECT_EQ(roi.x, t.x - pad_x);
  EXPECT_EQ(roi.x + roi.width, kWidth);
  EXPECT_EQ(roi.y, std::max(t.y - pad_y, 0));
  EXPECT_EQ(roi.y + roi.height, std::min(t.y + t.height + pad_y, kHeight));
}

// The same scene given in the world frame (z up) with the camera's extrinsics: the same boxes,
// with the table found either way (largest plane, or the one perpendicular to `up`).
TEST(RoiTest, ExtrinsicsGiveTheSameBoxes) {
  const Scene scene = ThreeBoxes();
  const Rendered r = Render(scene);
  absl::StatusOr<RoiResult> in_camera = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(in_camera.ok()) << in_camera.status();

  const Rigid world_from_camera = WorldFromCamera();
  std::vector<float> world(r.xyz.size(), kNaN);
  for (size_t i = 0; i < r.xyz.size(); i += 3) {
    if (std::isnan(r.xyz[i])) continue;
    const Vec3 p = world_from_camera.Apply({r.xyz[i], r.xyz[i + 1], r.xyz[i + 2]});
    world[i] = static_cast<float>(p.x);
    world[i + 1] = static_cast<float>(p.y);
    world[i + 2] = static_cast<float>(p.z);
  }
  CloudView view = r.View();
  view.xyz = world.data();
  view.camera_from_cloud = world_from_camera.Inverse().ToPose();
  for (const bool with_up : {false, true}) {
    for (const BoxSource source : {BoxSource::kPointIndex, BoxSource::kProjection}) {
      SCOPED_TRACE(testing::Message()
                   << "up " << with_up << " source " << static_cast<int>(source));
      RoiOptions options;
      options.box_source = source;
      if (with_up) options.up = std::array<double, 3>{0, 0, 1};
      absl::StatusOr<RoiResult> in_world = ExtractRois(view, kIntrinsics, options);
      ASSERT_TRUE(in_world.ok()) << in_world.status();
      ExpectSameBoxes(*in_camera, *in_world, 1);
      // The table is z = 0 with its normal up, in the world frame.
      EXPECT_GT(in_world->table.normal[2], 0.999);
      EXPECT_NEAR(in_world->table.offset, 0, 0.003);
      for (const Roi& roi : in_world->rois) {  // world-frame centroids
        const Box& box = scene.boxes[r.label[roi.indices.front()] - 1];
        EXPECT_NEAR(roi.centroid[0], box.cx, box.sx);
        EXPECT_NEAR(roi.centroid[1], box.cy, box.sy);
      }
    }
  }
}

// A wall behind the table that fills more of the view than the table: the largest plane is the
// wall; with `up` the table is found.
TEST(RoiTest, UpVectorPicksTheTableOverALargerWall) {
  Scene scene = ThreeBoxes();
  for (Box& box : scene.boxes) box.cy += 0.12;  // their footprints in view, inside the hull
  scene.table_y1 = 0.75;
  scene.wall_y = 0.75;  // flush with the table's far edge
  const Rigid world_from_camera = WorldFromCamera({0, -0.3, 0.6}, {0, 0.75, 0.25});
  const Rendered r = Render(scene, world_from_camera);
  int wall = 0, table = 0;
  for (int l : r.label) {
    wall += l == 100 ? 1 : 0;
    table += l == 0 ? 1 : 0;
  }
  ASSERT_GT(wall, table) << "the scene should show more wall than table";
  const Vec3 up = world_from_camera.Inverse().Rotate({0, 0, 1});
  auto along_up = [&](const RoiResult& result) {
    const auto& n = result.table.normal;
    return std::abs(n[0] * up.x + n[1] * up.y + n[2] * up.z);
  };
  absl::StatusOr<RoiResult> largest = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(largest.ok()) << largest.status();
  EXPECT_LT(along_up(*largest), 0.1) << "without `up` the largest plane (the wall) is taken";

  RoiOptions options;
  options.up = std::array<double, 3>{up.x, up.y, up.z};
  absl::StatusOr<RoiResult> horizontal = ExtractRois(r.View(), kIntrinsics, options);
  ASSERT_TRUE(horizontal.ok()) << horizontal.status();
  EXPECT_GT(along_up(*horizontal), 0.999);
  ASSERT_EQ(horizontal->rois.size(), 3u);
  for (const Box& box : scene.boxes) {
    const PixelBox truth = ProjectedBox(box, 0, world_from_camera);
    const auto [roi, iou] = BestMatch(*horizontal, truth);
    EXPECT_GE(iou, 0.8) << "truth " << Str(truth) << " roi "
                        << (roi ? Str(roi->points_box) : "none");
  }
}

TEST(RoiTest, DepthImageGivesTheSameBoxesAsTheCloud) {
  const Rendered r = Render(ThreeBoxes());
  absl::StatusOr<RoiResult> from_cloud = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(from_cloud.ok()) << from_cloud.status();

  std::vector<float> metres(kPixels);
  std::vector<uint16_t> millimetres(kPixels);
  for (size_t i = 0; i < kPixels; ++i) {
    const float z = r.xyz[3 * i + 2];
    metres[i] = z;  // NaN stays NaN: no depth
    millimetres[i] = std::isnan(z) ? 0 : static_cast<uint16_t>(std::lround(z * 1000));
  }
  DepthView depth;
  depth.width = kWidth;
  depth.height = kHeight;
  depth.rgb = r.rgb.data();
  depth.depth_f32 = metres.data();
  depth.metres_per_unit = 1;
  absl::StatusOr<RoiResult> from_float = ExtractRoisFromDepth(depth, kIntrinsics, {});
  ASSERT_TRUE(from_float.ok()) << from_float.status();
  ExpectSameBoxes(*from_cloud, *from_float, 0);

  depth.depth_f32 = nullptr;
  depth.depth_u16 = millimetres.data();
  depth.metres_per_unit = 0.001;
  absl::StatusOr<RoiResult> from_mm = ExtractRoisFromDepth(depth, kIntrinsics, {});
  ASSERT_TRUE(from_mm.ok()) << from_mm.status();
  ExpectSameBoxes(*from_cloud, *from_mm, 2);  // millimetre rounding moves edge points

  DepthView both = depth;
  both.depth_f32 = metres.data();
  EXPECT_EQ(ExtractRoisFromDepth(both, kIntrinsics, {}).status().code(),
            absl::StatusCode::kInvalidArgument);
  DepthView scale = depth;
  scale.metres_per_unit = 0;
  EXPECT_EQ(ExtractRoisFromDepth(scale, kIntrinsics, {}).status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(RoiTest, ClusterMethodsAndBoxSourcesAgree) {
  const Rendered r = Render(ThreeBoxes());
  absl::StatusOr<RoiResult> grid = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(grid.ok()) << grid.status();
  for (const ClusterMethod method : {ClusterMethod::kOrganizedPcl, ClusterMethod::kKdTree}) {
    RoiOptions options;
    options.cluster_method = method;
    absl::StatusOr<RoiResult> other = ExtractRois(r.View(), kIntrinsics, options);
    ASSERT_TRUE(other.ok()) << other.status();
    ExpectSameBoxes(*grid, *other, 0);
  }
  RoiOptions projection;
  projection.box_source = BoxSource::kProjection;
  absl::StatusOr<RoiResult> projected = ExtractRois(r.View(), kIntrinsics, projection);
  ASSERT_TRUE(projected.ok()) << projected.status();
  ExpectSameBoxes(*grid, *projected, 0);
}

// A one-pixel column of missing depth through a box (Kinect drops pixels like this at edges and
// on dark or shiny patches): the grid with organized_window >= 2 and the k-d tree bridge it; the
// 4-neighbour PCL segmentation and a 1-pixel window split the box in two.
TEST(RoiTest, OnePixelDropoutSplitsOnlyTheNarrowNeighbourhoods) {
  Rendered r = Render(ThreeBoxes());
  const PixelBox first = ProjectedBox(ThreeBoxes().boxes[0]);
  const int column = first.x + first.width / 2;
  for (int v = 0; v < kHeight; ++v) {
    const size_t i = static_cast<size_t>(v) * kWidth + column;
    if (r.label[i] == 1) r.xyz[3 * i] = r.xyz[3 * i + 1] = r.xyz[3 * i + 2] = kNaN;
  }
  auto count = [&](ClusterMethod method, int window) {
    RoiOptions options;
    options.cluster_method = method;
    options.organized_window = window;
    absl::StatusOr<RoiResult> result = ExtractRois(r.View(), kIntrinsics, options);
    EXPECT_TRUE(result.ok()) << result.status();
    return result.ok() ? static_cast<int>(result->rois.size()) : -1;
  };
  EXPECT_EQ(count(ClusterMethod::kOrganizedGrid, 2), 3);
  EXPECT_EQ(count(ClusterMethod::kKdTree, 2), 3);
  EXPECT_EQ(count(ClusterMethod::kOrganizedGrid, 1), 4);
  EXPECT_EQ(count(ClusterMethod::kOrganizedPcl, 2), 4);
}

TEST(RoiTest, DeterministicAndSafeFromTwoThreads) {
  const Rendered r = Render(ThreeBoxes());
  absl::StatusOr<RoiResult> serial = ExtractRois(r.View(), kIntrinsics, {});
  ASSERT_TRUE(serial.ok()) << serial.status();
  std::vector<absl::StatusOr<RoiResult>> results(2, absl::UnknownError("not run"));
  std::vector<std::thread> threads;
  threads.reserve(2);
  for (int t = 0; t < 2; ++t) {
    threads.emplace_back([&, t] { results[t] = ExtractRois(r.View(), kIntrinsics, {}); });
  }
  for (auto& thread : threads) thread.join();
  for (const auto& result : results) {
    ASSERT_TRUE(result.ok()) << result.status();
    ASSERT_EQ(result->rois.size(), serial->rois.size());
    for (size_t k = 0; k < serial->rois.size(); ++k) {
      EXPECT_EQ(result->rois[k].indices, serial->rois[k].indices);
      EXPECT_EQ(result->rois[k].jpeg, serial->rois[k].jpeg);
    }
    EXPECT_EQ(result->table.normal, serial->table.normal);
  }
}

TEST(RoiTest, TimingsAreReported) {
  absl::StatusOr<RoiResult> result = ExtractRois(Render(ThreeBoxes()).View(), kIntrinsics, {});
  ASSERT_TRUE(result.ok()) << result.status();
  const RoiTimings& t = result->timings;
  for (double ms : {t.filter_ms, t.plane_ms, t.prism_ms, t.clusters_ms, t.crop_ms}) {
    EXPECT_GE(ms, 0);
  }
  EXPECT_GT(t.total_ms, 0);
  EXPECT_GE(t.total_ms + 1e-9, t.filter_ms + t.plane_ms + t.prism_ms + t.clusters_ms + t.crop_ms);
}

// --- LoadPcd, on small files written here (ASCII and binary PCD are plain enough to write).

std::string WriteFile(const std::string& name, const std::string& contents) {
  std::string path = testing::TempDir() + "/" + name;
  std::ofstream(path, std::ios::binary) << contents;
  return path;
}

std::string PcdHeader(const std::string& fields, const std::string& size, const std::string& type,
                      int width, int height, const std::string& data) {
  const std::string count = [&] {
    std::string c;
    for (char ch : fields) c += ch == ' ' ? " 1" : "";
    return "1" + c;
  }();
  return "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS " + fields + "\nSIZE " +
         size + "\nTYPE " + type + "\nCOUNT " + count + "\nWIDTH " + std::to_string(width) +
         "\nHEIGHT " + std::to_string(height) + "\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS " +
         std::to_string(width * height) + "\nDATA " + data + "\n";
}

TEST(LoadPcdTest, ReadsAnOrganizedAsciiCloudWithColourAndLabels) {
  // 3x2, rgba packed as PCL does (a << 24 | r << 16 | g << 8 | b); one missing point.
  std::string body;
  for (int i = 0; i < 6; ++i) {
    const uint32_t rgba = 0xff000000u | (10u * i) << 16 | (20u * i) << 8 | (30u * i);
    body += i == 4 ? "nan nan nan "
                   : std::to_string(0.1 * i) + " " + std::to_string(-0.1 * i) + " " +
                         std::to_string(1 + 0.1 * i) + " ";
    body += std::to_string(rgba) + " " + std::to_string(i == 4 ? 0 : 20 + i) + "\n";
  }
  const std::string path =
      WriteFile("organized.pcd",
                PcdHeader("x y z rgba label", "4 4 4 4 4", "F F F U U", 3, 2, "ascii") + body);
  absl::StatusOr<LoadedCloud> cloud = LoadPcd(path);
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  EXPECT_EQ(cloud->width, 3);
  EXPECT_EQ(cloud->height, 2);
  ASSERT_EQ(cloud->xyz.size(), 18u);
  ASSERT_EQ(cloud->rgb.size(), 18u);
  ASSERT_EQ(cloud->labels.size(), 6u);
  EXPECT_FLOAT_EQ(cloud->xyz[6], 0.2f);  // point 2
  EXPECT_FLOAT_EQ(cloud->xyz[7], -0.2f);
  EXPECT_FLOAT_EQ(cloud->xyz[8], 1.2f);
  EXPECT_TRUE(std::isnan(cloud->xyz[12]));  // point 4
  EXPECT_EQ(cloud->rgb[15], 50);            // point 5
  EXPECT_EQ(cloud->rgb[16], 100);
  EXPECT_EQ(cloud->rgb[17], 150);
  EXPECT_EQ(cloud->labels[5], 25u);
  EXPECT_EQ(cloud->labels[4], 0u);
  const CloudView view = cloud->View();
  EXPECT_EQ(view.xyz, cloud->xyz.data());
  EXPECT_EQ(view.rgb, cloud->rgb.data());
}

TEST(LoadPcdTest, ReadsABinaryCloudWithoutColour) {
  std::string data;
  const float points[4][3] = {{0, 0, 1}, {0.1f, 0, 1}, {0, 0.1f, 1}, {0.1f, 0.1f, 1}};
  data.append(reinterpret_cast<const char*>(points), sizeof(points));
  const std::string path =
      WriteFile("binary.pcd", PcdHeader("x y z", "4 4 4", "F F F", 2, 2, "binary") + data);
  absl::StatusOr<LoadedCloud> cloud = LoadPcd(path);
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  EXPECT_EQ(cloud->width, 2);
  EXPECT_EQ(cloud->height, 2);
  EXPECT_FLOAT_EQ(cloud->xyz[9], 0.1f);
  EXPECT_TRUE(cloud->rgb.empty());
  EXPECT_TRUE(cloud->labels.empty());
  EXPECT_EQ(cloud->View().rgb, nullptr);
}

// mOSD's test43/56/58 are unorganized (HEIGHT 1): refused with a message that says so.
TEST(LoadPcdTest, RefusesAnUnorganizedCloud) {
  std::string body;
  for (int i = 0; i < 5; ++i) body += "0.1 0.2 1.0 4278190080 0\n";
  const std::string path =
      WriteFile("unorganized.pcd",
                PcdHeader("x y z rgba label", "4 4 4 4 4", "F F F U U", 5, 1, "ascii") + body);
  absl::StatusOr<LoadedCloud> cloud = LoadPcd(path);
  EXPECT_EQ(cloud.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(cloud.status().message().find("HEIGHT 1"), std::string::npos) << cloud.status();
  EXPECT_NE(cloud.status().message().find("unorganized"), std::string::npos) << cloud.status();
}

TEST(LoadPcdTest, MissingFileIsNotFoundAndGarbageIsAnError) {
  EXPECT_EQ(LoadPcd(testing::TempDir() + "/no-such.pcd").status().code(),
            absl::StatusCode::kNotFound);
  const std::string path = WriteFile("garbage.pcd", "this is not a point cloud\n");
  const absl::Status s = LoadPcd(path).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss) << s;
  EXPECT_NE(s.message().find(path), std::string::npos) << s;
}

}  // namespace
}  // namespace odu::client
