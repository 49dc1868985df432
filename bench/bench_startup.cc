// Start-up of a large library (docs/BENCHMARKS.md, "Service"): N synthetic views written
// through the Store API into a fresh SQLite database, then Library::Open (the server's
// start-up: the active model's tree, every view's words, the inverted index) timed in a fresh
// child process, with the child's memory (VmRSS before, VmHWM / VmRSS after).
//
// The data: a real K=10, L=6 tree (VocabularyTree::Build on `--train-descriptors` random
// descriptors around `--train-centres` centres, tests/test_support RandomDescriptors), stored as
// the active model (CreateModel + ActivateModel, parameters from ModelParametersJson). Each view
// has `--keypoints` keypoints with descriptors (N x 128 bytes) and one word per keypoint drawn
// from a Zipf(`--zipf`) distribution over the tree's words (rank -> word through a fixed random
// bijection); `--views-per-object` views share a label. Each view is one Store::AddView: one
// fsync'ed transaction, which is the write cost of an AddView call. The stored image is a
// 64x48 JPEG (the start-up never reads images), padded after its end marker to
// `--image-bytes` when that is larger.
//
// Each Open runs in its own process (this binary re-executed with --open-only), so its memory
// is the library's and nothing else's; --scan-only re-executed likewise times
// Store::ForEachWords alone (the SQLite read and blob decode), so that Open - scan is the
// in-memory build. The page cache is left alone (warm after the writes): the figures are a
// restart's, not a cold boot's.
//
// Usage: bench_startup [--views=10000] [--keypoints=1500] [--opens=3] [--dir=/tmp]
//                      [--min-free-gb=20] [--keep-db]
#include <fcntl.h>
#include <sys/statvfs.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <memory>
#include <numeric>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <random>
#include <sstream>
#include <string>
#include <system_error>
#include <vector>

#include "bench_flags.h"
#include "bench_stats.h"
#include "odu/core/vocabulary_tree.h"
#include "odu/library/library.h"
#include "odu/storage/sha256.h"
#include "odu/storage/sqlite_store.h"
#include "test_support.h"

namespace {

using odu::bench::Median;
using odu::bench::Percentile;

double NowS() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// Fatal, from any thread: flushed, then _Exit (std::exit is not safe while other threads run).
[[noreturn]] void Die(const std::string& what) {
  std::fprintf(stderr, "bench_startup: %s\n", what.c_str());
  std::fflush(nullptr);
  std::_Exit(1);
}

// kB values of /proc/self/status.
std::map<std::string, long> ProcStatus() {
  std::map<std::string, long> out;
  std::ifstream in("/proc/self/status");
  std::string line;
  while (std::getline(in, line)) {
    const size_t colon = line.find(':');
    if (colon == std::string::npos || line.find(" kB") == std::string::npos) continue;
    out[line.substr(0, colon)] = std::atol(line.c_str() + colon + 1);
  }
  return out;
}

double FreeGb(const std::string& dir) {
  struct statvfs s;
  if (statvfs(dir.c_str(), &s) != 0) Die("statvfs " + dir);
  return static_cast<double>(s.f_bavail) * static_cast<double>(s.f_frsize) / 1e9;
}

uint64_t FileBytes(const std::string& path) {
  std::error_code ec;
  const uint64_t n = std::filesystem::file_size(path, ec);
  return ec ? 0 : n;
}

struct SplitMix64 {
  uint64_t state;
  uint64_t Next() {
    uint64_t z = (state += 0x9e3779b97f4a7c15ULL);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
  }
  double Uniform() { return static_cast<double>(Next() >> 11) * 0x1.0p-53; }
};

// Zipf(s) over `n` ranks, mapped to words by a fixed random bijection; Vose's alias method.
class ZipfWords {
 public:
  ZipfWords(uint32_t n, double s, uint64_t seed) : prob_(n), alias_(n), word_(n) {
    std::vector<double> p(n);
    double sum = 0;
    for (uint32_t r = 0; r < n; ++r) sum += p[r] = std::pow(r + 1.0, -s);
    top_ = p[0] / sum;
    std::vector<uint32_t> small, large;
    for (uint32_t r = 0; r < n; ++r) {
      p[r] = p[r] / sum * n;
      (p[r] < 1.0 ? small : large).push_back(r);
    }
    while (!small.empty() && !large.empty()) {
      const uint32_t l = small.back(), g = large.back();
      small.pop_back();
      prob_[l] = p[l];
      alias_[l] = g;
      p[g] = (p[g] + p[l]) - 1.0;
      if (p[g] < 1.0) {
        large.pop_back();
        small.push_back(g);
      }
    }
    for (uint32_t r : large) prob_[r] = 1.0;
    for (uint32_t r : small) prob_[r] = 1.0;
    std::iota(word_.begin(), word_.end(), 0u);
    std::shuffle(word_.begin(), word_.end(), std::mt19937_64(seed));
  }
  uint32_t Draw(SplitMix64& rng) const {
    const uint32_t r = static_cast<uint32_t>(rng.Next() % prob_.size());
    return word_[rng.Uniform() < prob_[r] ? r : alias_[r]];
  }
  double top_probability() const { return top_; }

