// The robot's side end to end (paper IV-A then IV-B): an RGB-D frame of a table with objects
// on it -> regions of interest (odu::client ROI extraction) -> a JPEG crop per region ->
// Recognize on a real odufinder-server -> a label per object. Also through the command line
// (`odufinder recognize-cloud CLOUD.pcd --server ...`) on the same frame written as a PCD.
//
// The frame is synthetic, so the truth is known: a camera 1 m above a table, looking straight
// down; boxes of known footprint and height stand on it, their tops printed with opencv-doc
// sample images (the catalog the server was trained on), one box printed with an image the
// catalog does not have. Depth has Kinect-like noise.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <limits>
#include <map>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <string>
#include <vector>

#include "nlohmann/json.hpp"
#include "odu/client/client.h"
#include "odu/client/roi.h"
#include "server_harness.h"
#include "test_support.h"

namespace odu::testing {
namespace {

constexpr int kWidth = 960;
constexpr int kHeight = 720;
const client::Intrinsics kIntrinsics = {800, 800, 479.5, 359.5};
constexpr double kTableDepth = 1.0;  // metres, camera to table top

struct Object {
  std::string texture;  // opencv-doc sample printed on its top
  cv::Rect box;         // its top in image pixels
  double height;        // above the table, metres
};

struct Frame {
  std::vector<float> depth;  // metres, row-major
  cv::Mat bgr;
  std::vector<uint8_t> rgb;  // R G B, row-major
  std::vector<Object> objects;
};

// The scene: three catalog objects and one stranger, apart from each other.
Frame MakeFrame() {
  Frame f;
  f.objects = {
      {"box.png", cv::Rect(60, 80, 330, 230), 0.08},
      {"graf1.png", cv::Rect(520, 60, 360, 290), 0.05},
      {"starry_night.jpg", cv::Rect(90, 420, 340, 250), 0.12},
      {"messi5.jpg", cv::Rect(600, 430, 260, 240), 0.06},  // not in the catalog
  };
  // The table: a smooth shade of wood colour (no texture to speak of).
  f.bgr = cv::Mat(kHeight, kWidth, CV_8UC3);
  for (int v = 0; v < kHeight; ++v) {
    for (int u = 0; u < kWidth; ++u) {
      const int shade = 150 + (u + v) / 40;
      f.bgr.at<cv::Vec3b>(v, u) =
          cv::Vec3b(static_cast<uint8_t>(shade - 40), static_cast<uint8_t>(shade - 10),
                    static_cast<uint8_t>(shade + 20));
    }
  }
  f.depth.assign(static_cast<size_t>(kWidth) * kHeight, static_cast<float>(kTableDepth));
  for (const Object& o : f.objects) {
    cv::Mat print;
    cv::resize(LoadSample(o.texture), print, o.box.size(), 0, 0, cv::INTER_AREA);
    if (print.channels() == 1) cv::cvtColor(print, print, cv::COLOR_GRAY2BGR);
    print.copyTo(f.bgr(o.box));
    for (int v = o.box.y; v < o.box.y + o.box.height; ++v) {
      for (int u = o.box.x; u < o.box.x + o.box.width; ++u) {
        f.depth[static_cast<size_t>(v) * kWidth + u] = static_cast<float>(kTableDepth - o.height);
      }
    }
  }
  std::mt19937 rng(11);
  std::normal_distribution<float> gauss(0, 1);
  for (float& z : f.depth) z *= 1 + 0.0015f * z * gauss(rng);  // sigma 1.5 mm at 1 m
  f.rgb.resize(f.depth.size() * 3);
  for (int v = 0; v < kHeight; ++v) {
    for (int u = 0; u < kWidth; ++u) {
      const cv::Vec3b c = f.bgr.at<cv::Vec3b>(v, u);
      uint8_t* p = &f.rgb[3 * (static_cast<size_t>(v) * kWidth + u)];
      p[0] = c[2];
      p[1] = c[1];
      p[2] = c[0];
    }
  }
  return f;
}

double Iou(const cv::Rect& a, const cv::Rect& b) {
  const double inter = (a & b).area();
  return inter / (a.area() + b.area() - inter);
}

// The object whose top best overlaps `r` (IoU >= 0.5), or -1.
int TruthOf(const Frame& f, const cv::Rect& r) {
  int best = -1;
  double best_iou = 0.5;
  for (size_t k = 0; k < f.objects.size(); ++k) {
    const double iou = Iou(f.objects[k].box, r);
    if (iou >= best_iou) {
      best_iou = iou;
      best = static_cast<int>(k);
    }
  }
  return best;
}

std::string Stem(const std::string& name) { return name.substr(0, name.find('.')); }

std::string Jpeg(const cv::Mat& img) {
  std::vector<uint8_t> buf;
  cv::imencode(".jpg", img, buf, {cv::IMWRITE_JPEG_QUALITY, 92});
  return std::string(buf.begin(), buf.end());
}

// A server trained on the first six opencv-doc catalog samples (box, graf1, starry_night among
// them; messi5 is not), and a client on it.
struct Trained {
  std::unique_ptr<ServerProcess> server;
  std::unique_ptr<client::Client> client;
};

Trained TrainedServer() {
  Trained t;
  t.server = std::make_unique<ServerProcess>();
  if (!t.server->Start()) return {};
  client::ClientOptions o;
  o.address = "127.0.0.1:" + std::to_string(t.server->port());
  o.deadline_s = 60;
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(o);
  EXPECT_TRUE(c.ok()) << c.status();
  if (!c.ok()) return {};
  t.client = *std::move(c);
  for (size_t i = 0; i < 6; ++i) {
    const std::string& name = SampleCatalog()[i];
    EXPECT_NE(name, "messi5.jpg");
    absl::StatusOr<client::AddViewResult> r = t.client->AddView(Stem(name), Jpeg(LoadSample(name)));
    EXPECT_TRUE(r.ok()) << r.status();
  }
  absl::StatusOr<client::ModelStats> m = t.client->Retrain({});
  EXPECT_TRUE(m.ok()) << m.status();
  if (!m.ok()) return {};
  return t;
}

bool CatalogHas(const std::string& sample) {
  for (size_t i = 0; i < 6; ++i) {
    if (SampleCatalog()[i] == sample) return true;
  }
  return false;
}

TEST(RobotPipelineTest, RoisThenRecognizeGiveEachObjectsLabel) {
  const Frame f = MakeFrame();
  for (const Object& o : f.objects) ASSERT_EQ(CatalogHas(o.texture), o.texture != "messi5.jpg");
  Trained t = TrainedServer();
  ASSERT_TRUE(t.client);

  client::DepthView depth;
  depth.width = kWidth;
  depth.height = kHeight;
  depth.depth_f32 = f.depth.data();
  depth.metres_per_unit = 1;
  depth.rgb = f.rgb.data();
  absl::StatusOr<client::RoiResult> rois = client::ExtractRoisFromDepth(depth, kIntrinsics);
  ASSERT_TRUE(rois.ok()) << rois.status();
  ASSERT_EQ(rois->rois.size(), f.objects.size());

  std::map<int, std::string> label_of;  // object -> accepted label ("" = unknown)
  for (const client::Roi& roi : rois->rois) {
    const cv::Rect tight(roi.points_box.x, roi.points_box.y, roi.points_box.width,
                         roi.points_box.height);
    const int k = TruthOf(f, tight);
    ASSERT_GE(k, 0) << "ROI " << tight << " matches no object";
    ASSERT_FALSE(label_of.contains(k)) << "two ROIs on " << f.objects[k].texture;
    ASSERT_FALSE(roi.jpeg.empty());
    absl::StatusOr<client::Recognition> r = t.client->Recognize(roi.jpeg);
    ASSERT_TRUE(r.ok()) << r.status();
    label_of[k] = r->unknown || r->detections.empty() ? "" : r->detections[0].label;
    // The detection's box lies in the crop's pixels: it is inside the crop.
    if (!r->unknown && !r->detections.empty() && r->detections[0].box) {
      const client::Box& b = *r->detections[0].box;
      EXPECT_LE(b.x + b.width, roi.width + 2) << f.objects[k].texture;
      EXPECT_LE(b.y + b.height, roi.height + 2) << f.objects[k].texture;
    }
  }
  for (size_t k = 0; k < f.objects.size(); ++k) {
    const std::string& texture = f.objects[k].texture;
    const std::string want = CatalogHas(texture) ? Stem(texture) : "";
    EXPECT_EQ(label_of[static_cast<int>(k)], want) << texture;
  }
}

// Writes an organized binary PCD with x y z rgb (rgb packed in a float, as PCL does).
void WritePcd(const Frame& f, const std::string& path) {
  std::ofstream out(path, std::ios::binary);
  out << "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\n"
      << "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH " << kWidth << "\nHEIGHT " << kHeight
      << "\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS " << kWidth * kHeight << "\nDATA binary\n";
  for (int v = 0; v < kHeight; ++v) {
    for (int u = 0; u < kWidth; ++u) {
      const size_t i = static_cast<size_t>(v) * kWidth + u;
      const float z = f.depth[i];
      float p[4] = {static_cast<float>((u - kIntrinsics.cx) * z / kIntrinsics.fx),
                    static_cast<float>((v - kIntrinsics.cy) * z / kIntrinsics.fy), z, 0};
      const uint32_t rgb = (uint32_t{f.rgb[3 * i]} << 16) | (uint32_t{f.rgb[3 * i + 1]} << 8) |
                           uint32_t{f.rgb[3 * i + 2]};
      std::memcpy(&p[3], &rgb, 4);
      out.write(reinterpret_cast<const char*>(p), sizeof(p));
    }
  }
}

TEST(RobotPipelineTest, RecognizeCloudCommandLabelsEachRegion) {
  const Frame f = MakeFrame();
  Trained t = TrainedServer();
  ASSERT_TRUE(t.client);
  char dir[] = "/tmp/odu_pipeline_XXXXXX";
  ASSERT_NE(mkdtemp(dir), nullptr);
  const std::string pcd = std::string(dir) + "/frame.pcd";
  const std::string annotated = std::string(dir) + "/annotated.jpg";
  WritePcd(f, pcd);
  int rc = -1;
  const std::string intrinsics = "800,800,479.5,359.5";
  const std::string out =
      RunCommand(std::string(ODU_CLI_BIN) + " recognize-cloud " + pcd + " --intrinsics " +
                     intrinsics + " --server 127.0.0.1:" + std::to_string(t.server->port()) +
                     " --json --annotate " + annotated,
                 &rc);
  ASSERT_EQ(rc, 0) << out;
  const nlohmann::json j = nlohmann::json::parse(out, nullptr, /*allow_exceptions=*/false);
  ASSERT_TRUE(j.is_object()) << out;
  ASSERT_EQ(j["rois"].size(), f.objects.size()) << out;
  std::map<int, std::string> label_of;
  for (const nlohmann::json& roi : j["rois"]) {
    const cv::Rect r(roi["x"].get<int>(), roi["y"].get<int>(), roi["width"].get<int>(),
                     roi["height"].get<int>());  // padded crop: IoU with the top stays >= 0.5
    const int k = TruthOf(f, r);
    ASSERT_GE(k, 0) << roi.dump();
    ASSERT_FALSE(label_of.contains(k)) << "two ROIs on " << f.objects[k].texture;
    label_of[k] = roi["unknown"].get<bool>() ? "" : roi["label"].get<std::string>();
  }
  for (size_t k = 0; k < f.objects.size(); ++k) {
    const std::string& texture = f.objects[k].texture;
    EXPECT_EQ(label_of[static_cast<int>(k)], CatalogHas(texture) ? Stem(texture) : "")
        << texture << "\n"
        << out;
  }
  const cv::Mat a = cv::imread(annotated);
  EXPECT_EQ(a.cols, kWidth);
  EXPECT_EQ(a.rows, kHeight);

  // A server that is not there: the exit code is UNAVAILABLE (14) and the message says so.
  t.server->Stop();
  const std::string down =
      RunCommand(std::string(ODU_CLI_BIN) + " recognize-cloud " + pcd + " --intrinsics " +
                     intrinsics + " --server 127.0.0.1:1 2>&1",
                 &rc);
  EXPECT_EQ(rc, 14) << down;
  EXPECT_NE(down.find("127.0.0.1:1"), std::string::npos) << down;
  // ROIs in flight at once: 1..64.
  const std::string bad = RunCommand(std::string(ODU_CLI_BIN) + " recognize-cloud " + pcd +
                                         " --in-flight 0 --server 127.0.0.1:1 2>&1",
                                     &rc);
  EXPECT_GT(rc, 0) << bad;
  EXPECT_NE(bad.find("--in-flight: Value 0 not in range"), std::string::npos) << bad;
  std::remove(pcd.c_str());
  std::remove(annotated.c_str());
  rmdir(dir);
}

}  // namespace
}  // namespace odu::testing
