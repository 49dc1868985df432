// The library module over the in-memory FakeStore: AddView, Recognize, retrains with writes and
// cancels in every phase, retirement of old models' words, start-up repair. No server process,
// no files; images are opencv-doc samples and perspective warps of them.
#include "odu/library/library.h"

#include <gtest/gtest.h>
#include <sqlite3.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <filesystem>
#include <future>
#include <mutex>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <thread>
#include <vector>

#include "odu/storage/fake_store.h"
#include "odu/storage/sha256.h"
#include "odu/storage/sqlite_store.h"
#include "test_support.h"

namespace odu::library {
namespace {

using std::chrono::milliseconds;
using std::chrono::steady_clock;

// Holds a thread at a point until released; reports when one got there.
class Gate {
 public:
  void Arrive() {
    std::unique_lock<std::mutex> l(mu_);
    arrived_ = true;
    cv_.notify_all();
    cv_.wait(l, [this] { return open_; });
  }
  bool AwaitArrival() {
    std::unique_lock<std::mutex> l(mu_);
    return cv_.wait_for(l, std::chrono::seconds(60), [this] { return arrived_; });
  }
  void Open() {
    std::lock_guard<std::mutex> l(mu_);
    open_ = true;
    cv_.notify_all();
  }

 private:
  std::mutex mu_;
  std::condition_variable cv_;
  bool arrived_ = false;
  bool open_ = false;
};

// Holds `job` at the first status of `phase` reported by the retrain's own thread (Subscribe
// also calls the listener at once, on the caller's thread, which must not block).
void HoldAt(RetrainJob& job, const std::string& phase, Gate& gate) {
  const std::thread::id caller = std::this_thread::get_id();
  auto held = std::make_shared<std::atomic<bool>>(false);
  job.Subscribe([&gate, phase, caller, held](const RetrainStatus& s) {
    if (s.phase == phase && std::this_thread::get_id() != caller && !held->exchange(true)) {
      gate.Arrive();
    }
  });
}

LibraryOptions TestOptions() {
  LibraryOptions o;
  // Smaller than SmallModelOptions: these tests run several retrains each, and under the asan
  // preset every large image buffer is a fresh mmap (SIFT's doubled base image dominated).
  o.model = testing::SmallModelOptions();
  o.model.features.max_image_side = 400;
  o.model.features.max_keypoints = 400;
  o.calibration_queries = 12;
  o.load_threads = 2;
  o.retrain_threads = 2;
  return o;
}

std::string Png(const cv::Mat& image) {
  std::vector<uint8_t> buf;
  EXPECT_TRUE(cv::imencode(".png", image, buf));
  return std::string(buf.begin(), buf.end());
}

std::string Stem(const std::string& name) { return name.substr(0, name.find('.')); }

// Waits for a job to finish (at most 120 s) and returns its last status.
RetrainStatus Wait(RetrainJob& job) {
  std::promise<RetrainStatus> done;
  std::atomic<bool> set{false};
  const uint64_t h = job.Subscribe([&](const RetrainStatus& s) {
    if (s.finished && !set.exchange(true)) done.set_value(s);
  });
  std::future<RetrainStatus> f = done.get_future();
  const bool ready = f.wait_for(std::chrono::seconds(120)) == std::future_status::ready;
  job.Unsubscribe(h);
  EXPECT_TRUE(ready) << "the retrain did not finish";
  return ready ? f.get() : RetrainStatus{};
}

// A retrain that does work in every phase: only a change of feature options gives the
// features phase any.
RetrainParams ParamsReaching(const std::string& phase) {
  RetrainParams params;
  if (phase == kPhaseFeatures) {
    params.change = [](core::ModelOptions& o) {
      o.features.max_keypoints = 500;
      return absl::OkStatus();
    };
  }
  return params;
}

// gtest names for the phases ("tree-sample" -> "tree_sample").
std::string PhaseName(const ::testing::TestParamInfo<const char*>& info) {
  std::string n = info.param;
  for (char& c : n) c = c == '-' ? '_' : c;
  return n;
}

class LibraryTest : public ::testing::Test {
 protected:
  void SetUp() override { Open(TestOptions()); }