 private:
  std::vector<double> prob_;
  std::vector<uint32_t> alias_;
  std::vector<uint32_t> word_;
  double top_ = 0;
};

odu::core::Features RandomFeatures(int n, uint64_t seed) {
  SplitMix64 rng{seed};
  odu::core::Features f;
  f.image_width = 640;
  f.image_height = 480;
  f.keypoints.resize(static_cast<size_t>(n));
  for (odu::core::Keypoint& k : f.keypoints) {
    k.x = static_cast<float>(rng.Uniform() * 640);
    k.y = static_cast<float>(rng.Uniform() * 480);
    k.scale = static_cast<float>(2 + rng.Uniform() * 38);
    k.angle = static_cast<float>(rng.Uniform() * 360);
    k.response = static_cast<float>(0.01 + rng.Uniform() * 0.09);
  }
  f.descriptors.create(n, odu::core::kDescriptorSize, CV_8UC1);
  for (int r = 0; r < n; ++r) {
    uint8_t* row = f.descriptors.ptr<uint8_t>(r);
    for (int j = 0; j < odu::core::kDescriptorSize; j += 8) {
      const uint64_t v = rng.Next() & 0x7f7f7f7f7f7f7f7fULL;  // SIFT bytes rarely exceed 127
      std::memcpy(row + j, &v, 8);
    }
  }
  return f;
}

enum class Mode { kOpen, kScan, kBulk };

// Each mode is one measurement in this fresh process and prints one RESULT line.
//   kOpen: Library::Open, the server's start-up.
//   kScan: what Library::Open does short of the in-memory model: opens the store, reads and
//          deserializes the active model's tree, and decodes every view's words.
//   kBulk: the same model as kOpen built with core::Model directly, with the index's automatic
//          IDF refresh off during the load and one RefreshIdf at its end (as LoadSnapshot ends
//          anyway): what Open would cost without a full index rebuild every 10 % of growth.
// `prefetch_threads` < 0: the store's default. `evict`: the database's pages are dropped from
// the page cache first (posix_fadvise DONTNEED on the file, its WAL and shared memory), for a
// cold start-up; a virtual machine's host may still cache them.
int RunChild(const std::string& db, Mode mode, int prefetch_threads, bool evict) {
  const bool scan_only = mode == Mode::kScan;
  if (evict) {
    for (const std::string& f : {db, db + "-wal", db + "-shm"}) {
      const int fd = open(f.c_str(), O_RDONLY);
      if (fd < 0) continue;
      if (const int rc = posix_fadvise(fd, 0, 0, POSIX_FADV_DONTNEED); rc != 0) {
        Die("posix_fadvise(DONTNEED) " + f + ": " + std::generic_category().message(rc));
      }
      close(fd);
    }
  }
  odu::storage::SqliteOptions store_options;
  if (prefetch_threads >= 0) store_options.prefetch_threads = prefetch_threads;
  const std::map<std::string, long> before = ProcStatus();
  const double t0 = NowS();
  absl::StatusOr<std::unique_ptr<odu::storage::Store>> store =
      odu::storage::OpenSqliteStore(db, store_options);
  if (!store.ok()) Die(std::string(store.status().message()));
  const double t_store = NowS();
  uint64_t views = 0, index_bytes = 0;
  double tree_s = 0, words_s = 0, load_s = 0;
  std::unique_ptr<odu::library::Library> lib;
  if (scan_only) {
    absl::StatusOr<std::optional<odu::storage::ModelRecord>> m = (*store)->LoadActiveModel();
    if (!m.ok() || !m->has_value()) Die("no active model");
    load_s = NowS() - t_store;
    absl::StatusOr<std::unique_ptr<odu::core::VocabularyTree>> tree =
        odu::core::VocabularyTree::Deserialize((*m)->tree);
    if (!tree.ok()) Die(std::string(tree.status().message()));
    const double t1 = NowS();
    tree_s = t1 - t0;  // the store, the model record and the tree
    absl::Status s = (*store)->ForEachWords(
        (*m)->id, [&](const odu::storage::ViewRecord&, std::vector<uint32_t>&&) {
          ++views;
          return absl::OkStatus();
        });
    if (!s.ok()) Die(std::string(s.message()));
    words_s = NowS() - t1;
  } else if (mode == Mode::kBulk) {
    absl::StatusOr<std::optional<odu::storage::ModelRecord>> m = (*store)->LoadActiveModel();
    if (!m.ok() || !m->has_value()) Die("no active model");
    absl::StatusOr<odu::core::ModelOptions> mo =
        odu::library::ParseModelParameters((*m)->parameters_json);
    if (!mo.ok()) Die(std::string(mo.status().message()));
    mo->index.idf_refresh_fraction = std::numeric_limits<double>::infinity();
    absl::StatusOr<std::unique_ptr<odu::core::VocabularyTree>> tree =
        odu::core::VocabularyTree::Deserialize((*m)->tree);
    if (!tree.ok()) Die(std::string(tree.status().message()));
    absl::StatusOr<std::unique_ptr<odu::core::Model>> model = odu::core::Model::Create(
        std::shared_ptr<const odu::core::VocabularyTree>(*std::move(tree)), *mo);
    if (!model.ok()) Die(std::string(model.status().message()));
    (*model)->SetFeatureLoader(
        [](uint64_t) -> absl::StatusOr<std::shared_ptr<const odu::core::ExternalViewData>> {
          return absl::UnimplementedError("no features in this benchmark");
        });
    absl::Status s = (*store)->ForEachWords(
        (*m)->id, [&](const odu::storage::ViewRecord& v, std::vector<uint32_t>&& w) {
          ++views;
          return (*model)->AddExternalView(v.label, std::move(w), v.id).status();
        });
    if (!s.ok()) Die(std::string(s.message()));
    (*model)->RefreshIdf();
    index_bytes = (*model)->MemoryBytes();
  } else {
    absl::StatusOr<std::unique_ptr<odu::library::Library>> opened = odu::library::Library::Open(
        *std::move(store), odu::library::LibraryOptions{},
        [](const std::string& m) { std::fprintf(stderr, "  [open] %s\n", m.c_str()); });
    if (!opened.ok()) Die(std::string(opened.status().message()));
    lib = *std::move(opened);
  }
  const double seconds = NowS() - t0;
  const std::map<std::string, long> after = ProcStatus();
  if (lib) {
    const odu::library::LibraryStats st = lib->Stats();
    views = st.views;
    index_bytes = st.memory_bytes;
  }
  std::printf(
      "RESULT seconds=%.4f store_seconds=%.4f load_seconds=%.4f tree_seconds=%.4f "
      "words_seconds=%.4f views=%llu "
      "index_bytes=%llu rss_before_kb=%ld rss_after_kb=%ld hwm_kb=%ld\n",
      seconds, t_store - t0, load_s, tree_s, words_s, static_cast<unsigned long long>(views),
      static_cast<unsigned long long>(index_bytes), before.at("VmRSS"), after.at("VmRSS"),
      after.at("VmHWM"));
  std::fflush(stdout);
  return 0;
}

struct ChildResult {
  double seconds = 0, store_seconds = 0, load_seconds = 0, tree_seconds = 0, words_seconds = 0;
  double index_mb = 0, rss_before_mb = 0, rss_growth_mb = 0, hwm_growth_mb = 0, hwm_mb = 0;
  uint64_t views = 0;
};

ChildResult Spawn(const std::string& exe, const std::string& mode, const std::string& db) {
  const std::string cmd = "'" + exe + "' " + mode + " '" + db + "'";
  FILE* pipe = popen(cmd.c_str(), "r");
  if (pipe == nullptr) Die("popen " + cmd);
  char buf[1024];
  std::string result;
  while (std::fgets(buf, sizeof buf, pipe) != nullptr) {
    if (std::strncmp(buf, "RESULT ", 7) == 0) result = buf + 7;
  }
  if (pclose(pipe) != 0 || result.empty()) Die("child failed: " + cmd);
  std::map<std::string, double> kv;
  std::istringstream in(result);
  std::string item;
  while (in >> item) {
    const size_t eq = item.find('=');
    kv[item.substr(0, eq)] = std::atof(item.c_str() + eq + 1);
  }
  ChildResult r;
  r.seconds = kv["seconds"];
  r.views = static_cast<uint64_t>(kv["views"]);
  r.store_seconds = kv["store_seconds"];
  r.load_seconds = kv["load_seconds"];
  r.tree_seconds = kv["tree_seconds"];
  r.words_seconds = kv["words_seconds"];
  r.index_mb = kv["index_bytes"] / 1e6;
  r.rss_before_mb = kv["rss_before_kb"] / 1024;
  r.rss_growth_mb = (kv["rss_after_kb"] - kv["rss_before_kb"]) / 1024;
  r.hwm_growth_mb = (kv["hwm_kb"] - kv["rss_before_kb"]) / 1024;
  r.hwm_mb = kv["hwm_kb"] / 1024;
  return r;
}

// The command line, with the internal flags of the child processes.
struct Flags {
  int views = 10000, keypoints = 1500, views_per_object = 5, opens = 3;
  int train_descriptors = 1'000'000, train_centres = 20'000;
  double zipf = 0.8, min_free_gb = 20;
  int64_t image_bytes = 0;
  bool keep_db = false;
  std::string dir = std::filesystem::temp_directory_path().string();
  std::string open_only, scan_only, bulk_only;
  int prefetch_threads = -1;
  bool evict = false;
};

// nullopt: go on; otherwise main's exit code (0 after --help, 2 after CLI11's message).
std::optional<int> ParseArgs(int argc, char** argv, Flags* f) {
  CLI::App app{"bench_startup: Library::Open time and memory for a large synthetic library"};
  const CLI::Validator positive = odu::bench::Positive();
  app.add_option("--views", f->views, "views written")->check(positive)->capture_default_str();
  app.add_option("--keypoints", f->keypoints, "keypoints (descriptor rows, words) per view")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--views-per-object", f->views_per_object, "views per label")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--zipf", f->zipf, "exponent of the word distribution")->capture_default_str();
  app.add_option("--train-descriptors", f->train_descriptors, "descriptors the tree is built on")
      ->capture_default_str();
  app.add_option("--train-centres", f->train_centres, "centres they are drawn around")
      ->capture_default_str();
  app.add_option("--image-bytes", f->image_bytes, "stored image size (0: a 64x48 JPEG as is)")
      ->capture_default_str();
  app.add_option("--opens", f->opens, "Library::Open runs (each in a fresh process)")
      ->check(positive)
      ->capture_default_str();
  app.add_option("--dir", f->dir, "where the database goes")->capture_default_str();
  app.add_option("--min-free-gb", f->min_free_gb,
                 "refuse to start unless this much disk stays free")
      ->capture_default_str();
  app.add_flag("--keep-db", f->keep_db, "keep the database (it is deleted by default)");
  app.add_option("--open-only", f->open_only, "(internal) time Library::Open of this database");
  app.add_option("--scan-only", f->scan_only,
                 "(internal) time Store::ForEachWords of this database");
  app.add_option("--bulk-only", f->bulk_only, "(internal) time a bulk load of this database");
  app.add_option("--prefetch-threads", f->prefetch_threads,
                 "with --open-only / --scan-only: SqliteOptions.prefetch_threads (-1 = default)")
      ->check(CLI::Range(-1, 16))
      ->capture_default_str();
  app.add_flag("--evict", f->evict,
               "with --open-only / --scan-only: drop the database from the page cache first");
  return odu::bench::ParseFlags(app, argc, argv);
}

