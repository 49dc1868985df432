// ROI extraction on real data: the 18 mOSD Kinect clouds of ../shared/data/mosd ($ODU_DATA/mosd),
// with per-point ground truth. `ctest -R RoiEval -V` prints the tables of
// docs/EVALUATION.md.
//
// Ground truth: label div 10 = object for labels >= 20 (1-9: table, 0: no point). An object's box
// is the box of its labelled pixels (the point index is the pixel).
// Metrics, per cloud and overall:
//   found        an object is found when some ROI's crop box (Roi::x, y, width, height, padding
//                included: what the server sees) has IoU >= 0.5 with its box;
//   recall       found objects / objects;
//   precision    ROIs whose crop box has IoU >= 0.5 with some object's box / ROIs;
//   split        over-segmentation: an object of which >= 2 ROIs each hold >= 20 % of its points;
//   merged       under-segmentation: a ROI that holds >= 20 % of the points of each of >= 2
//                objects (point-based, so a merge is seen even when the merged box matches
//                neither object at IoU 0.5);
//   box-merged   the box version: a ROI whose crop box has IoU >= 0.5 with >= 2 objects' boxes;
//   time         ExtractRois's total_ms (median over the clouds).
// A scene "does not touch" when the smallest 3D distance between points of two different objects
// (k-d tree) exceeds kApartGap, 1 cm (the default cluster tolerance when the split was made; fixed,
// so that the column means the same whatever the options).
//
// The split (issue 11): the 18 clouds in labels_summary.tsv's order, alternately into a *choosing*
// half (1st, 3rd, ...: learn0, learn30, test0, test16, test24, test31, test44, test50, test60) on
// which every option is chosen, and a *reporting* half (learn20, learn40, test8, test20, test28,
// test35, test45, test55, test64) that is only reported. Each half has simple and cluttered scenes
// (4 and 3 scenes apart).
#include <gtest/gtest.h>
#include <pcl/kdtree/kdtree_flann.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <limits>
#include <map>
#include <memory>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "odu/client/roi.h"
#include "roi_clusters.h"