  void Open(const LibraryOptions& options) {
    library_.reset();
    auto store = std::make_unique<storage::FakeStore>(state_);
    fake_ = store.get();
    absl::StatusOr<std::unique_ptr<Library>> lib = Library::Open(std::move(store), options);
    ASSERT_TRUE(lib.ok()) << lib.status();
    library_ = *std::move(lib);
  }

  AddViewResult Add(const std::string& label, const cv::Mat& image, const std::string& request) {
    AddViewParams p;
    p.label = label;
    p.request_id = request;
    p.image_bytes = Png(image);
    p.image = image;
    absl::StatusOr<AddViewResult> r = library_->AddView(p);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? *r : AddViewResult{};
  }

  // The first `n` samples of the catalog, one view each; their view ids.
  std::vector<uint64_t> AddCatalog(size_t n) {
    std::vector<uint64_t> ids;
    for (size_t i = 0; i < n; ++i) {
      const std::string& name = testing::SampleCatalog()[i];
      ids.push_back(Add(Stem(name), testing::LoadSample(name), "req-" + name).view_id);
    }
    return ids;
  }

  RetrainStatus RetrainAndWait(const RetrainParams& params = {}) {
    absl::StatusOr<std::shared_ptr<RetrainJob>> job = library_->StartRetrain(params);
    EXPECT_TRUE(job.ok()) << job.status();
    if (!job.ok()) return {};
    return Wait(**job);
  }

  // The best accepted label for a warp of `image`, or "" for unknown.
  std::string Recognize(const cv::Mat& image, uint64_t seed = 3) {
    absl::StatusOr<RecognizeResult> r =
        library_->Recognize(testing::RandomWarp(image, seed), RecognizeParams{}, nullptr);
    EXPECT_TRUE(r.ok()) << r.status();
    if (!r.ok() || r->recognition.objects.empty() || !r->recognition.objects[0].accepted) {
      return "";
    }
    return r->recognition.objects[0].label;
  }