// Refuses to start unless the database leaves --min-free-gb free in --dir; returns the new
// working directory there.
std::string MakeWorkDir(const Flags& flags) {
  const double per_view =
      flags.keypoints * (5.0 * 4 + 128 + 4) + std::max<int64_t>(flags.image_bytes, 2000) + 300;
  const double estimate_gb = flags.views * per_view / 1e9;
  const double free_gb = FreeGb(flags.dir);
  std::printf(
      "disk: %.1f GB free in %s; the database will take about %.2f GB (%.0f bytes a view)"
      "\n",
      free_gb, flags.dir.c_str(), estimate_gb, per_view);
  if (free_gb - estimate_gb < flags.min_free_gb) {
    Die("that would leave less than " + std::to_string(flags.min_free_gb) +
        " GB free; lower --views or --keypoints");
  }
  std::string tmpl = flags.dir + "/bench_startup.XXXXXX";
  if (mkdtemp(tmpl.data()) == nullptr) Die("cannot create a directory in " + flags.dir);
  return tmpl;
}

// The tree on random descriptors; *build_seconds gets VocabularyTree::Build's time.
std::unique_ptr<odu::core::VocabularyTree> BuildTree(const Flags& flags,
                                                     const odu::core::ModelOptions& options,
                                                     uint64_t feature_hash, double* build_seconds) {
  double t0 = NowS();
  cv::Mat training =
      odu::testing::RandomDescriptors(flags.train_descriptors, flags.train_centres, 42);
  const double t_gen = NowS() - t0;
  t0 = NowS();
  absl::StatusOr<std::unique_ptr<odu::core::VocabularyTree>> tree =
      odu::core::VocabularyTree::Build(training, options.tree, feature_hash);
  if (!tree.ok()) Die(std::string(tree.status().message()));
  *build_seconds = NowS() - t0;
  training.release();
  std::printf(
      "tree: K=%d L=%d on %d random descriptors (%d centres; %.1f s to draw): %u words, "
      "%u nodes, built in %.1f s\n",
      options.tree.branching, options.tree.levels, flags.train_descriptors, flags.train_centres,
      t_gen, (*tree)->NumWords(), (*tree)->NumNodes(), *build_seconds);
  return *std::move(tree);
}