namespace odu::client {
namespace {

constexpr double kFoundIou = 0.5;
constexpr double kShareOfObject = 0.2;
constexpr double kApartGap = 0.01;  // metres

const char* const kClouds[] = {
    "learn/learn0", "learn/learn20", "learn/learn30", "learn/learn40", "test/test0",  "test/test8",
    "test/test16",  "test/test20",   "test/test24",   "test/test28",   "test/test31", "test/test35",
    "test/test44",  "test/test45",   "test/test50",   "test/test55",   "test/test60", "test/test64",
};

Intrinsics MosdIntrinsics() { return {525, 525, 319.5, 239.5}; }

// $ODU_DATA, else ODU_DATA_DIR_DEFAULT (../shared/data of the source tree).
std::string DataDir() {
  const char* env = std::getenv("ODU_DATA");  // NOLINT(concurrency-mt-unsafe): no setenv here
  return env != nullptr && *env != '\0' ? env : ODU_DATA_DIR_DEFAULT;
}

std::string MosdDir() {
  const std::string mosd = DataDir() + "/mosd";
  return std::filesystem::exists(mosd + "/test/test0.pcd") ? mosd : "";
}

struct Object {
  int id = 0;
  std::vector<int> pixels;  // ascending
  PixelBox box;
  double gap = std::numeric_limits<double>::infinity();  // metres to the nearest other object
};

struct Scene {
  std::string name;
  LoadedCloud cloud;
  std::vector<Object> objects;
  double min_gap = std::numeric_limits<double>::infinity();
};

double Iou(int ax, int ay, int aw, int ah, const PixelBox& b) {
  const int x0 = std::max(ax, b.x), y0 = std::max(ay, b.y);
  const int x1 = std::min(ax + aw, b.x + b.width), y1 = std::min(ay + ah, b.y + b.height);
  if (x1 <= x0 || y1 <= y0) return 0;
  const double inter = static_cast<double>(x1 - x0) * (y1 - y0);
  return inter / (static_cast<double>(aw) * ah + static_cast<double>(b.width) * b.height - inter);
}

double Iou(const Roi& r, const PixelBox& b) { return Iou(r.x, r.y, r.width, r.height, b); }

// Objects from the labels, with boxes and the smallest distance to any other object (k-d tree).
Scene MakeScene(const std::string& name, LoadedCloud cloud) {
  Scene scene;
  scene.name = name;
  std::map<int, Object> objects;
  for (int i = 0; i < static_cast<int>(cloud.labels.size()); ++i) {
    const uint32_t label = cloud.labels[i];
    if (label < 20) continue;
    Object& o = objects[static_cast<int>(label / 10)];
    o.id = static_cast<int>(label / 10);
    o.pixels.push_back(i);
  }
  const int width = cloud.width;
  for (auto& [id, o] : objects) {
    int u0 = width, v0 = cloud.height, u1 = -1, v1 = -1;
    for (int i : o.pixels) {
      u0 = std::min(u0, i % width);
      u1 = std::max(u1, i % width);
      v0 = std::min(v0, i / width);
      v1 = std::max(v1, i / width);
    }
    o.box = {u0, v0, u1 - u0 + 1, v1 - v0 + 1};
    scene.objects.push_back(o);
  }
  auto points_of = [&](const Object& o) {
    auto points = std::make_shared<pcl::PointCloud<pcl::PointXYZ>>();
    for (int i : o.pixels) {
      const float* p = &cloud.xyz[3 * static_cast<size_t>(i)];
      if (std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2])) {
        points->push_back(pcl::PointXYZ(p[0], p[1], p[2]));
      }
    }
    return points;
  };
  for (size_t a = 0; a < scene.objects.size(); ++a) {
    auto points_a = points_of(scene.objects[a]);
    if (points_a->empty()) continue;
    pcl::KdTreeFLANN<pcl::PointXYZ> tree;
    tree.setInputCloud(points_a);
    pcl::Indices nearest(1);
    std::vector<float> distance2(1);
    for (size_t b = a + 1; b < scene.objects.size(); ++b) {
      double gap2 = std::numeric_limits<double>::infinity();
      const auto points_b = points_of(scene.objects[b]);
      for (const auto& p : *points_b) {
        if (tree.nearestKSearch(p, 1, nearest, distance2) == 1) {
          gap2 = std::min(gap2, static_cast<double>(distance2[0]));
        }
      }
      const double gap = std::sqrt(gap2);
      scene.objects[a].gap = std::min(scene.objects[a].gap, gap);
      scene.objects[b].gap = std::min(scene.objects[b].gap, gap);
      scene.min_gap = std::min(scene.min_gap, gap);
    }
  }
  scene.cloud = std::move(cloud);
  return scene;
}

struct SceneScore {
  int objects = 0;
  int found = 0;
  int found_tight = 0;  // with the points' box (no padding) instead of the crop
  int isolated = 0;     // objects farther than the tolerance from every other one
  int isolated_found = 0;
  int rois = 0;
  int matched_rois = 0;
  int split = 0;
  int merged = 0;
  int box_merged = 0;
  RoiTimings timings;
  std::string error;
};