  std::shared_ptr<storage::FakeStore::State> state_ =
      storage::FakeStore().state();  // shared by every FakeStore this test opens
  storage::FakeStore* fake_ = nullptr;
  std::unique_ptr<Library> library_;
};

TEST_F(LibraryTest, RecognizeBeforeTheFirstRetrainAsksForOne) {
  AddCatalog(2);
  absl::StatusOr<RecognizeResult> r =
      library_->Recognize(testing::LoadSample("graf1.png"), {}, nullptr);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(r.status().message().find("2 views"), absl::string_view::npos) << r.status();
}

TEST_F(LibraryTest, AddViewIsVisibleToTheNextRecognize) {
  AddCatalog(6);
  const RetrainStatus trained = RetrainAndWait();
  ASSERT_TRUE(trained.status.ok()) << trained.status;
  EXPECT_EQ(trained.phase, kPhaseDone);
  const cv::Mat fruits = testing::LoadSample("fruits.jpg");
  EXPECT_NE(Recognize(fruits), "fruits");
  const AddViewResult added = Add("fruits", fruits, "req-fruits");
  EXPECT_FALSE(added.duplicate);
  EXPECT_EQ(added.model_version, trained.model.version);
  EXPECT_EQ(Recognize(fruits), "fruits");  // no retrain in between
  EXPECT_EQ(library_->model_version(), trained.model.version);
  // The same request again: nothing added.
  EXPECT_TRUE(Add("fruits", fruits, "req-fruits").duplicate);
  EXPECT_EQ(library_->Stats().views, 7u);
}

TEST_F(LibraryTest, ARequestIdIsBoundToTheLabelAndImageItAdded) {
  const cv::Mat fruits = testing::LoadSample("fruits.jpg");
  const AddViewResult first = Add("fruits", fruits, "req-1");
  auto again = [&](const std::string& label, const cv::Mat& image) {
    AddViewParams p;
    p.label = label;
    p.request_id = "req-1";
    p.image_bytes = Png(image);
    p.image = image;
    return library_->AddView(p);
  };
  absl::StatusOr<AddViewResult> same = again("fruits", fruits);
  ASSERT_TRUE(same.ok()) << same.status();
  EXPECT_TRUE(same->duplicate);
  EXPECT_EQ(same->view_id, first.view_id);
  absl::StatusOr<AddViewResult> other_label = again("lemons", fruits);
  EXPECT_EQ(other_label.status().code(), absl::StatusCode::kAlreadyExists);
  EXPECT_NE(other_label.status().message().find(absl::StrCat("view ", first.view_id)),
            absl::string_view::npos)
      << other_label.status();
  EXPECT_NE(other_label.status().message().find("another label"), absl::string_view::npos);
  absl::StatusOr<AddViewResult> other_image = again("fruits", testing::LoadSample("box.png"));
  EXPECT_EQ(other_image.status().code(), absl::StatusCode::kAlreadyExists);
  EXPECT_NE(other_image.status().message().find("another image"), absl::string_view::npos);
  EXPECT_EQ(library_->Stats().views, 1u) << "nothing was added";
}

TEST(RetrainBoundsTest, RefusesOptionsThatWouldBeAMemoryOrCpuBomb) {
  EXPECT_TRUE(CheckRetrainBounds(core::ModelOptions{}).ok()) << "the defaults are within";
  auto refused = [](const std::function<void(core::ModelOptions&)>& change) {
    core::ModelOptions o;
    change(o);
    const absl::Status s = CheckRetrainBounds(o);
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    return std::string(s.message());
  };
  EXPECT_NE(
      refused([](auto& o) { o.features.min_image_side = 4096; }).find("min_image_side is 4096"),
      std::string::npos);
  EXPECT_NE(refused([](auto& o) { o.features.max_image_side = 0; }).find("never downscaling"),
            std::string::npos);
  EXPECT_NE(refused([](auto& o) { o.features.max_image_side = 4096; }).find("at most 2048"),
            std::string::npos);
  EXPECT_NE(refused([](auto& o) { o.features.max_keypoints = 0; }).find("every keypoint"),
            std::string::npos);
  EXPECT_NE(refused([](auto& o) { o.features.max_keypoints = 50000; }).find("max_keypoints"),
            std::string::npos);
  EXPECT_NE(refused([](auto& o) {
              o.tree.branching = 256;
              o.tree.levels = 10;
            }).find("256^10"),
            std::string::npos);
  EXPECT_NE(refused([](auto& o) { o.tree.max_iterations = 1000; }).find("max_iterations"),
            std::string::npos);
  EXPECT_NE(refused([](auto& o) {
              o.max_training_descriptors = 1 << 30;
            }).find("max_training_descriptors"),
            std::string::npos);
  core::ModelOptions edge;
  edge.tree.branching = 128;
  edge.tree.levels = 3;  // 2^21 words exactly
  edge.features.max_image_side = RetrainBounds::kMaxImageSide;
  edge.features.min_image_side = RetrainBounds::kMaxMinImageSide;
  EXPECT_TRUE(CheckRetrainBounds(edge).ok());
}

TEST_F(LibraryTest, ARetrainBeyondTheBoundsIsRefusedBeforeItStarts) {
  AddCatalog(1);
  RetrainParams p;
  p.change = [](core::ModelOptions& o) {
    o.features.min_image_side = 4096;
    return absl::OkStatus();
  };
  absl::StatusOr<std::shared_ptr<RetrainJob>> job = library_->StartRetrain(p);
  EXPECT_EQ(job.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_FALSE(library_->Stats().retrain.has_value());
}

// A retrain held in its index phase while a view is added and another deleted: the new model
// has the added one and not the deleted one.
TEST_F(LibraryTest, ViewsAddedAndDeletedDuringARetrainAreCaughtUpAtTheSwap) {
  const std::vector<uint64_t> ids = AddCatalog(6);
  ASSERT_TRUE(RetrainAndWait().status.ok());
  absl::StatusOr<std::shared_ptr<RetrainJob>> job = library_->StartRetrain({});
  ASSERT_TRUE(job.ok()) << job.status();
  Gate gate;
  HoldAt(**job, kPhaseIndex, gate);
  ASSERT_TRUE(gate.AwaitArrival());
  const cv::Mat fruits = testing::LoadSample("fruits.jpg");
  Add("fruits", fruits, "req-fruits");
  absl::StatusOr<bool> deleted = library_->DeleteView(ids[1]);  // box.png, its object's only view
  ASSERT_TRUE(deleted.ok()) << deleted.status();
  EXPECT_TRUE(*deleted);
  gate.Open();
  const RetrainStatus done = Wait(**job);
  ASSERT_TRUE(done.status.ok()) << done.status;
  EXPECT_EQ(done.model.views, 6u);  // 6 - 1 + 1
  EXPECT_EQ(done.model.objects, 6u);
  EXPECT_EQ(Recognize(fruits), "fruits");
  EXPECT_NE(Recognize(testing::LoadSample("box.png")), "box");
  EXPECT_EQ(Recognize(testing::LoadSample("graf1.png")), "graf1");
}

// A delete in each phase of a retrain, the phase held while it happens: the retrain succeeds and
// the deleted view is in neither the store nor the new model.
class DeleteDuringPhase : public LibraryTest, public ::testing::WithParamInterface<const char*> {};

TEST_P(DeleteDuringPhase, LeavesTheViewOutAndSucceeds) {
  const std::string phase = GetParam();
  const std::vector<uint64_t> ids = AddCatalog(6);
  ASSERT_TRUE(RetrainAndWait().status.ok());
  const int64_t before = library_->model_version();
  const RetrainParams params = ParamsReaching(phase);
  absl::StatusOr<std::shared_ptr<RetrainJob>> job = library_->StartRetrain(params);
  ASSERT_TRUE(job.ok()) << job.status();
  Gate gate;
  HoldAt(**job, phase, gate);
  ASSERT_TRUE(gate.AwaitArrival()) << "the retrain never reached " << phase;
  // The last view in id order: not yet reached by the phases that walk the views.
  absl::StatusOr<bool> deleted = library_->DeleteView(ids.back());
  ASSERT_TRUE(deleted.ok()) << deleted.status();
  gate.Open();
  const RetrainStatus done = Wait(**job);
  ASSERT_TRUE(done.status.ok()) << phase << ": " << done.status;
  EXPECT_GT(done.model.version, before);
  EXPECT_EQ(done.model.views, 5u);
  EXPECT_EQ(library_->model_version(), done.model.version);
  EXPECT_NE(Recognize(testing::LoadSample(testing::SampleCatalog()[5])),
            Stem(testing::SampleCatalog()[5]));
  EXPECT_EQ(Recognize(testing::LoadSample("graf1.png")), "graf1");
}

INSTANTIATE_TEST_SUITE_P(EveryPhase, DeleteDuringPhase,
                         ::testing::Values(kPhaseFeatures, kPhaseTreeSample, kPhaseTree,
                                           kPhaseIndex, kPhaseCalibration, kPhaseSwap),
                         PhaseName);

// Cancel in each phase before the swap: CANCELLED, the old model serves on, the cancelled
// model's words are deleted. Once the swap has begun it completes.
class CancelDuringPhase : public LibraryTest, public ::testing::WithParamInterface<const char*> {};

TEST_P(CancelDuringPhase, EndsCancelledAndKeepsTheModel) {
  const std::string phase = GetParam();
  AddCatalog(6);
  ASSERT_TRUE(RetrainAndWait().status.ok());
  const int64_t before = library_->model_version();
  const RetrainParams params = ParamsReaching(phase);
  absl::StatusOr<std::shared_ptr<RetrainJob>> job = library_->StartRetrain(params);
  ASSERT_TRUE(job.ok()) << job.status();
  std::shared_ptr<RetrainJob> j = *job;
  std::atomic<bool> cancelled{false};
  j->Subscribe([&](const RetrainStatus& s) {
    if (s.phase == phase && !cancelled.exchange(true)) {
      EXPECT_TRUE(library_->CancelRetrain());
    }
  });
  const RetrainStatus done = Wait(*j);
  ASSERT_TRUE(cancelled.load()) << "the retrain never reached " << phase;
  if (phase == kPhaseSwap) {
    EXPECT_TRUE(done.status.ok()) << done.status;
    EXPECT_EQ(done.phase, kPhaseDone);
    EXPECT_GT(library_->model_version(), before);
    return;
  }
  EXPECT_EQ(done.status.code(), absl::StatusCode::kCancelled) << phase << ": " << done.status;
  EXPECT_EQ(done.phase, kPhaseCancelled);
  EXPECT_EQ(library_->model_version(), before);
  EXPECT_FALSE(library_->CancelRetrain());  // nothing runs now
  EXPECT_EQ(Recognize(testing::LoadSample("graf1.png")), "graf1");
  // The cancelled model (if it got as far as being stored) is deleted, its words with it.
  const int64_t newest = fake_->LastModelId();
  EXPECT_TRUE(testing::WaitUntil([&] { return fake_->NumModels() == 1; }))
      << fake_->NumModels() << " models stored after a cancel in " << phase;
  EXPECT_EQ(fake_->WordRowsOf(newest), newest == before ? 6u : 0u);
  EXPECT_EQ(fake_->WordRowsOf(before), 6u);
  // And the next retrain runs.
  const RetrainStatus again = RetrainAndWait();
  EXPECT_TRUE(again.status.ok()) << again.status;
}

INSTANTIATE_TEST_SUITE_P(EveryPhase, CancelDuringPhase,
                         ::testing::Values(kPhaseFeatures, kPhaseTreeSample, kPhaseTree,
                                           kPhaseIndex, kPhaseCalibration, kPhaseSwap),
                         PhaseName);

// The replaced model's words stay while a recognition still uses it and go once it ends.
TEST_F(LibraryTest, RetiredModelsWordsGoWhenItsLastRecognitionEnds) {
  LibraryOptions o = TestOptions();
  o.feature_cache_views = 0;  // every verification reads the store
  Open(o);
  AddCatalog(6);
  ASSERT_TRUE(RetrainAndWait().status.ok());
  const int64_t old_model = library_->model_version();
  ASSERT_EQ(fake_->WordRowsOf(old_model), 6u);

  // A recognition held inside its first feature read (verification, under the old model).
  Gate gate;
  std::atomic<std::thread::id> held_thread{};
  std::atomic<bool> held{false};
  fake_->SetHook([&](absl::string_view method) {
    if (method == "LoadFeatures" && std::this_thread::get_id() == held_thread.load() &&
        !held.exchange(true)) {
      gate.Arrive();
    }
    return absl::OkStatus();
  });
  std::string label;
  std::thread recognition([&] {
    held_thread = std::this_thread::get_id();
    label = Recognize(testing::LoadSample("graf1.png"));
  });
  ASSERT_TRUE(gate.AwaitArrival());
  const RetrainStatus done = RetrainAndWait();
  ASSERT_TRUE(done.status.ok()) << done.status;
  EXPECT_GT(done.model.version, old_model);
  // Still in use: kept (a deletion would make the held recognition fail with NOT_FOUND).
  std::this_thread::sleep_for(milliseconds(100));
  EXPECT_EQ(fake_->WordRowsOf(old_model), 6u);
  gate.Open();
  recognition.join();
  EXPECT_EQ(label, "graf1");
  EXPECT_TRUE(testing::WaitUntil([&] { return fake_->WordRowsOf(old_model) == 0; }))
      << fake_->WordRowsOf(old_model) << " word rows left under retired model " << old_model;
  EXPECT_EQ(fake_->WordRowsOf(done.model.version), 6u);
}

TEST_F(LibraryTest, AFailedRetrainsModelIsDeletedAndTheModelServesOn) {
  AddCatalog(6);
  ASSERT_TRUE(RetrainAndWait().status.ok());
  const int64_t before = library_->model_version();
  fake_->SetHook([](absl::string_view method) {
    return method == "SetCalibration" ? absl::UnavailableError("disk went away") : absl::OkStatus();
  });
  const RetrainStatus failed = RetrainAndWait();
  EXPECT_EQ(failed.status.code(), absl::StatusCode::kUnavailable) << failed.status;
  EXPECT_EQ(failed.phase, kPhaseFailed);
  fake_->SetHook(nullptr);
  EXPECT_EQ(library_->model_version(), before);
  const int64_t failed_model = fake_->LastModelId();
  ASSERT_GT(failed_model, before);
  // Deleted whole: row and words.
  EXPECT_TRUE(testing::WaitUntil([&] { return fake_->NumModels() == 1; })) << fake_->NumModels();
  EXPECT_EQ(fake_->WordRowsOf(failed_model), 0u);
  EXPECT_EQ(Recognize(testing::LoadSample("graf1.png")), "graf1");
}

// One integer from the database file (a second connection, read-only).
int64_t SqlInt(const std::string& path, const char* sql) {
  sqlite3* db = nullptr;
  int64_t v = -1;
  if (sqlite3_open_v2(path.c_str(), &db, SQLITE_OPEN_READONLY, nullptr) == SQLITE_OK) {
    sqlite3_stmt* st = nullptr;
    if (sqlite3_prepare_v2(db, sql, -1, &st, nullptr) == SQLITE_OK &&
        sqlite3_step(st) == SQLITE_ROW) {
      v = sqlite3_column_int64(st, 0);
    }
    sqlite3_finalize(st);
  }
  sqlite3_close(db);
  return v;
}

// Retention over 20 retrains that end done, cancelled (in the tree, index and calibration
// phases) or abandoned by a "crash" (the library closed mid-retrain): the models and words
// left are the active model's, the kept history's (keep_models) and nothing else, and the
// database's used pages stop growing.
TEST(LibraryRetention, TwentyRetrainAndCancelCyclesDoNotGrowTheDatabase) {
  const std::filesystem::path dir =
      std::filesystem::temp_directory_path() /
      ("odu-retention-" + std::to_string(::getpid()) + "-" +
       std::to_string(std::chrono::steady_clock::now().time_since_epoch().count()));
  std::filesystem::create_directories(dir);
  const std::string db = (dir / "library.db").string();
  LibraryOptions o = TestOptions();
  o.keep_models = 1;
  auto open = [&]() -> std::unique_ptr<Library> {
    absl::StatusOr<std::unique_ptr<storage::Store>> store = storage::OpenSqliteStore(db, {});
    EXPECT_TRUE(store.ok()) << store.status();
    if (!store.ok()) return nullptr;
    absl::StatusOr<std::unique_ptr<Library>> lib = Library::Open(*std::move(store), o);
    EXPECT_TRUE(lib.ok()) << lib.status();
    return lib.ok() ? *std::move(lib) : nullptr;
  };
  std::unique_ptr<Library> lib = open();
  ASSERT_NE(lib, nullptr);
  constexpr int kViews = 4;
  for (int i = 0; i < kViews; ++i) {
    const std::string& name = testing::SampleCatalog()[i];
    const cv::Mat image = testing::LoadSample(name);
    AddViewParams p;
    p.label = Stem(name);
    p.request_id = "req-" + name;
    p.image_bytes = Png(image);
    p.image = image;
    ASSERT_TRUE(lib->AddView(p).ok());
  }
  const char* const kPhases[] = {kPhaseTree, kPhaseIndex, kPhaseCalibration};
  const char* kUsedPages =
      "SELECT (SELECT page_count FROM pragma_page_count) - "
      "(SELECT freelist_count FROM pragma_freelist_count)";
  std::vector<int64_t> used;
  for (int cycle = 0; cycle < 20; ++cycle) {
    absl::StatusOr<std::shared_ptr<RetrainJob>> job = lib->StartRetrain({});
    ASSERT_TRUE(job.ok()) << job.status();
    const int kind = cycle % 5;  // 0: done, 1-3: cancelled in a phase, 4: "crash"
    if (kind >= 1 && kind <= 3) {
      std::atomic<bool> cancelled{false};
      Library* l = lib.get();
      (*job)->Subscribe([&, phase = kPhases[kind - 1], l](const RetrainStatus& s) {
        if (s.phase == phase && !cancelled.exchange(true)) l->CancelRetrain();
      });
      const RetrainStatus done = Wait(**job);
      EXPECT_EQ(done.phase, kPhaseCancelled) << "cycle " << cycle << ": " << done.status;
    } else if (kind == 4) {
      // A retrain cut short by a crash: the library is closed (which cancels its retrain),
      // then what a SIGKILLed retrain leaves is written as it would be (a model row never
      // activated, with every view's words), for the next Open to find.
      lib.reset();
      {
        absl::StatusOr<std::unique_ptr<storage::Store>> store = storage::OpenSqliteStore(db, {});
        ASSERT_TRUE(store.ok()) << store.status();
        storage::ModelRecord m;
        m.parameters_json = "{}";
        m.tree = std::string(4096, 't');
        m.sha256 = storage::Sha256Hex(m.tree);
        absl::StatusOr<int64_t> id = (*store)->CreateModel(m);
        ASSERT_TRUE(id.ok()) << id.status();
        std::vector<storage::Store::ViewWords> words;
        for (uint64_t v = 1; v <= kViews; ++v) words.push_back({v, std::vector<uint32_t>(300, 7)});
        ASSERT_TRUE((*store)->PutWords(*id, words).ok());
      }
      lib = open();
      ASSERT_NE(lib, nullptr);
    } else {
      EXPECT_TRUE(Wait(**job).status.ok()) << "cycle " << cycle;
    }
    // Housekeeping runs behind the calls: wait for it to settle.
    const int64_t active = lib->model_version();
    const bool settled = testing::WaitUntil(
        [&] {
          return SqlInt(db, "SELECT COUNT(*) FROM models WHERE active = 0") <= o.keep_models &&
                 SqlInt(db, "SELECT COUNT(*) FROM words") == kViews;
        },
        30);
    EXPECT_TRUE(settled) << "cycle " << cycle << ": " << SqlInt(db, "SELECT COUNT(*) FROM models")
                         << " models, " << SqlInt(db, "SELECT COUNT(*) FROM words")
                         << " word rows, active " << active;
    used.push_back(SqlInt(db, kUsedPages));
  }
  lib.reset();
  std::cout << "used pages per cycle:";
  for (int64_t u : used) std::cout << " " << u;
  std::cout << "\n";
  // Steady state: the last cycles use no more pages than the first full ones.
  const int64_t early = *std::max_element(used.begin(), used.begin() + 6);
  const int64_t late = *std::max_element(used.begin() + 14, used.end());
  EXPECT_LE(late, early);
  std::filesystem::remove_all(dir);
}

// A view stored without words under the active model (a restore, a manual edit) is quantized
// and indexed when the library opens, and its words stored.
TEST_F(LibraryTest, StartUpIndexesViewsThatLackWords) {
  AddCatalog(6);
  ASSERT_TRUE(RetrainAndWait().status.ok());
  const int64_t model = library_->model_version();
  const cv::Mat fruits = testing::LoadSample("fruits.jpg");
  absl::StatusOr<core::Features> f = core::ExtractFeatures(fruits, TestOptions().model.features);
  ASSERT_TRUE(f.ok()) << f.status();
  storage::NewView nv;
  nv.label = "fruits";
  nv.request_id = "restored-fruits";
  nv.image = Png(fruits);
  nv.feature_hash = TestOptions().model.features.Hash();
  nv.features = *f;
  absl::StatusOr<storage::AddViewResult> stored = fake_->AddView(nv);  // behind the library
  ASSERT_TRUE(stored.ok()) << stored.status();
  EXPECT_NE(Recognize(fruits), "fruits");

  Open(TestOptions());  // a restart over the same data
  EXPECT_EQ(library_->model_version(), model);
  EXPECT_EQ(Recognize(fruits), "fruits");
  absl::StatusOr<std::vector<uint64_t>> missing = fake_->ViewsWithoutWords(model);
  ASSERT_TRUE(missing.ok()) << missing.status();
  EXPECT_TRUE(missing->empty());
  EXPECT_EQ(fake_->WordRowsOf(model), 7u);
}

TEST_F(LibraryTest, ASecondRetrainWhileOneRunsNamesTheRunningOne) {
  AddCatalog(4);
  absl::StatusOr<std::shared_ptr<RetrainJob>> job = library_->StartRetrain({});
  ASSERT_TRUE(job.ok()) << job.status();
  Gate gate;
  HoldAt(**job, kPhaseIndex, gate);
  ASSERT_TRUE(gate.AwaitArrival());
  absl::StatusOr<std::shared_ptr<RetrainJob>> second = library_->StartRetrain({});
  ASSERT_FALSE(second.ok());
  EXPECT_EQ(second.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(second.status().message().find(absl::StrCat("retrain ", (*job)->id())),
            absl::string_view::npos)
      << second.status();
  gate.Open();
  EXPECT_TRUE(Wait(**job).status.ok());
}

}  // namespace
}  // namespace odu::library