// Stores `tree` as the store's active model; returns its id.
int64_t StoreActiveModel(odu::storage::Store& store, const odu::core::VocabularyTree& tree,
                         const odu::core::ModelOptions& options, uint64_t feature_hash,
                         const Flags& flags, double build_seconds) {
  odu::library::ModelInfo info;
  info.branching = options.tree.branching;
  info.levels = options.tree.levels;
  info.seed = options.tree.seed;
  info.words = tree.NumWords();
  info.views = static_cast<uint64_t>(flags.views);
  info.objects =
      static_cast<uint64_t>((flags.views + flags.views_per_object - 1) / flags.views_per_object);
  info.training_descriptors = static_cast<uint64_t>(flags.train_descriptors);
  info.build_seconds = build_seconds;
  odu::storage::ModelRecord record;
  record.tree = tree.Serialize();
  record.sha256 = odu::storage::Sha256Hex(record.tree);
  record.parameters_json = odu::library::ModelParametersJson(options, info);
  record.feature_hash = feature_hash;
  record.created_at_ms = 1;
  absl::StatusOr<int64_t> model_id = store.CreateModel(record);
  if (!model_id.ok()) Die(std::string(model_id.status().message()));
  if (absl::Status s = store.ActivateModel(*model_id, {}); !s.ok()) {
    Die(std::string(s.message()));
  }
  std::printf("model %lld active: tree blob %.1f MB\n", static_cast<long long>(*model_id),
              record.tree.size() / 1e6);
  return *model_id;
}