SceneScore Score(const Scene& scene, const RoiResult& result) {
  SceneScore s;
  s.objects = static_cast<int>(scene.objects.size());
  s.rois = static_cast<int>(result.rois.size());
  s.timings = result.timings;
  // share[r][o]: fraction of object o's points held by ROI r.
  std::vector<std::vector<double>> share(result.rois.size(),
                                         std::vector<double>(scene.objects.size(), 0));
  for (size_t r = 0; r < result.rois.size(); ++r) {
    const std::vector<int>& roi_points = result.rois[r].indices;
    for (size_t o = 0; o < scene.objects.size(); ++o) {
      const std::vector<int>& gt = scene.objects[o].pixels;
      std::vector<int> common;
      std::set_intersection(roi_points.begin(), roi_points.end(), gt.begin(), gt.end(),
                            std::back_inserter(common));
      share[r][o] = static_cast<double>(common.size()) / static_cast<double>(gt.size());
    }
  }
  for (size_t o = 0; o < scene.objects.size(); ++o) {
    const Object& object = scene.objects[o];
    bool found = false, found_tight = false;
    int holders = 0;
    for (size_t r = 0; r < result.rois.size(); ++r) {
      const Roi& roi = result.rois[r];
      found = found || Iou(roi, object.box) >= kFoundIou;
      const PixelBox& t = roi.points_box;
      found_tight = found_tight || Iou(t.x, t.y, t.width, t.height, object.box) >= kFoundIou;
      holders += share[r][o] >= kShareOfObject ? 1 : 0;
    }
    s.found += found ? 1 : 0;
    s.found_tight += found_tight ? 1 : 0;
    s.split += holders >= 2 ? 1 : 0;
    if (object.gap > kApartGap) {
      ++s.isolated;
      s.isolated_found += found ? 1 : 0;
    }
  }
  for (size_t r = 0; r < result.rois.size(); ++r) {
    int matches = 0, held = 0;
    for (size_t o = 0; o < scene.objects.size(); ++o) {
      matches += Iou(result.rois[r], scene.objects[o].box) >= kFoundIou ? 1 : 0;
      held += share[r][o] >= kShareOfObject ? 1 : 0;
    }
    s.matched_rois += matches > 0 ? 1 : 0;
    s.box_merged += matches >= 2 ? 1 : 0;
    s.merged += held >= 2 ? 1 : 0;
  }
  return s;
}

double Median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 == 1 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

// Which clouds a summary counts: kClouds[k] is in the choosing half for even k.
enum class Half { kChoosing, kReporting, kAll };

bool InHalf(int k, Half half) {
  return half == Half::kAll || (k % 2 == 0) == (half == Half::kChoosing);
}

const char* HalfName(Half half) {
  return half == Half::kChoosing ? "choosing" : half == Half::kReporting ? "reporting" : "all 18";
}

struct Summary {
  int objects = 0, found = 0, found_tight = 0, rois = 0, matched_rois = 0, split = 0, merged = 0,
      box_merged = 0, errors = 0;
  int apart_objects = 0, apart_found = 0;  // in scenes whose objects do not touch
  int isolated = 0, isolated_found = 0;
  int apart_scenes = 0;
  double median_ms = 0, median_filter_ms = 0, median_plane_ms = 0, median_prism_ms = 0,
         median_clusters_ms = 0, median_crop_ms = 0;
  double recall() const { return objects ? static_cast<double>(found) / objects : 0; }
  double apart_recall() const {
    return apart_objects ? static_cast<double>(apart_found) / apart_objects : 0;
  }
  double precision() const { return rois ? static_cast<double>(matched_rois) / rois : 0; }
};

