// Makes a development set of small, degraded crops (issue 11): what a robot sees of a product on
// a shelf one or two metres away, an 80-200 px crop, blurred, noisy, JPEG-compressed and
// lit by the store, matched against a catalog of a few such crops per product.
//
//   make_small_crops --catalog TRAIN.tsv [--queries VAL.tsv ...] --out DIR
//       [--views-per-label 5] [--queries-per-label 3] [--min-side 80] [--max-side 200]
//       [--seed 1]
//
// From the catalog manifest (e.g. grocery-packages/catalog-train.tsv, whose in-store training
// photos are never test queries), each label's photos are ordered by a hash of their path (a
// fixed, arbitrary order); the first --views-per-label become the new catalog, the next
// --queries-per-label become queries. Every image of each --queries manifest becomes a query
// too (e.g. queries-val.tsv). Paths whose file name contains "Iconic" (web catalog images, not
// photos) are skipped. Each image is degraded (Degrade below, seeded by the seed and its path)
// and written to DIR/img/NNNNN.jpg; DIR/catalog.tsv and DIR/queries.tsv list them with their
// labels, DIR/sources.tsv names each one's source. Deterministic: the same inputs and seed give
// the same bytes.
//
// The degradation is ours, written for this set: it is not the calibration's
// (MakeCalibrationImage), so that calibration error measured on this set measures transfer.
// Never use it to choose anything on a test split: it is meant for queries-val and training
// photos.
//
// Exit codes: 0 ok, 2 bad arguments, manifest or image (the message names the file).

#include <CLI/CLI.hpp>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "bench_flags.h"

namespace odu::bench {
namespace {

constexpr int kExitBadInput = 2;

struct Entry {
  std::string path;    // absolute or relative to the working directory
  std::string source;  // as written in the manifest
  std::string label;
};

// FNV-1a: a fixed order and per-image seeds that do not depend on the standard library.
uint64_t Hash(const std::string& s, uint64_t seed) {
  uint64_t h = 1469598103934665603ull ^ seed;
  for (unsigned char c : s) {
    h ^= c;
    h *= 1099511628211ull;
  }
  return h;
}

// SplitMix64: uniform doubles in [0, 1) from a seed, the same on every platform.
class Rng {
 public:
  explicit Rng(uint64_t seed) : state_(seed) {}
  double Uniform(double lo, double hi) {
    state_ += 0x9e3779b97f4a7c15ull;
    uint64_t z = state_;
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    z ^= z >> 31;
    return lo + (hi - lo) * static_cast<double>(z >> 11) * 0x1.0p-53;
  }