// The stored image: a 64x48 JPEG, padded after its end marker to `image_bytes` when larger.
std::string StoredImage(int64_t image_bytes) {
  cv::Mat small = odu::testing::RandomWarp(odu::testing::LoadSample("graf1.png"), 3);
  cv::resize(small, small, cv::Size(64, 48), 0, 0, cv::INTER_AREA);
  std::vector<uint8_t> buf;
  cv::imencode(".jpg", small, buf, {cv::IMWRITE_JPEG_QUALITY, 80});
  std::string image(buf.begin(), buf.end());
  if (image_bytes > static_cast<int64_t>(image.size())) {
    image.resize(static_cast<size_t>(image_bytes), '\0');
  }
  return image;
}

// Writes --views views into `store`, one Store::AddView each, then checkpoints and closes it;
// prints the times.
void WriteViews(std::unique_ptr<odu::storage::Store> store, const std::string& db,
                const Flags& flags, int64_t model_id, uint32_t num_words, uint64_t feature_hash) {
  const ZipfWords zipf_words(num_words, flags.zipf, 7);
  std::vector<odu::core::Features> pool;  // keypoints/descriptors reused round-robin
  pool.reserve(8);
  for (int i = 0; i < 8; ++i) pool.push_back(RandomFeatures(flags.keypoints, 1000 + i));
  const std::string image = StoredImage(flags.image_bytes);
  std::printf(
      "writing %d views: %d keypoints each (%.1f KB of keypoints + descriptors + words), "
      "words Zipf(%.2f) over %u words (top word p = %.4f), %d views per object, image %zu"
      " bytes\n",
      flags.views, flags.keypoints, flags.keypoints * (5.0 * 4 + 128 + 4) / 1e3, flags.zipf,
      num_words, zipf_words.top_probability(), flags.views_per_object, image.size());
  std::vector<double> add_ms;
  add_ms.reserve(static_cast<size_t>(flags.views));
  SplitMix64 rng{2024};
  double insert_s = 0;
  const double t_all = NowS();
  odu::storage::NewView nv;
  nv.source = "synthetic";
  nv.robot_id = "bench";
  nv.image = image;
  nv.feature_hash = feature_hash;
  nv.model_id = model_id;
  nv.words.resize(static_cast<size_t>(flags.keypoints));
  char text[64];
  for (int i = 0; i < flags.views; ++i) {
    std::snprintf(text, sizeof text, "object-%07d", i / flags.views_per_object);
    nv.label = text;
    std::snprintf(text, sizeof text, "synthetic-%08d", i);
    nv.request_id = text;
    nv.features = pool[static_cast<size_t>(i) % pool.size()];  // shares the descriptor buffer
    for (uint32_t& w : nv.words) w = zipf_words.Draw(rng);
    nv.created_at_ms = 1'700'000'000'000 + i;
    const double a = NowS();
    absl::StatusOr<odu::storage::AddViewResult> r = store->AddView(nv);
    const double b = NowS();
    if (!r.ok()) Die("AddView " + std::to_string(i) + ": " + std::string(r.status().message()));
    add_ms.push_back((b - a) * 1000);
    insert_s += b - a;
    if ((i + 1) % std::max(1, flags.views / 10) == 0) {
      std::printf("  %8d views, %7.1f s in AddView (%.1f s wall), %.1f GB free\n", i + 1, insert_s,
                  NowS() - t_all, FreeGb(flags.dir));
      std::fflush(stdout);
    }
  }
  const double t0 = NowS();
  if (absl::Status s = store->Checkpoint(); !s.ok()) Die(std::string(s.message()));
  const double t_checkpoint = NowS() - t0;
  store.reset();
  const uint64_t db_bytes = FileBytes(db) + FileBytes(db + "-wal");
  std::printf(
      "insert: %d views in %.1f s of Store::AddView (%.1f views/s, %.1f MB/s); per view "
      "median %.2f ms, p99 %.2f ms, max %.1f ms; checkpoint %.2f s; database %.2f GB\n",
      flags.views, insert_s, flags.views / insert_s, db_bytes / 1e6 / insert_s, Median(add_ms),
      Percentile(add_ms, 0.99), Percentile(add_ms, 1.0), t_checkpoint, db_bytes / 1e9);
}