class RoiEval : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    const std::string dir = MosdDir();
    if (dir.empty()) return;
    scenes_ = new std::vector<Scene>();
    for (const char* name : kClouds) {
      absl::StatusOr<LoadedCloud> cloud = LoadPcd(absl::StrCat(dir, "/", name, ".pcd"));
      ASSERT_TRUE(cloud.ok()) << cloud.status();
      ASSERT_FALSE(cloud->labels.empty()) << name << " has no label field";
      scenes_->push_back(MakeScene(name, *std::move(cloud)));
    }
  }
  static void TearDownTestSuite() {
    delete scenes_;
    scenes_ = nullptr;
  }
  void SetUp() override {
    if (scenes_ == nullptr) {
      GTEST_SKIP() << "mOSD clouds not found (../shared/data/mosd or $ODU_DATA/mosd)";
    }
  }

  // Runs `options` on every cloud (in kClouds' order); prints the per-cloud table when `table` is
  // set.
  static std::vector<SceneScore> Run(const RoiOptions& options, bool table) {
    std::vector<SceneScore> scores;
    if (table) {
      std::printf(
          "| cloud | half | objects | min gap (cm) | ROIs | found | found (tight box) | false ROIs "
          "| "
          "split | merged | box-merged | ms |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    }
    for (int k = 0; k < static_cast<int>(scenes_->size()); ++k) {
      const Scene& scene = (*scenes_)[k];
      absl::StatusOr<RoiResult> result = ExtractRois(scene.cloud.View(), MosdIntrinsics(), options);
      SceneScore s;
      if (result.ok()) {
        s = Score(scene, *result);
      } else {
        s.objects = static_cast<int>(scene.objects.size());
        s.error = result.status().ToString();
      }
      if (table) {
        std::printf("| %s | %s | %d | %.1f%s | %d | %d | %d | %d | %d | %d | %d | %.0f |%s\n",
                    scene.name.c_str(), InHalf(k, Half::kChoosing) ? "choosing" : "reporting",
                    s.objects, 100 * scene.min_gap, scene.min_gap > kApartGap ? "" : " (touch)",
                    s.rois, s.found, s.found_tight, s.rois - s.matched_rois, s.split, s.merged,
                    s.box_merged, s.timings.total_ms, s.error.c_str());
      }
      scores.push_back(std::move(s));
    }
    return scores;
  }

  // The scores of the clouds in `half`, summed.
  static Summary Summarize(const std::vector<SceneScore>& scores, Half half) {
    Summary sum;
    std::vector<double> total, filter, plane, prism, clusters, crop;
    for (int k = 0; k < static_cast<int>(scores.size()); ++k) {
      if (!InHalf(k, half)) continue;
      const SceneScore& s = scores[k];
      const bool apart = (*scenes_)[k].min_gap > kApartGap;
      sum.errors += s.error.empty() ? 0 : 1;
      sum.objects += s.objects;
      sum.found += s.found;
      sum.found_tight += s.found_tight;
      sum.rois += s.rois;
      sum.matched_rois += s.matched_rois;
      sum.split += s.split;
      sum.merged += s.merged;
      sum.box_merged += s.box_merged;
      sum.isolated += s.isolated;
      sum.isolated_found += s.isolated_found;
      if (apart) {
        ++sum.apart_scenes;
        sum.apart_objects += s.objects;
        sum.apart_found += s.found;
      }
      total.push_back(s.timings.total_ms);
      filter.push_back(s.timings.filter_ms);
      plane.push_back(s.timings.plane_ms);
      prism.push_back(s.timings.prism_ms);
      clusters.push_back(s.timings.clusters_ms);
      crop.push_back(s.timings.crop_ms);
    }
    sum.median_ms = Median(total);
    sum.median_filter_ms = Median(filter);
    sum.median_plane_ms = Median(plane);
    sum.median_prism_ms = Median(prism);
    sum.median_clusters_ms = Median(clusters);
    sum.median_crop_ms = Median(crop);
    return sum;
  }

  // All 18 clouds.
  static Summary Summarize(const std::vector<SceneScore>& scores) {
    return Summarize(scores, Half::kAll);
  }

  // Three rows for `setting`: the choosing half, the reporting half, all 18.
  static void PrintHalves(const std::string& setting, const std::vector<SceneScore>& scores) {
    for (Half half : {Half::kChoosing, Half::kReporting, Half::kAll}) {
      PrintSummary(absl::StrCat(setting, " [", HalfName(half), "]"), Summarize(scores, half));
    }
  }

  static void PrintSummaryHeader() {
    std::printf(
        "| setting | recall | recall, scenes apart | recall, isolated objects | recall (tight "
        "box) | precision | split | merged | box-merged | median ms (clusters ms) |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n");
  }
  static void PrintSummary(const std::string& setting, const Summary& s) {
    std::printf(
        "| %s | %.3f (%d/%d) | %.3f (%d/%d, %d scenes) | %.3f (%d/%d) | %.3f | %.3f (%d/%d) | %d "
        "| %d | %d | %.1f (%.1f) |%s\n",
        setting.c_str(), s.recall(), s.found, s.objects, s.apart_recall(), s.apart_found,
        s.apart_objects, s.apart_scenes,
        s.isolated ? static_cast<double>(s.isolated_found) / s.isolated : 0, s.isolated_found,
        s.isolated, s.objects ? static_cast<double>(s.found_tight) / s.objects : 0, s.precision(),
        s.matched_rois, s.rois, s.split, s.merged, s.box_merged, s.median_ms, s.median_clusters_ms,
        s.errors ? absl::StrCat(" ", s.errors, " errors").c_str() : "");
  }

  static std::vector<Scene>* scenes_;
};

std::vector<Scene>* RoiEval::scenes_ = nullptr;

// The shipped defaults: the per-cloud table of docs/EVALUATION.md, the summary per half, and the
// guard at the measured level.
TEST_F(RoiEval, DefaultsOnMosd) {
  const RoiOptions options;
  const std::vector<SceneScore> scores = Run(options, /*table=*/true);
  const Summary s = Summarize(scores);
  std::printf("\n");
  PrintSummaryHeader();
  PrintHalves("defaults", scores);
  std::printf("median stage ms: filter %.1f, plane %.1f, prism %.1f, clusters %.1f, crop %.1f\n",
              s.median_filter_ms, s.median_plane_ms, s.median_prism_ms, s.median_clusters_ms,
              s.median_crop_ms);
  // Issue 11's targets on the scenes whose objects do not touch, and guards at the measured levels
  // (deterministic: RANSAC has a fixed seed) less about two objects or three ROIs: 15/15 apart,
  // 39/40 isolated, 82/92 found and 94/123 ROIs right when written (issue 4's defaults: 51/92,
  // 54/77).
  EXPECT_EQ(s.errors, 0);
  EXPECT_GE(s.apart_recall(), 0.95);
  EXPECT_GE(s.isolated ? static_cast<double>(s.isolated_found) / s.isolated : 0, 0.925);
  EXPECT_GE(s.recall(), 0.87);
  EXPECT_GE(s.precision(), 0.74);
  // The half no option was chosen on, on its own (46/51 found, 55/76 ROIs right when written).
  const Summary reporting = Summarize(scores, Half::kReporting);
  EXPECT_GE(reporting.recall(), 0.86);
  EXPECT_GE(reporting.precision(), 0.69);
}

// The three clustering methods and the padding, everything else at its default.
TEST_F(RoiEval, ClusterMethodsAndPadding) {
  PrintSummaryHeader();
  const std::pair<const char*, ClusterMethod> methods[] = {
      {"kOrganizedGrid", ClusterMethod::kOrganizedGrid},
      {"kOrganizedPcl", ClusterMethod::kOrganizedPcl},
      {"kKdTree", ClusterMethod::kKdTree},
  };
  std::vector<Summary> by_method;
  for (const auto& [name, method] : methods) {
    RoiOptions options;
    options.cluster_method = method;
    by_method.push_back(Summarize(Run(options, false)));
    PrintSummary(name, by_method.back());
  }
  // The organized fast paths find what the k-d tree finds (within an object).
  EXPECT_GE(by_method[0].found, by_method[2].found - 1);
  EXPECT_GE(by_method[1].found, by_method[2].found - 1);
  RoiOptions no_padding;
  no_padding.padding_px = 0;
  PrintSummary("padding_px 0", Summarize(Run(no_padding, false)));
  RoiOptions projection;
  projection.box_source = BoxSource::kProjection;
  PrintSummary("kProjection", Summarize(Run(projection, false)));
  // The occlusion merge's three modes: offering the unions beside their parts finds every object
  // that either finds (a superset of ROIs).
  const std::pair<const char*, OcclusionMerge> merges[] = {
      {"occlusion kOff", OcclusionMerge::kOff},
      {"occlusion kAddUnion (default)", OcclusionMerge::kAddUnion},
      {"occlusion kReplace", OcclusionMerge::kReplace},
  };
  std::vector<Summary> by_merge;
  for (const auto& [name, merge] : merges) {
    RoiOptions options;
    options.occlusion_merge = merge;
    by_merge.push_back(Summarize(Run(options, false)));
    PrintSummary(name, by_merge.back());
  }
  EXPECT_GE(by_merge[1].found, std::max(by_merge[0].found, by_merge[2].found));
  EXPECT_GE(by_merge[1].apart_found, by_merge[0].apart_found);
}

// One Kinect frame stored twice by PCL's grabber tests: as an organized PCD and as 16-bit depth
// (mm) + RGB TIFFs. Both entry points must give the same ROIs.
TEST(RoiRealData, DepthImageGivesTheCloudsRoisOnAKinectFrame) {
  const std::string dir = DataDir() + "/pcl-clouds/grabber_sequences/";
  const std::string stem = "frame_20121214T142255.814212";
  if (!std::filesystem::exists(dir + "pcd/" + stem + ".pcd")) {
    GTEST_SKIP() << "pcl-clouds/grabber_sequences not found (../shared/data or $ODU_DATA)";
  }
  absl::StatusOr<LoadedCloud> cloud = LoadPcd(dir + "pcd/" + stem + ".pcd");
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  const cv::Mat depth = cv::imread(dir + "tiff/" + stem + "_depth.tiff", cv::IMREAD_ANYDEPTH);
  const cv::Mat bgr = cv::imread(dir + "tiff/" + stem + "_rgb.tiff", cv::IMREAD_COLOR);
  ASSERT_EQ(depth.type(), CV_16UC1);
  ASSERT_EQ(bgr.type(), CV_8UC3);
  cv::Mat rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  const Intrinsics intrinsics = {525, 525, 320, 240};  // pclzf/*.xml
  absl::StatusOr<RoiResult> from_cloud = ExtractRois(cloud->View(), intrinsics, {});
  ASSERT_TRUE(from_cloud.ok()) << from_cloud.status();
  DepthView view;
  view.width = depth.cols;
  view.height = depth.rows;
  view.depth_u16 = depth.ptr<uint16_t>();
  view.metres_per_unit = 0.001;
  view.rgb = rgb.ptr<uint8_t>();
  absl::StatusOr<RoiResult> from_depth = ExtractRoisFromDepth(view, intrinsics, {});
  ASSERT_TRUE(from_depth.ok()) << from_depth.status();
  ASSERT_GE(from_cloud->rois.size(), 2u);  // the laptop and the box, at least
  ASSERT_EQ(from_depth->rois.size(), from_cloud->rois.size());
  for (size_t k = 0; k < from_cloud->rois.size(); ++k) {
    const Roi& a = from_cloud->rois[k];
    const Roi& b = from_depth->rois[k];
    EXPECT_EQ(a.indices, b.indices) << k;
    EXPECT_EQ(a.x, b.x);
    EXPECT_EQ(a.y, b.y);
    EXPECT_EQ(a.width, b.width);
    EXPECT_EQ(a.height, b.height);
  }
  std::printf("grabber frame: %zu ROIs; %.1f ms from the cloud, %.1f ms from the depth image\n",
              from_cloud->rois.size(), from_cloud->timings.total_ms, from_depth->timings.total_ms);
}

// PCL's milk.pcd is unorganized (HEIGHT 1), as mOSD's test43/56/58 are.
TEST(RoiRealData, LoadPcdRefusesARealUnorganizedCloud) {
  const std::string path = DataDir() + "/pcl-clouds/milk.pcd";
  if (!std::filesystem::exists(path)) {
    GTEST_SKIP() << "pcl-clouds/milk.pcd not found (../shared/data or $ODU_DATA)";
  }
  const absl::Status s = LoadPcd(path).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(s.message().find("HEIGHT 1"), std::string::npos) << s;
}

// The options of ExtractRois as issue 4 shipped them (before the concave-crease cut): the
// baseline of issue 11's changes, run beside the new defaults so that times compare.
RoiOptions IssueFourDefaults() {
  RoiOptions options;
  options.crease_angle_deg = 0;
  options.tolerance_depth_steps = 0;
  return options;
}

// Issue 11: the concave-crease cut and its parameters, the depth-scaled tolerance, one at a time
// around the defaults, each row on the choosing half (where the defaults were chosen), the
// reporting half and all 18. Slow; run with --gtest_also_run_disabled_tests.
TEST_F(RoiEval, DISABLED_CreaseSweep) {
  PrintSummaryHeader();
  auto run = [&](const std::string& name, auto set) {
    RoiOptions options;
    set(options);
    PrintHalves(name, Run(options, false));
  };
  run("issue-4 defaults (no crease cut, fixed tolerance)",
      [](RoiOptions& o) { o = IssueFourDefaults(); });
  run("defaults", [](RoiOptions&) {});
  run("tolerance_depth_steps 0 (fixed tolerance)",
      [](RoiOptions& o) { o.tolerance_depth_steps = 0; });
  for (double v : {20.0, 30.0, 60.0}) {
    run(absl::StrCat("crease_angle_deg ", v), [&](RoiOptions& o) { o.crease_angle_deg = v; });
  }
  for (double v : {0.005, 0.0075, 0.015, 0.02}) {
    run(absl::StrCat("normal_radius ", v), [&](RoiOptions& o) { o.normal_radius = v; });
  }
  const std::pair<const char*, OcclusionMerge> merges[] = {
      {"occlusion kOff", OcclusionMerge::kOff},
      {"occlusion kReplace", OcclusionMerge::kReplace},
  };
  for (const auto& named : merges) {
    const OcclusionMerge merge = named.second;  // clang 14 cannot capture a structured binding
    run(named.first, [&](RoiOptions& o) { o.occlusion_merge = merge; });
  }
  for (double v : {0.0075, 0.015}) {
    run(absl::StrCat("cluster_tolerance ", v), [&](RoiOptions& o) { o.cluster_tolerance = v; });
  }
  for (int v : {100, 1000}) {
    run(absl::StrCat("min_cluster_points ", v), [&](RoiOptions& o) { o.min_cluster_points = v; });
  }
}

// How the defaults were chosen: one parameter at a time around the defaults, on the same 18
// clouds (there is no held-out set). Slow; run with --gtest_also_run_disabled_tests.
TEST_F(RoiEval, DISABLED_Sweep) {
  PrintSummaryHeader();
  auto run = [&](const std::string& name, auto set) {
    RoiOptions options = IssueFourDefaults();
    options.occlusion_merge = OcclusionMerge::kOff;  // as when the defaults were chosen
    set(options);
    PrintHalves(name, Run(options, false));
  };
  for (double v : {0.005, 0.0075, 0.01, 0.015, 0.02, 0.03}) {
    run(absl::StrCat("cluster_tolerance ", v), [&](RoiOptions& o) { o.cluster_tolerance = v; });
  }
  for (double v : {0.005, 0.01, 0.015, 0.02, 0.03}) {
    run(absl::StrCat("min_height ", v), [&](RoiOptions& o) { o.min_height = v; });
  }
  for (double v : {0.0, 0.01, 0.02}) {
    run(absl::StrCat("hull_margin ", v), [&](RoiOptions& o) { o.hull_margin = v; });
  }
  for (int v : {1, 2, 3, 4}) {
    run(absl::StrCat("organized_window ", v), [&](RoiOptions& o) { o.organized_window = v; });
  }
  for (int v : {50, 100, 300, 1000, 2000}) {
    run(absl::StrCat("min_cluster_points ", v), [&](RoiOptions& o) { o.min_cluster_points = v; });
  }
  for (double v : {0.005, 0.01, 0.015, 0.02, 0.03}) {
    run(absl::StrCat("plane_distance ", v), [&](RoiOptions& o) { o.plane_distance = v; });
  }
  for (int v : {0, 5, 10, 20}) {
    run(absl::StrCat("padding_px ", v), [&](RoiOptions& o) { o.padding_px = v; });
  }
  run("padding_px 0, padding_fraction 0.1", [&](RoiOptions& o) {
    o.padding_px = 0;
    o.padding_fraction = 0.1;
  });
}

}  // namespace
}  // namespace odu::client