 private:
  uint64_t state_;
};

std::optional<std::vector<Entry>> ReadManifest(const std::string& manifest) {
  std::ifstream in(manifest);
  if (!in) {
    std::fprintf(stderr, "make_small_crops: cannot read %s\n", manifest.c_str());
    return std::nullopt;
  }
  const std::filesystem::path dir = std::filesystem::path(manifest).parent_path();
  std::vector<Entry> out;
  std::string line;
  int n = 0;
  while (std::getline(in, line)) {
    ++n;
    if (n == 1 || line.empty()) continue;  // header
    const size_t tab = line.find('\t');
    if (tab == std::string::npos) {
      std::fprintf(stderr, "make_small_crops: %s:%d has no tab\n", manifest.c_str(), n);
      return std::nullopt;
    }
    const std::string rel = line.substr(0, tab);
    out.push_back({(dir / rel).string(), rel, line.substr(tab + 1)});
  }
  return out;
}

// A small crop of a product photo: a random sub-window (70-100 % of each side: the product
// partly out of the crop or partly hidden), downscaled so that its longer side is uniform in
// [min_side, max_side] (INTER_AREA), then a defocus blur (Gaussian, sigma 0-1.2 px at the
// small size), a lighting change (gain 0.6-1.3, offset -25..25, a linear brightness gradient of
// up to +-20 % across the crop), sensor noise (Gaussian, sigma 1-6 grey levels) and JPEG at
// quality 35-90.
cv::Mat Degrade(const cv::Mat& image, uint64_t seed, int min_side, int max_side,
                std::vector<uint8_t>* jpeg) {
  Rng rng(seed);
  const double fw = rng.Uniform(0.7, 1.0), fh = rng.Uniform(0.7, 1.0);
  const int w = std::max(8, static_cast<int>(image.cols * fw));
  const int h = std::max(8, static_cast<int>(image.rows * fh));
  const int x = static_cast<int>(rng.Uniform(0, image.cols - w + 1));
  const int y = static_cast<int>(rng.Uniform(0, image.rows - h + 1));
  cv::Mat crop = image(cv::Rect(x, y, w, h));
  const double side = rng.Uniform(min_side, max_side);
  const double scale = std::min(1.0, side / std::max(w, h));
  cv::Mat small;
  cv::resize(crop, small,
             cv::Size(std::max(1, static_cast<int>(std::lround(w * scale))),
                      std::max(1, static_cast<int>(std::lround(h * scale)))),
             0, 0, cv::INTER_AREA);
  const double sigma = rng.Uniform(0, 1.2);
  if (sigma > 0.3) cv::GaussianBlur(small, small, cv::Size(0, 0), sigma);
  cv::Mat f;
  small.convertTo(f, CV_32F);
  const double gain = rng.Uniform(0.6, 1.3), offset = rng.Uniform(-25, 25);
  const double gx = rng.Uniform(-0.2, 0.2), gy = rng.Uniform(-0.2, 0.2);
  const double noise = rng.Uniform(1, 6);
  cv::Mat n(f.size(), f.type());
  cv::RNG cvrng(seed ^ 0x5bd1e995u);
  cvrng.fill(n, cv::RNG::NORMAL, 0, noise);
  for (int r = 0; r < f.rows; ++r) {
    float* p = f.ptr<float>(r);
    const float* q = n.ptr<float>(r);
    for (int c = 0; c < f.cols; ++c) {
      const double light = 1 + gx * (2.0 * c / f.cols - 1) + gy * (2.0 * r / f.rows - 1);
      for (int k = 0; k < f.channels(); ++k) {
        const int i = c * f.channels() + k;
        p[i] = static_cast<float>((p[i] * gain + offset) * light + q[i]);
      }
    }
  }
  cv::Mat out;
  f.convertTo(out, CV_8U);  // saturating
  const int quality = static_cast<int>(rng.Uniform(35, 90));
  cv::imencode(".jpg", out, *jpeg, {cv::IMWRITE_JPEG_QUALITY, quality});
  return out;
}

int Main(int argc, char** argv) {
  CLI::App app{"make a development set of small degraded crops (issue 11)"};
  std::string catalog, out_dir;
  std::vector<std::string> query_manifests;
  int views_per_label = 5, queries_per_label = 3, min_side = 80, max_side = 200;
  uint64_t seed = 1;
  app.add_option("--catalog", catalog, "catalog manifest whose photos are split")->required();
  app.add_option("--queries", query_manifests, "manifests whose every photo becomes a query");
  app.add_option("--out", out_dir, "output folder (created)")->required();
  app.add_option("--views-per-label", views_per_label)->check(CLI::Range(1, 1000));
  app.add_option("--queries-per-label", queries_per_label)->check(CLI::Range(0, 1000));
  app.add_option("--min-side", min_side, "shortest longer side, px")->check(CLI::Range(16, 4096));
  app.add_option("--max-side", max_side, "longest longer side, px")->check(CLI::Range(16, 4096));
  app.add_option("--seed", seed);
  if (const std::optional<int> exit_code = ParseFlags(app, argc, argv)) return *exit_code;
  if (min_side > max_side) {
    std::fprintf(stderr, "make_small_crops: --min-side %d is above --max-side %d\n", min_side,
                 max_side);
    return kExitBadFlags;
  }

  std::optional<std::vector<Entry>> cat = ReadManifest(catalog);
  if (!cat) return kExitBadInput;
  std::map<std::string, std::vector<Entry>> by_label;
  for (const Entry& e : *cat) {
    if (std::filesystem::path(e.source).filename().string().find("Iconic") != std::string::npos) {
      continue;
    }
    by_label[e.label].push_back(e);
  }
  std::vector<Entry> new_catalog, queries;
  for (auto& [label, v] : by_label) {
    std::sort(v.begin(), v.end(),
              [](const Entry& a, const Entry& b) { return Hash(a.source, 0) < Hash(b.source, 0); });
    const size_t n_views = static_cast<size_t>(views_per_label);
    const size_t n_queries = static_cast<size_t>(queries_per_label);
    for (size_t i = 0; i < v.size(); ++i) {
      if (i < n_views) {
        new_catalog.push_back(v[i]);
      } else if (i < n_views + n_queries) {
        queries.push_back(v[i]);
      }
    }
  }
  for (const std::string& m : query_manifests) {
    std::optional<std::vector<Entry>> q = ReadManifest(m);
    if (!q) return kExitBadInput;
    queries.insert(queries.end(), q->begin(), q->end());
  }

  std::error_code ec;
  std::filesystem::create_directories(std::filesystem::path(out_dir) / "img", ec);
  if (ec) {
    std::fprintf(stderr, "make_small_crops: cannot create %s/img: %s\n", out_dir.c_str(),
                 ec.message().c_str());
    return kExitBadInput;
  }
  std::ofstream cat_out(out_dir + "/catalog.tsv"), q_out(out_dir + "/queries.tsv"),
      src_out(out_dir + "/sources.tsv");
  cat_out << "path\tlabel\n";
  q_out << "path\tlabel\n";
  src_out << "path\tsource\tlabel\n";
  int n = 0;
  for (int pass = 0; pass < 2; ++pass) {
    for (const Entry& e : pass == 0 ? new_catalog : queries) {
      const cv::Mat image = cv::imread(e.path, cv::IMREAD_COLOR);
      if (image.empty()) {
        std::fprintf(stderr, "make_small_crops: cannot decode %s\n", e.path.c_str());
        return kExitBadInput;
      }
      std::vector<uint8_t> jpeg;
      Degrade(image, Hash(e.source, seed), min_side, max_side, &jpeg);
      char name[32];
      std::snprintf(name, sizeof(name), "img/%05d.jpg", n++);
      std::ofstream f(out_dir + "/" + name, std::ios::binary);
      f.write(reinterpret_cast<const char*>(jpeg.data()),
              static_cast<std::streamsize>(jpeg.size()));
      if (!f) {
        std::fprintf(stderr, "make_small_crops: cannot write %s/%s\n", out_dir.c_str(), name);
        return kExitBadInput;
      }
      (pass == 0 ? cat_out : q_out) << name << '\t' << e.label << '\n';
      src_out << name << '\t' << e.source << '\t' << e.label << '\n';
    }
  }
  cat_out.flush();
  q_out.flush();
  src_out.flush();
  if (!cat_out || !q_out || !src_out) {
    std::fprintf(stderr, "make_small_crops: cannot write the manifests in %s\n", out_dir.c_str());
    return kExitBadInput;
  }
  std::printf("make_small_crops: %zu catalog views, %zu queries of %zu labels in %s\n",
              new_catalog.size(), queries.size(), by_label.size(), out_dir.c_str());
  return 0;
}

}  // namespace
}  // namespace odu::bench

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("make_small_crops", [&] { return odu::bench::Main(argc, argv); });
}