// --opens rounds of Library::Open, the bulk load and the scan of `db`, each in a fresh child
// process, in that order; prints a row per round and the medians.
void MeasureStartup(const Flags& flags, const std::string& db) {
  const std::string exe = std::filesystem::read_symlink("/proc/self/exe").string();
  std::vector<double> open_s, bulk_s, ratio, scan_s, store_s, load_s, tree_s, words_s, rss, hwm,
      bulk_hwm;
  std::printf(
      "\nrun | Library::Open s | bulk load s | Open / bulk | scan s = open store + model record + "
      "tree + words | index MB: Open, bulk | RSS before MB | Open: RSS growth, VmHWM - RSS "
      "before MB | bulk: VmHWM - RSS before MB\n");
  for (int i = 0; i < flags.opens; ++i) {
    const ChildResult o = Spawn(exe, "--open-only", db);
    const ChildResult k = Spawn(exe, "--bulk-only", db);
    const ChildResult s = Spawn(exe, "--scan-only", db);
    for (const ChildResult* c : {&o, &k, &s}) {
      if (c->views != static_cast<uint64_t>(flags.views)) {
        Die("a child loaded " + std::to_string(c->views) + " views, expected " +
            std::to_string(flags.views));
      }
    }
    open_s.push_back(o.seconds);
    bulk_s.push_back(k.seconds);
    ratio.push_back(o.seconds / k.seconds);
    scan_s.push_back(s.seconds);
    store_s.push_back(s.store_seconds);
    load_s.push_back(s.load_seconds);
    tree_s.push_back(s.tree_seconds - s.load_seconds - s.store_seconds);
    words_s.push_back(s.words_seconds);
    rss.push_back(o.rss_growth_mb);
    hwm.push_back(o.hwm_growth_mb);
    bulk_hwm.push_back(k.hwm_growth_mb);
    std::printf(
        "%3d | %15.3f | %11.3f | %11.2f | %6.3f = %6.3f + %6.3f + %6.3f + %6.3f | "
        "%7.1f, %7.1f | %13.1f | %8.1f, %8.1f | %8.1f\n",
        i + 1, o.seconds, k.seconds, ratio.back(), s.seconds, store_s.back(), load_s.back(),
        tree_s.back(), words_s.back(), o.index_mb, k.index_mb, o.rss_before_mb, o.rss_growth_mb,
        o.hwm_growth_mb, k.hwm_growth_mb);
  }
  std::printf(
      "median: Library::Open %.3f s; bulk load %.3f s (Open / bulk %.2fx); the scan %.3f s "
      "(open store %.3f, model record %.3f, tree %.3f, words %.3f), so Open spends %.3f s "
      "building the model in memory; Open's RSS growth %.1f MB, peak growth %.1f MB = %.1f KB a "
      "view (bulk load peak growth %.1f MB)\n",
      Median(open_s), Median(bulk_s), Median(ratio), Median(scan_s), Median(store_s),
      Median(load_s), Median(tree_s), Median(words_s), Median(open_s) - Median(scan_s), Median(rss),
      Median(hwm), Median(hwm) * 1024 / flags.views, Median(bulk_hwm));
  std::printf("=> %d views x %d keypoints start in %.2f s (target for 100 k views: <= 10 s)\n",
              flags.views, flags.keypoints, Median(open_s));
}

}  // namespace

int Main(int argc, char** argv) {
  Flags flags;
  if (const std::optional<int> exit_code = ParseArgs(argc, argv, &flags)) return *exit_code;
  if (!flags.open_only.empty()) {
    return RunChild(flags.open_only, Mode::kOpen, flags.prefetch_threads, flags.evict);
  }
  if (!flags.scan_only.empty()) {
    return RunChild(flags.scan_only, Mode::kScan, flags.prefetch_threads, flags.evict);
  }
  if (!flags.bulk_only.empty()) {
    return RunChild(flags.bulk_only, Mode::kBulk, flags.prefetch_threads, flags.evict);
  }

  const std::string work = MakeWorkDir(flags);
  const std::string db = work + "/library.db";

  // The tree, stored as the active model.
  odu::core::ModelOptions options;  // shipped defaults: K=10, L=6, 1500 keypoints
  options.tree.num_threads = 2;
  const uint64_t feature_hash = options.features.Hash();
  double build_seconds = 0;
  const std::unique_ptr<odu::core::VocabularyTree> tree =
      BuildTree(flags, options, feature_hash, &build_seconds);
  absl::StatusOr<std::unique_ptr<odu::storage::Store>> store = odu::storage::OpenSqliteStore(db);
  if (!store.ok()) Die(std::string(store.status().message()));
  const int64_t model_id =
      StoreActiveModel(**store, *tree, options, feature_hash, flags, build_seconds);

  WriteViews(*std::move(store), db, flags, model_id, tree->NumWords(), feature_hash);
  MeasureStartup(flags, db);

  if (!flags.keep_db) {
    std::error_code ec;
    std::filesystem::remove_all(work, ec);
    std::printf("database deleted; %.1f GB free\n", FreeGb(flags.dir));
  } else {
    std::printf("database kept: %s\n", db.c_str());
  }
  return 0;
}

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_startup", [&] { return Main(argc, argv); });
}
