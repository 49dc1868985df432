#include <gtest/gtest.h>
#include <libpq-fe.h>
#include <sqlite3.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <random>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_replace.h"
#include "odu/storage/pg_test_server.h"
#include "odu/storage/postgres_store.h"
#include "odu/storage/sha256.h"
#include "odu/storage/sqlite_store.h"
#include "pg_schema.h"
#include "sqlite_connection.h"
#include "sqlite_schema.h"
#include "sqlite_store_testing.h"

namespace odu::storage {
namespace {

namespace fs = std::filesystem;

// A fresh directory under the system temp dir, removed with everything in it.
class TempDir {
 public:
  TempDir() {
    static std::atomic<int> counter{0};
    std::random_device rd;
    path_ = fs::temp_directory_path() /
            absl::StrCat("odu_storage_test_", ::getpid(), "_", counter++, "_", rd());
    fs::create_directories(path_);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  std::string File(const std::string& name) const { return (path_ / name).string(); }

 private:
  fs::path path_;
};

// A raw sqlite3 connection, to look at or forge what the store keeps.
class RawDb {
 public:
  explicit RawDb(const std::string& path) {
    EXPECT_EQ(sqlite3_open(path.c_str(), &db_), SQLITE_OK) << path;
    sqlite3_busy_timeout(db_, 5000);
  }
  ~RawDb() { sqlite3_close(db_); }
  void Exec(const std::string& sql) {
    char* error = nullptr;
    EXPECT_EQ(sqlite3_exec(db_, sql.c_str(), nullptr, nullptr, &error), SQLITE_OK)
        << sql << ": " << (error != nullptr ? error : "");
    sqlite3_free(error);
  }
  int64_t Int(const std::string& sql) {
    sqlite3_stmt* stmt = nullptr;
    EXPECT_EQ(sqlite3_prepare_v2(db_, sql.c_str(), -1, &stmt, nullptr), SQLITE_OK)
        << sql << ": " << sqlite3_errmsg(db_);
    int64_t value = -1;
    if (sqlite3_step(stmt) == SQLITE_ROW) value = sqlite3_column_int64(stmt, 0);
    sqlite3_finalize(stmt);
    return value;
  }
  std::string Blob(const std::string& sql) {
    sqlite3_stmt* stmt = nullptr;
    EXPECT_EQ(sqlite3_prepare_v2(db_, sql.c_str(), -1, &stmt, nullptr), SQLITE_OK) << sql;
    std::string value;
    if (sqlite3_step(stmt) == SQLITE_ROW) {
      const void* data = sqlite3_column_blob(stmt, 0);
      value.assign(static_cast<const char*>(data),
                   static_cast<size_t>(sqlite3_column_bytes(stmt, 0)));
    }
    sqlite3_finalize(stmt);
    return value;
  }

 private:
  sqlite3* db_ = nullptr;
};

core::Features MakeFeatures(int n, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> coord(0.0f, 1000.0f);
  core::Features f;
  f.image_width = 640 + static_cast<int>(seed % 7);
  f.image_height = 480;
  for (int i = 0; i < n; ++i) {
    f.keypoints.push_back(
        {coord(rng), coord(rng), coord(rng) / 10, coord(rng) * 0.36f, coord(rng) / 1e5f});
  }
  f.descriptors.create(n, core::kDescriptorSize, CV_8UC1);
  for (int r = 0; r < n; ++r) {
    for (int c = 0; c < core::kDescriptorSize; ++c) {
      f.descriptors.at<uint8_t>(r, c) = static_cast<uint8_t>(rng());
    }
  }
  return f;
}

std::vector<uint32_t> MakeWords(int n, uint32_t seed) {
  std::mt19937 rng(seed);
  std::vector<uint32_t> words(static_cast<size_t>(n));
  for (uint32_t& w : words) w = rng();
  return words;
}

NewView MakeView(const std::string& label, const std::string& request_id, int n,
                 int64_t model_id = 0, uint32_t seed = 1) {
  NewView v;
  v.label = label;
  v.request_id = request_id;
  v.source = "test";
  v.robot_id = "robot-7";
  v.image = std::string("\x89PNG\0\0fake", 10) + request_id;
  v.feature_hash = 0xF00DF00DCAFEBEEFULL;  // above INT64_MAX: stored bit for bit
  v.features = MakeFeatures(n, seed);
  v.model_id = model_id;
  if (model_id != 0) v.words = MakeWords(n, seed);
  return v;
}

ModelRecord MakeModel(const std::string& tree) {
  ModelRecord m;
  m.tree = tree;
  m.sha256 = Sha256Hex(tree);
  m.calibration = "calibration";
  m.parameters_json = R"({"K":10,"L":6})";
  m.feature_hash = 0xF00DF00DCAFEBEEFULL;
  return m;
}

bool SameBytes(const cv::Mat& a, const cv::Mat& b) {
  if (a.rows != b.rows || a.cols != b.cols || a.type() != b.type()) return false;
  for (int r = 0; r < a.rows; ++r) {
    if (std::memcmp(a.ptr(r), b.ptr(r), a.cols * a.elemSize()) != 0) return false;
  }
  return true;
}

bool SameKeypoints(const std::vector<core::Keypoint>& a, const std::vector<core::Keypoint>& b) {
  return a.size() == b.size() &&
         (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(core::Keypoint)) == 0);
}

void ExpectSameView(const ViewRecord& a, const ViewRecord& b) {
  EXPECT_EQ(a.id, b.id);
  EXPECT_EQ(a.object_id, b.object_id);
  EXPECT_EQ(a.label, b.label);
  EXPECT_EQ(a.request_id, b.request_id);
  EXPECT_EQ(a.source, b.source);
  EXPECT_EQ(a.robot_id, b.robot_id);
  EXPECT_EQ(a.image_width, b.image_width);
  EXPECT_EQ(a.image_height, b.image_height);
  EXPECT_EQ(a.num_keypoints, b.num_keypoints);
  EXPECT_EQ(a.created_at_ms, b.created_at_ms);
}

// The PostgreSQL server of this test process, started at its first use and stopped at exit;
// null (with the reason) when PostgreSQL cannot start here.
struct SharedPostgres {
  std::unique_ptr<PostgresTestServer> server;
  std::string error;
};
SharedPostgres& Postgres() {
  static SharedPostgres* shared = [] {
    auto* s = new SharedPostgres();
    absl::StatusOr<std::unique_ptr<PostgresTestServer>> started = PostgresTestServer::Start();
    if (started.ok()) {
      s->server = *std::move(started);
    } else {
      s->error = started.status().ToString();
    }
    std::atexit([] { Postgres().server.reset(); });
    return s;
  }();
  return *shared;
}

// A store of either backend on a fresh database, and raw access to what it keeps.
class StoreFixture : public ::testing::Test {
 protected:
  virtual bool postgres() const = 0;

  void SetUp() override {
    if (postgres()) {
      SharedPostgres& pg = Postgres();
      if (pg.server == nullptr) GTEST_SKIP() << "PostgreSQL cannot start here: " << pg.error;
      absl::StatusOr<std::string> uri = pg.server->CreateDatabase();
      ASSERT_TRUE(uri.ok()) << uri.status();
      uri_ = *uri;
      dbname_ = uri_.substr(uri_.rfind('/') + 1);
    }
    Open();
  }

  // (Re)opens the store: SQLite with `options`; PostgreSQL with its defaults.
  void Open(const SqliteOptions& options = {}) {
    store_.reset();
    absl::StatusOr<std::unique_ptr<Store>> store =
        postgres() ? OpenPostgresStore(uri_) : OpenSqliteStore(path_, options);
    ASSERT_TRUE(store.ok()) << store.status();
    store_ = *std::move(store);
  }
  void OpenPostgres(const PostgresOptions& options) {
    store_.reset();
    absl::StatusOr<std::unique_ptr<Store>> store = OpenPostgresStore(uri_, options);
    ASSERT_TRUE(store.ok()) << store.status();
    store_ = *std::move(store);
  }
  // Reopens with `n` pooled connections (SQLite: read connections).
  void OpenWithPool(int n) {
    if (postgres()) {
      PostgresOptions options;
      options.connections = n;
      OpenPostgres(options);
    } else {
      SqliteOptions options;
      options.read_connections = n;
      Open(options);
    }
  }

  // The first column of the first row of `sql` on a connection of its own (-1 for no row).
  int64_t RawInt(const std::string& sql) {
    if (!postgres()) return RawDb(path_).Int(sql);
    absl::StatusOr<std::string> value = Postgres().server->Query(dbname_, sql);
    EXPECT_TRUE(value.ok()) << value.status();
    if (!value.ok() || value->empty()) return -1;
    return std::stoll(*value);
  }
  void RawExec(const std::string& sql) {
    if (!postgres()) {
      RawDb(path_).Exec(sql);
      return;
    }
    absl::StatusOr<std::string> done = Postgres().server->Query(dbname_, sql);
    EXPECT_TRUE(done.ok()) << done.status();
  }

  ViewRecord Add(const NewView& view) {
    absl::StatusOr<AddViewResult> added = store_->AddView(view);
    EXPECT_TRUE(added.ok()) << added.status();
    if (!added.ok()) return {};
    EXPECT_FALSE(added->duplicate);
    return added->view;
  }

  int64_t CreateModel(const std::string& tree) {
    absl::StatusOr<int64_t> id = store_->CreateModel(MakeModel(tree));
    EXPECT_TRUE(id.ok()) << id.status();
    return id.ok() ? *id : 0;
  }

  // (view id, words) in the order ForEachWords reports them.
  std::vector<std::pair<uint64_t, std::vector<uint32_t>>> AllWords(int64_t model_id) {
    std::vector<std::pair<uint64_t, std::vector<uint32_t>>> all;
    absl::Status status =
        store_->ForEachWords(model_id, [&](const ViewRecord& v, std::vector<uint32_t>&& words) {
          all.emplace_back(v.id, std::move(words));
          return absl::OkStatus();
        });
    EXPECT_TRUE(status.ok()) << status;
    return all;
  }

  TempDir dir_;
  std::string path_ = dir_.File("library.db");
  std::string uri_;     // PostgreSQL
  std::string dbname_;  // PostgreSQL
  std::unique_ptr<Store> store_;
};

// The conformance suite: every test of the Store contract, on both backends.
class StoreTest : public StoreFixture, public ::testing::WithParamInterface<std::string> {
 protected:
  bool postgres() const override { return GetParam() == "postgresql"; }
};
INSTANTIATE_TEST_SUITE_P(Backends, StoreTest, ::testing::Values("sqlite", "postgresql"),
                         [](const ::testing::TestParamInfo<std::string>& param) {
                           return param.param;
                         });

// What only the SQLite backend has: its file, pragmas, pool, read-ahead and schema forging.
class SqliteStoreTest : public StoreFixture {
 protected:
  bool postgres() const override { return false; }
};

// What only the PostgreSQL backend has.
class PostgresStoreTest : public StoreFixture {
 protected:
  bool postgres() const override { return true; }
};

TEST_P(StoreTest, RoundTripOfAView) {
  const int64_t model = CreateModel("tree bytes");
  NewView view = MakeView("mug", "req-1", 300, model, 5);
  // Values whose bits a lossy path would change: NaN payload, -0, infinity, a denormal.
  uint32_t nan_bits = 0x7fc01234;
  std::memcpy(&view.features.keypoints[0].x, &nan_bits, 4);
  view.features.keypoints[0].y = -0.0f;
  view.features.keypoints[1].scale = std::numeric_limits<float>::infinity();
  view.features.keypoints[1].response = std::numeric_limits<float>::denorm_min();
  view.words[0] = 0xFFFFFFFFu;
  view.words[1] = 0;
  view.created_at_ms = 1700000000123;

  const ViewRecord added = Add(view);
  EXPECT_GT(added.id, 0u);
  EXPECT_EQ(added.label, "mug");
  EXPECT_EQ(added.request_id, "req-1");
  EXPECT_EQ(added.source, "test");
  EXPECT_EQ(added.robot_id, "robot-7");
  EXPECT_EQ(added.image_width, view.features.image_width);
  EXPECT_EQ(added.image_height, 480);
  EXPECT_EQ(added.num_keypoints, 300);
  EXPECT_EQ(added.created_at_ms, 1700000000123);

  absl::StatusOr<ViewRecord> got = store_->GetView(added.id);
  ASSERT_TRUE(got.ok()) << got.status();
  ExpectSameView(*got, added);

  absl::StatusOr<std::string> image = store_->LoadImage(added.id);
  ASSERT_TRUE(image.ok()) << image.status();
  EXPECT_EQ(*image, view.image);

  absl::StatusOr<core::Features> features = store_->LoadFeatures(added.id, view.feature_hash);
  ASSERT_TRUE(features.ok()) << features.status();
  EXPECT_TRUE(SameKeypoints(features->keypoints, view.features.keypoints));
  EXPECT_TRUE(SameBytes(features->descriptors, view.features.descriptors));
  EXPECT_EQ(features->descriptors.type(), CV_8UC1);
  EXPECT_EQ(features->image_width, view.features.image_width);
  EXPECT_EQ(features->image_height, view.features.image_height);

  const auto words = AllWords(model);
  ASSERT_EQ(words.size(), 1u);
  EXPECT_EQ(words[0].first, added.id);
  EXPECT_EQ(words[0].second, view.words);

  absl::StatusOr<ObjectRecord> object = store_->GetObject("mug");
  ASSERT_TRUE(object.ok()) << object.status();
  EXPECT_EQ(object->id, added.object_id);
  EXPECT_EQ(object->num_views, 1u);
  EXPECT_EQ(object->created_at_ms, 1700000000123);

  absl::StatusOr<std::optional<ViewRecord>> request = store_->FindRequest("req-1");
  ASSERT_TRUE(request.ok()) << request.status();
  ASSERT_TRUE(request->has_value());
  ExpectSameView(**request, added);
  request = store_->FindRequest("req-unknown");
  ASSERT_TRUE(request.ok()) << request.status();
  EXPECT_FALSE(request->has_value());
}

TEST_P(StoreTest, EmptyFeaturesAndImageRoundTrip) {
  NewView view = MakeView("blank", "req-empty", 0);
  view.features.descriptors = cv::Mat();
  view.image.clear();
  const ViewRecord added = Add(view);
  absl::StatusOr<core::Features> features = store_->LoadFeatures(added.id, view.feature_hash);
  ASSERT_TRUE(features.ok()) << features.status();
  EXPECT_EQ(features->size(), 0u);
  EXPECT_TRUE(features->descriptors.empty());
  absl::StatusOr<std::string> image = store_->LoadImage(added.id);
  ASSERT_TRUE(image.ok()) << image.status();
  EXPECT_EQ(*image, "");
}

TEST_P(StoreTest, CreatedAtDefaultsToNow) {
  const int64_t before = std::chrono::duration_cast<std::chrono::milliseconds>(
                             std::chrono::system_clock::now().time_since_epoch())
                             .count();
  const ViewRecord added = Add(MakeView("mug", "req-1", 3));
  EXPECT_GE(added.created_at_ms, before);
  EXPECT_LT(added.created_at_ms, before + 60'000);
  absl::StatusOr<ViewRecord> got = store_->GetView(added.id);
  ASSERT_TRUE(got.ok()) << got.status();
  EXPECT_EQ(got->created_at_ms, added.created_at_ms);
}

TEST_F(SqliteStoreTest, BlobsAreLittleEndian) {
  const int64_t model = CreateModel("tree");
  NewView view = MakeView("mug", "req-1", 2, model);
  view.features.keypoints[0] = {1.0f, 2.0f, 0.5f, -1.0f, 0.25f};
  view.words = {0x01020304u, 0xA0B0C0D0u};
  const ViewRecord added = Add(view);
  store_.reset();  // everything on disk, nothing in flight

  RawDb raw(path_);
  const std::string words =
      raw.Blob(absl::StrCat("SELECT words FROM words WHERE view_id = ", added.id));
  EXPECT_EQ(words, std::string("\x04\x03\x02\x01\xD0\xC0\xB0\xA0", 8));
  const std::string keypoints =
      raw.Blob(absl::StrCat("SELECT keypoints FROM features WHERE view_id = ", added.id));
  ASSERT_EQ(keypoints.size(), 40u);
  // 1.0f = 0x3f800000, 2.0f = 0x40000000, 0.5f = 0x3f000000, -1.0f = 0xbf800000, 0.25f = 0x3e800000
  EXPECT_EQ(keypoints.substr(0, 20), std::string("\x00\x00\x80\x3f"
                                                 "\x00\x00\x00\x40"
                                                 "\x00\x00\x00\x3f"
                                                 "\x00\x00\x80\xbf"
                                                 "\x00\x00\x80\x3e",
                                                 20));
  const std::string descriptors =
      raw.Blob(absl::StrCat("SELECT descriptors FROM features WHERE view_id = ", added.id));
  ASSERT_EQ(descriptors.size(), 2u * core::kDescriptorSize);
  EXPECT_EQ(std::memcmp(descriptors.data() + core::kDescriptorSize,
                        view.features.descriptors.ptr(1), core::kDescriptorSize),
            0);
  EXPECT_EQ(raw.Int(absl::StrCat("SELECT feature_hash FROM features WHERE view_id = ", added.id)),
            static_cast<int64_t>(0xF00DF00DCAFEBEEFULL));
}

TEST_P(StoreTest, NonContinuousDescriptorsAreGathered) {
  NewView view = MakeView("mug", "req-1", 10);
  cv::Mat wide(10, 2 * core::kDescriptorSize, CV_8UC1);
  cv::randu(wide, 0, 256);
  view.features.descriptors = wide.colRange(core::kDescriptorSize, 2 * core::kDescriptorSize);
  ASSERT_FALSE(view.features.descriptors.isContinuous());
  const ViewRecord added = Add(view);
  absl::StatusOr<core::Features> features = store_->LoadFeatures(added.id, view.feature_hash);
  ASSERT_TRUE(features.ok()) << features.status();
  EXPECT_TRUE(SameBytes(features->descriptors, view.features.descriptors));
}

TEST_P(StoreTest, RepeatedRequestIdReturnsTheFirstView) {
  const int64_t model = CreateModel("tree");
  const ViewRecord first = Add(MakeView("mug", "req-1", 20, model, 1));

  // Other label, other features, even words that would be refused: the request was done.
  NewView again = MakeView("cup", "req-1", 30, model, 2);
  again.words.pop_back();
  absl::StatusOr<AddViewResult> second = store_->AddView(again);
  ASSERT_TRUE(second.ok()) << second.status();
  EXPECT_TRUE(second->duplicate);
  ExpectSameView(second->view, first);

  EXPECT_EQ(*store_->CountViews(), 1u);
  EXPECT_EQ(*store_->CountObjects(), 1u);
  EXPECT_EQ(store_->GetObject("cup").status().code(), absl::StatusCode::kNotFound);
  absl::StatusOr<core::Features> features = store_->LoadFeatures(first.id, again.feature_hash);
  ASSERT_TRUE(features.ok()) << features.status();
  EXPECT_EQ(features->size(), 20u);
}

TEST_P(StoreTest, UnknownModelIsNotFound) {
  absl::StatusOr<AddViewResult> added = store_->AddView(MakeView("mug", "req-1", 5, 42));
  EXPECT_EQ(added.status().code(), absl::StatusCode::kNotFound) << added.status();
  EXPECT_EQ(*store_->CountViews(), 0u);
  EXPECT_EQ(*store_->CountObjects(), 0u);  // the object made for it was rolled back

  EXPECT_EQ(store_->PutWords(42, {}).code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->ActivateModel(42, {}).code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->SetCalibration(42, "c").code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->ViewsWithoutWords(42).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_
                ->ForEachWords(
                    42, [](const ViewRecord&, std::vector<uint32_t>&&) { return absl::OkStatus(); })
                .code(),
            absl::StatusCode::kNotFound);
}

TEST_P(StoreTest, UnknownViewIsNotFound) {
  const int64_t model = CreateModel("tree");
  const ViewRecord view = Add(MakeView("mug", "req-1", 5));
  EXPECT_EQ(store_->GetView(view.id + 1).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->LoadImage(view.id + 1).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->LoadFeatures(view.id + 1, 1).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->LoadFeatures(view.id, 1).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->PutFeatures(view.id + 1, 1, MakeFeatures(3, 1)).code(),
            absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->DeleteView(view.id + 1).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->DeleteObject("cup").status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->GetObject("cup").status().code(), absl::StatusCode::kNotFound);

  // One unknown view among known ones: nothing of the batch is written.
  absl::Status put = store_->PutWords(model, {{view.id, {1, 2, 3, 4, 5}}, {view.id + 1, {1}}});
  EXPECT_EQ(put.code(), absl::StatusCode::kNotFound) << put;
  EXPECT_NE(put.message().find(absl::StrCat(view.id + 1)), std::string::npos) << put;
  EXPECT_TRUE(AllWords(model).empty());
}

TEST_P(StoreTest, InvalidViewsAreRefused) {
  const int64_t model = CreateModel("tree");
  NewView mismatch = MakeView("mug", "req-1", 10, model);
  mismatch.words.pop_back();
  absl::StatusOr<AddViewResult> added = store_->AddView(mismatch);
  EXPECT_EQ(added.status().code(), absl::StatusCode::kInvalidArgument) << added.status();
  EXPECT_NE(added.status().message().find("9 words for 10 keypoints"), std::string::npos)
      << added.status();

  NewView no_label = MakeView("", "req-2", 10);
  EXPECT_EQ(store_->AddView(no_label).status().code(), absl::StatusCode::kInvalidArgument);
  NewView no_request = MakeView("mug", "", 10);
  EXPECT_EQ(store_->AddView(no_request).status().code(), absl::StatusCode::kInvalidArgument);
  NewView bad_descriptors = MakeView("mug", "req-3", 10);
  bad_descriptors.features.descriptors = cv::Mat(10, 64, CV_32F, cv::Scalar(0));
  EXPECT_EQ(store_->AddView(bad_descriptors).status().code(), absl::StatusCode::kInvalidArgument);
  NewView words_without_model = MakeView("mug", "req-4", 10);
  words_without_model.words = MakeWords(10, 1);
  EXPECT_EQ(store_->AddView(words_without_model).status().code(),
            absl::StatusCode::kInvalidArgument);

  EXPECT_EQ(*store_->CountViews(), 0u);
  EXPECT_EQ(*store_->CountObjects(), 0u);
}

TEST_P(StoreTest, DeleteViewDeletesTheObjectWithItsLastView) {
  const ViewRecord a = Add(MakeView("mug", "req-1", 5));
  const ViewRecord b = Add(MakeView("mug", "req-2", 5));
  EXPECT_EQ(a.object_id, b.object_id);

  absl::StatusOr<bool> deleted = store_->DeleteView(a.id);
  ASSERT_TRUE(deleted.ok()) << deleted.status();
  EXPECT_FALSE(*deleted);
  EXPECT_EQ(store_->GetObject("mug")->num_views, 1u);
  EXPECT_EQ(store_->GetView(a.id).status().code(), absl::StatusCode::kNotFound);

  deleted = store_->DeleteView(b.id);
  ASSERT_TRUE(deleted.ok()) << deleted.status();
  EXPECT_TRUE(*deleted);
  EXPECT_EQ(store_->GetObject("mug").status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(*store_->CountObjects(), 0u);
  EXPECT_EQ(store_->DeleteView(b.id).status().code(), absl::StatusCode::kNotFound);

  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM features"), 0);
}

TEST_P(StoreTest, DeleteObjectReturnsItsViewsAndCascades) {
  const int64_t model = CreateModel("tree");
  const ViewRecord a1 = Add(MakeView("mug", "req-1", 5, model, 1));
  const ViewRecord b1 = Add(MakeView("cup", "req-2", 5, model, 2));
  const ViewRecord a2 = Add(MakeView("mug", "req-3", 5, model, 3));
  const ViewRecord a3 = Add(MakeView("mug", "req-4", 5, model, 4));
  ASSERT_TRUE(store_->PutFeatures(a2.id, 77, MakeFeatures(4, 9)).ok());

  absl::StatusOr<std::vector<uint64_t>> deleted = store_->DeleteObject("mug");
  ASSERT_TRUE(deleted.ok()) << deleted.status();
  EXPECT_EQ(*deleted, (std::vector<uint64_t>{a1.id, a2.id, a3.id}));

  EXPECT_EQ(store_->GetObject("mug").status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->DeleteObject("mug").status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(*store_->CountViews(), 1u);
  const auto words = AllWords(model);
  ASSERT_EQ(words.size(), 1u);
  EXPECT_EQ(words[0].first, b1.id);

  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM features"), 1);
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM words"), 1);
  EXPECT_EQ(RawInt(absl::StrCat("SELECT COUNT(*) FROM features WHERE view_id = ", b1.id)), 1);
}

TEST_P(StoreTest, ListsObjectsByLabelAndViewsById) {
  Add(MakeView("zebra", "req-1", 1));
  const ViewRecord mug1 = Add(MakeView("mug", "req-2", 1));
  Add(MakeView("apple", "req-3", 1));
  const ViewRecord mug2 = Add(MakeView("mug", "req-4", 1));

  absl::StatusOr<std::vector<ObjectRecord>> objects = store_->ListObjects();
  ASSERT_TRUE(objects.ok()) << objects.status();
  ASSERT_EQ(objects->size(), 3u);
  EXPECT_EQ((*objects)[0].label, "apple");
  EXPECT_EQ((*objects)[1].label, "mug");
  EXPECT_EQ((*objects)[1].num_views, 2u);
  EXPECT_EQ((*objects)[2].label, "zebra");

  absl::StatusOr<std::vector<ViewRecord>> views = store_->ListViews(mug1.object_id);
  ASSERT_TRUE(views.ok()) << views.status();
  ASSERT_EQ(views->size(), 2u);
  ExpectSameView((*views)[0], mug1);
  ExpectSameView((*views)[1], mug2);
  views = store_->ListViews(12345);
  ASSERT_TRUE(views.ok()) << views.status();
  EXPECT_TRUE(views->empty());
  EXPECT_EQ(*store_->CountObjects(), 3u);
  EXPECT_EQ(*store_->CountViews(), 4u);
}

TEST_P(StoreTest, IdsAreNeverReused) {
  Add(MakeView("mug", "req-1", 1));
  const ViewRecord last = Add(MakeView("cup", "req-2", 1));
  ASSERT_TRUE(store_->DeleteView(last.id).ok());
  const ViewRecord next = Add(MakeView("cup", "req-3", 1));
  EXPECT_GT(next.id, last.id);
  EXPECT_GT(next.object_id, last.object_id);
}

TEST_P(StoreTest, ForEachWordsVisitsViewsInIdOrder) {
  const int64_t model = CreateModel("tree");
  // Views 3, 7 and 11 come without words; 3 gets them last, 7 never; 1 is deleted.
  std::vector<ViewRecord> added;
  std::vector<std::vector<uint32_t>> expected;
  for (int i = 0; i < 12; ++i) {
    const bool with_words = i % 4 != 3;
    NewView view =
        MakeView(i % 3 == 0 ? "mug" : (i % 3 == 1 ? "cup" : "bowl"), absl::StrCat("req-", i),
                 10 + i, with_words ? model : 0, static_cast<uint32_t>(i));
    added.push_back(Add(view));
    expected.push_back(view.words);
  }
  expected[3] = MakeWords(13, 333);
  expected[11] = MakeWords(21, 111);
  ASSERT_TRUE(store_->PutWords(model, {{added[11].id, expected[11]}}).ok());
  ASSERT_TRUE(store_->PutWords(model, {{added[3].id, expected[3]}}).ok());
  ASSERT_TRUE(store_->DeleteView(added[1].id).ok());
  for (const size_t gone : {7, 1}) {
    added.erase(added.begin() + gone);
    expected.erase(expected.begin() + gone);
  }

  std::vector<ViewRecord> seen;
  std::vector<std::vector<uint32_t>> seen_words;
  ASSERT_TRUE(store_
                  ->ForEachWords(model,
                                 [&](const ViewRecord& v, std::vector<uint32_t>&& words) {
                                   seen.push_back(v);
                                   seen_words.push_back(std::move(words));
                                   return absl::OkStatus();
                                 })
                  .ok());
  ASSERT_EQ(seen.size(), added.size());
  for (size_t i = 0; i < seen.size(); ++i) {
    ExpectSameView(seen[i], added[i]);
    EXPECT_EQ(seen_words[i], expected[i]) << "view " << seen[i].id;
    // One view's words, as verification reads them.
    absl::StatusOr<std::vector<uint32_t>> one = store_->LoadWords(model, seen[i].id);
    ASSERT_TRUE(one.ok()) << one.status();
    EXPECT_EQ(*one, expected[i]);
  }
  // View 7 never got words, view 1 is gone, model 42 does not exist: NOT_FOUND naming them.
  absl::StatusOr<std::vector<uint32_t>> none = store_->LoadWords(model, 8);  // ids from 1
  EXPECT_EQ(none.status().code(), absl::StatusCode::kNotFound);
  EXPECT_NE(none.status().message().find("view 8"), std::string::npos) << none.status();
  EXPECT_EQ(store_->LoadWords(model, 2).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->LoadWords(42, added[0].id).status().code(), absl::StatusCode::kNotFound);

  // The first error from the callback stops the walk and comes back as is.
  int calls = 0;
  absl::Status stopped =
      store_->ForEachWords(model, [&](const ViewRecord&, std::vector<uint32_t>&&) {
        ++calls;
        return absl::CancelledError("enough");
      });
  EXPECT_EQ(stopped, absl::CancelledError("enough"));
  EXPECT_EQ(calls, 1);
}

// The read-ahead only warms the page cache: with any number of helpers, and chunks small
// enough that they wait for the scan, the walk sees exactly the rows it sees without them, also
// with gaps in the view ids, a second model's words interleaved, and a callback that stops it.
// Each row is read ahead at most once, and most are when the scan is slow.
TEST_F(SqliteStoreTest, ForEachWordsReadAheadChangesNoRow) {
  const int64_t model = CreateModel("tree");
  const int64_t other = CreateModel("other tree");
  std::vector<Store::ViewWords> other_words;
  for (int i = 0; i < 300; ++i) {
    const ViewRecord v = Add(MakeView(i % 2 ? "mug" : "cup", absl::StrCat("req-", i), 20 + i % 7,
                                      i % 10 == 9 ? 0 : model, static_cast<uint32_t>(i)));
    if (i % 17 == 4) {
      ASSERT_TRUE(store_->DeleteView(v.id).ok());
    } else if (i % 3 == 0) {
      other_words.push_back({v.id, MakeWords(5, 1000 + i)});
    }
  }
  ASSERT_TRUE(store_->PutWords(other, other_words).ok());
  SqliteOptions none;
  none.prefetch_threads = 0;
  Open(none);
  const auto expected = AllWords(model);
  ASSERT_GT(expected.size(), 200u);
  for (int threads : {1, 4, 16}) {
    SqliteOptions options;
    options.prefetch_threads = threads;
    Open(options);
    internal::ReadAheadCounters counters;
    ASSERT_TRUE(internal::SetReadAheadForTesting(*store_, 8, 24, &counters).ok());
    EXPECT_EQ(AllWords(model), expected) << threads << " helpers";
    EXPECT_LE(counters.rows, static_cast<int64_t>(expected.size())) << threads << " helpers";
    // A slow scan: the helpers are ahead of it.
    counters.rows = 0;
    size_t seen = 0;
    ASSERT_TRUE(store_
                    ->ForEachWords(model,
                                   [&](const ViewRecord&, std::vector<uint32_t>&&) {
                                     ++seen;
                                     std::this_thread::sleep_for(std::chrono::milliseconds(1));
                                     return absl::OkStatus();
                                   })
                    .ok());
    EXPECT_EQ(seen, expected.size());
    EXPECT_LE(counters.rows, static_cast<int64_t>(expected.size())) << threads << " helpers";
    // (A loose bound: the helpers start while the scan runs, on a machine that may be loaded.)
    EXPECT_GE(counters.rows, static_cast<int64_t>(expected.size() / 4)) << threads << " helpers";
    int calls = 0;
    absl::Status stopped =
        store_->ForEachWords(model, [&](const ViewRecord&, std::vector<uint32_t>&&) {
          return ++calls == 50 ? absl::CancelledError("enough") : absl::OkStatus();
        });
    EXPECT_EQ(stopped, absl::CancelledError("enough"));
    EXPECT_EQ(calls, 50);
  }
  for (auto [chunk, window] : {std::pair<int64_t, int64_t>{0, 24}, {8, -1}}) {
    absl::Status bad = internal::SetReadAheadForTesting(*store_, chunk, window);
    EXPECT_EQ(bad.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(bad.message().find(absl::StrCat("chunk ", chunk, ", window ", window)),
              std::string::npos)
        << bad;
  }
}

// View ids with a gap of 10^12 (a restored or edited sequence): the helpers jump over it
// instead of reading 10^11 empty ranges.
TEST_F(SqliteStoreTest, ForEachWordsReadAheadJumpsOverAGap) {
  const int64_t model = CreateModel("tree");
  for (int i = 0; i < 100; ++i) Add(MakeView("mug", absl::StrCat("a-", i), 3, model, i));
  store_.reset();
  {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(path_.c_str(), &db), SQLITE_OK);
    ASSERT_EQ(
        sqlite3_exec(db, "UPDATE sqlite_sequence SET seq = 1000000000000 WHERE name = 'views'",
                     nullptr, nullptr, nullptr),
        SQLITE_OK);
    sqlite3_close(db);
  }
  Open();
  for (int i = 0; i < 100; ++i) Add(MakeView("cup", absl::StrCat("b-", i), 3, model, 100 + i));
  internal::ReadAheadCounters counters;
  ASSERT_TRUE(internal::SetReadAheadForTesting(*store_, 8, int64_t{1} << 40, &counters).ok());
  size_t seen = 0;
  ASSERT_TRUE(store_
                  ->ForEachWords(model,
                                 [&](const ViewRecord& v, std::vector<uint32_t>&&) {
                                   ++seen;
                                   if (seen == 101) {
                                     EXPECT_GT(v.id, 1000000000000u);
                                   }
                                   std::this_thread::sleep_for(std::chrono::microseconds(300));
                                   return absl::OkStatus();
                                 })
                  .ok());
  EXPECT_EQ(seen, 200u);
  EXPECT_LT(counters.statements, 200) << counters.rows;
  EXPECT_GT(counters.rows, 100);
}

TEST_P(StoreTest, ForEachFeaturesAndPutFeatures) {
  const ViewRecord v1 = Add(MakeView("mug", "req-1", 5, 0, 1));
  const ViewRecord v2 = Add(MakeView("mug", "req-2", 6, 0, 2));
  const ViewRecord v3 = Add(MakeView("cup", "req-3", 7, 0, 3));
  const uint64_t new_hash = 0x1234;

  absl::StatusOr<std::vector<uint64_t>> missing = store_->ViewsWithoutFeatures(new_hash);
  ASSERT_TRUE(missing.ok()) << missing.status();
  EXPECT_EQ(*missing, (std::vector<uint64_t>{v1.id, v2.id, v3.id}));
  missing = store_->ViewsWithoutFeatures(0xF00DF00DCAFEBEEFULL);
  ASSERT_TRUE(missing.ok()) << missing.status();
  EXPECT_TRUE(missing->empty());

  const core::Features f3 = MakeFeatures(9, 33);
  const core::Features f1 = MakeFeatures(8, 11);
  ASSERT_TRUE(store_->PutFeatures(v3.id, new_hash, MakeFeatures(2, 99)).ok());
  ASSERT_TRUE(store_->PutFeatures(v3.id, new_hash, f3).ok());  // replaces
  ASSERT_TRUE(store_->PutFeatures(v1.id, new_hash, f1).ok());
  missing = store_->ViewsWithoutFeatures(new_hash);
  ASSERT_TRUE(missing.ok()) << missing.status();
  EXPECT_EQ(*missing, (std::vector<uint64_t>{v2.id}));

  std::vector<uint64_t> ids;
  std::vector<core::Features> features;
  ASSERT_TRUE(store_
                  ->ForEachFeatures(new_hash,
                                    [&](const ViewRecord& v, core::Features&& f) {
                                      ids.push_back(v.id);
                                      EXPECT_EQ(v.label, v.id == v3.id ? "cup" : "mug");
                                      features.push_back(std::move(f));
                                      return absl::OkStatus();
                                    })
                  .ok());
  ASSERT_EQ(ids, (std::vector<uint64_t>{v1.id, v3.id}));
  EXPECT_TRUE(SameKeypoints(features[0].keypoints, f1.keypoints));
  EXPECT_TRUE(SameBytes(features[0].descriptors, f1.descriptors));
  EXPECT_TRUE(SameKeypoints(features[1].keypoints, f3.keypoints));
  EXPECT_TRUE(SameBytes(features[1].descriptors, f3.descriptors));
  EXPECT_EQ(features[1].image_width, f3.image_width);

  // The original features are untouched by the new hash.
  absl::StatusOr<core::Features> original = store_->LoadFeatures(v3.id, 0xF00DF00DCAFEBEEFULL);
  ASSERT_TRUE(original.ok()) << original.status();
  EXPECT_EQ(original->size(), 7u);

  core::Features bad = MakeFeatures(3, 1);
  bad.keypoints.pop_back();
  EXPECT_EQ(store_->PutFeatures(v1.id, new_hash, bad).code(), absl::StatusCode::kInvalidArgument);
}

TEST_P(StoreTest, ViewsWithoutWords) {
  const int64_t model = CreateModel("tree");
  Add(MakeView("mug", "req-1", 5, model));
  const ViewRecord v2 = Add(MakeView("mug", "req-2", 5));
  Add(MakeView("cup", "req-3", 5, model));
  const ViewRecord v4 = Add(MakeView("cup", "req-4", 5));

  absl::StatusOr<std::vector<uint64_t>> missing = store_->ViewsWithoutWords(model);
  ASSERT_TRUE(missing.ok()) << missing.status();
  EXPECT_EQ(*missing, (std::vector<uint64_t>{v2.id, v4.id}));

  ASSERT_TRUE(store_->PutWords(model, {{v4.id, MakeWords(5, 4)}}).ok());
  missing = store_->ViewsWithoutWords(model);
  ASSERT_TRUE(missing.ok()) << missing.status();
  EXPECT_EQ(*missing, (std::vector<uint64_t>{v2.id}));
  const auto words = AllWords(model);
  ASSERT_EQ(words.size(), 3u);
  EXPECT_EQ(words[2].first, v4.id);
  EXPECT_EQ(words[2].second, MakeWords(5, 4));
}

TEST_P(StoreTest, LoadActiveModelIsNulloptOnAFreshDatabase) {
  absl::StatusOr<std::optional<ModelRecord>> model = store_->LoadActiveModel();
  ASSERT_TRUE(model.ok()) << model.status();
  EXPECT_FALSE(model->has_value());
  CreateModel("tree");  // created, never activated
  model = store_->LoadActiveModel();
  ASSERT_TRUE(model.ok()) << model.status();
  EXPECT_FALSE(model->has_value());
}

// Retention: retired models beyond the kept count and models never activated go, rows and
// words; the active model and a newer one being trained (never_activated = false) stay.
TEST_P(StoreTest, PruneModelsKeepsTheActiveTheNewestRetiredAndTheOneInTraining) {
  const ViewRecord v = Add(MakeView("mug", "req-1", 5));
  std::vector<int64_t> m;
  for (int i = 0; i < 6; ++i) {
    m.push_back(CreateModel("tree " + std::to_string(i)));
    ASSERT_TRUE(store_->PutWords(m.back(), {{v.id, MakeWords(5, i)}}).ok());
  }
  // Nothing active yet: only never_activated pruning deletes (every model).
  absl::StatusOr<int> none = store_->PruneModels(1, false);
  ASSERT_TRUE(none.ok()) << none.status();
  EXPECT_EQ(*none, 0);
  ASSERT_TRUE(store_->ActivateModel(m[3], {}).ok());
  EXPECT_EQ(store_->DeleteModel(m[3]).code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(store_->DeleteModel(999).code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store_->PruneModels(-1, false).status().code(), absl::StatusCode::kInvalidArgument);
  // m0..m2 retired, m4 and m5 newer (in training): keep 1 retired -> m0, m1 go.
  absl::StatusOr<int> pruned = store_->PruneModels(1, false);
  ASSERT_TRUE(pruned.ok()) << pruned.status();
  EXPECT_EQ(*pruned, 2);
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM models"), 4);
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM models WHERE id IN (" + std::to_string(m[0]) + "," +
                   std::to_string(m[1]) + ")"),
            0);
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM words"), 4);
  // A failed retrain's model: deleted whole.
  ASSERT_TRUE(store_->DeleteModel(m[5]).ok());
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM words WHERE model_id = " + std::to_string(m[5])), 0);
  // Start-up: the never-activated m4 goes too; keep 0 drops m2.
  pruned = store_->PruneModels(0, true);
  ASSERT_TRUE(pruned.ok()) << pruned.status();
  EXPECT_EQ(*pruned, 2);
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM models"), 1);
  EXPECT_EQ(RawInt("SELECT id FROM models"), m[3]);
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM words"), 1);
}

TEST_P(StoreTest, ActivateModelSwitchesAndDeleteWordsBeforeDropsOlderWords) {
  const ViewRecord v1 = Add(MakeView("mug", "req-1", 5));
  const ViewRecord v2 = Add(MakeView("cup", "req-2", 6));

  ModelRecord first = MakeModel("first tree");
  first.created_at_ms = 1600000000000;
  absl::StatusOr<int64_t> m1 = store_->CreateModel(first);
  ASSERT_TRUE(m1.ok()) << m1.status();
  ASSERT_TRUE(store_->PutWords(*m1, {{v1.id, MakeWords(5, 1)}, {v2.id, MakeWords(6, 2)}}).ok());
  ASSERT_TRUE(store_->ActivateModel(*m1, {}).ok());

  absl::StatusOr<std::optional<ModelRecord>> active = store_->LoadActiveModel();
  ASSERT_TRUE(active.ok()) << active.status();
  ASSERT_TRUE(active->has_value());
  EXPECT_EQ((*active)->id, *m1);
  EXPECT_EQ((*active)->tree, "first tree");
  EXPECT_EQ((*active)->sha256, Sha256Hex("first tree"));
  EXPECT_EQ((*active)->calibration, "calibration");
  EXPECT_EQ((*active)->parameters_json, first.parameters_json);
  EXPECT_EQ((*active)->feature_hash, first.feature_hash);
  EXPECT_EQ((*active)->created_at_ms, 1600000000000);
  EXPECT_TRUE((*active)->active);

  // A view added while the second model trains, caught up at activation.
  const ViewRecord v3 = Add(MakeView("cup", "req-3", 7, *m1));
  const int64_t m2 = CreateModel("second tree");
  EXPECT_GT(m2, *m1);
  ASSERT_TRUE(store_->PutWords(m2, {{v1.id, MakeWords(5, 21)}, {v2.id, MakeWords(6, 22)}}).ok());
  absl::StatusOr<std::vector<uint64_t>> missing = store_->ViewsWithoutWords(m2);
  ASSERT_TRUE(missing.ok());
  EXPECT_EQ(*missing, (std::vector<uint64_t>{v3.id}));
  ASSERT_TRUE(store_->ActivateModel(m2, {{v3.id, MakeWords(7, 23)}}).ok());

  active = store_->LoadActiveModel();
  ASSERT_TRUE(active.ok()) << active.status();
  ASSERT_TRUE(active->has_value());
  EXPECT_EQ((*active)->id, m2);
  EXPECT_EQ((*active)->tree, "second tree");
  // The old model's words stay until the server says no recognition uses them any more.
  EXPECT_EQ(AllWords(*m1).size(), 3u);  // v1, v2 and v3 (added under m1)
  ASSERT_TRUE(store_->DeleteWordsBefore(m2).ok());
  EXPECT_TRUE(AllWords(*m1).empty());
  EXPECT_EQ(store_->DeleteWordsBefore(42).code(), absl::StatusCode::kNotFound);
  const auto words = AllWords(m2);
  ASSERT_EQ(words.size(), 3u);
  EXPECT_EQ(words[2].second, MakeWords(7, 23));
  missing = store_->ViewsWithoutWords(m2);
  ASSERT_TRUE(missing.ok());
  EXPECT_TRUE(missing->empty());

  ASSERT_TRUE(store_->SetCalibration(m2, "recalibrated").ok());
  EXPECT_EQ((*store_->LoadActiveModel())->calibration, "recalibrated");

  {
    EXPECT_EQ(RawInt("SELECT COUNT(*) FROM models"), 2);  // kept for history
    EXPECT_EQ(RawInt("SELECT COUNT(*) FROM models WHERE active = 1"), 1);
    EXPECT_EQ(RawInt(absl::StrCat("SELECT active FROM models WHERE id = ", *m1)), 0);
  }

  // A newer model being trained keeps its words when an older one's predecessors go.
  const int64_t m3 = CreateModel("third tree");
  ASSERT_TRUE(store_->PutWords(m3, {{v1.id, MakeWords(5, 31)}}).ok());
  ASSERT_TRUE(store_->ActivateModel(m2, {}).ok());
  ASSERT_TRUE(store_->DeleteWordsBefore(m2).ok());
  EXPECT_EQ(AllWords(m3).size(), 1u);
  EXPECT_EQ(AllWords(m2).size(), 3u);
}

TEST_P(StoreTest, DeleteModelWordsDropsOneRetiredModelsWordsOnly) {
  const ViewRecord v1 = Add(MakeView("mug", "req-1", 5));
  const ViewRecord v2 = Add(MakeView("cup", "req-2", 6));
  const int64_t m1 = CreateModel("first tree");
  ASSERT_TRUE(store_->PutWords(m1, {{v1.id, MakeWords(5, 1)}, {v2.id, MakeWords(6, 2)}}).ok());
  const int64_t m2 = CreateModel("second tree");
  ASSERT_TRUE(store_->PutWords(m2, {{v1.id, MakeWords(5, 21)}, {v2.id, MakeWords(6, 22)}}).ok());
  const int64_t m3 = CreateModel("third tree");
  ASSERT_TRUE(store_->PutWords(m3, {{v1.id, MakeWords(5, 31)}}).ok());
  ASSERT_TRUE(store_->ActivateModel(m3, {{v2.id, MakeWords(6, 32)}}).ok());

  // The active model's words are what the library loads: refused, and nothing deleted.
  const absl::Status active = store_->DeleteModelWords(m3);
  EXPECT_EQ(active.code(), absl::StatusCode::kFailedPrecondition) << active;
  EXPECT_NE(active.message().find(absl::StrCat("model ", m3)), absl::string_view::npos) << active;
  EXPECT_EQ(AllWords(m3).size(), 2u);

  // The middle model goes; the older and the active keep theirs.
  ASSERT_TRUE(store_->DeleteModelWords(m2).ok());
  EXPECT_TRUE(AllWords(m2).empty());
  EXPECT_EQ(AllWords(m1).size(), 2u);
  EXPECT_EQ(AllWords(m3).size(), 2u);
  ASSERT_TRUE(store_->DeleteModelWords(m2).ok());  // nothing left: still fine
  EXPECT_EQ(store_->DeleteModelWords(42).code(), absl::StatusCode::kNotFound);
}

TEST_P(StoreTest, CreateModelChecksTheDigest) {
  ModelRecord model = MakeModel("tree");
  model.sha256 = Sha256Hex("another tree");
  EXPECT_EQ(store_->CreateModel(model).status().code(), absl::StatusCode::kInvalidArgument);
  model.sha256.clear();
  EXPECT_EQ(store_->CreateModel(model).status().code(), absl::StatusCode::kInvalidArgument);
  model.tree.clear();
  model.sha256 = Sha256Hex("");
  EXPECT_EQ(store_->CreateModel(model).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST_P(StoreTest, CorruptedTreeIsDataLoss) {
  const int64_t model = CreateModel("a tree of bytes");
  ASSERT_TRUE(store_->ActivateModel(model, {}).ok());
  RawExec(postgres() ? "UPDATE models SET tree = '\\x00112233'::bytea"
                     : "UPDATE models SET tree = X'00112233'");
  EXPECT_EQ(store_->LoadActiveModel().status().code(), absl::StatusCode::kDataLoss);
}

TEST_P(StoreTest, ReopenedFileHasEverything) {
  const int64_t model = CreateModel("tree");
  const NewView view = MakeView("mug", "req-1", 40, model, 8);
  const ViewRecord added = Add(view);
  ASSERT_TRUE(store_->ActivateModel(model, {}).ok());
  Add(MakeView("cup", "req-2", 3, model, 9));
  store_.reset();

  Open();
  EXPECT_EQ(*store_->CountViews(), 2u);
  EXPECT_EQ(*store_->CountObjects(), 2u);
  absl::StatusOr<ViewRecord> got = store_->GetView(added.id);
  ASSERT_TRUE(got.ok()) << got.status();
  ExpectSameView(*got, added);
  absl::StatusOr<core::Features> features = store_->LoadFeatures(added.id, view.feature_hash);
  ASSERT_TRUE(features.ok()) << features.status();
  EXPECT_TRUE(SameKeypoints(features->keypoints, view.features.keypoints));
  EXPECT_TRUE(SameBytes(features->descriptors, view.features.descriptors));
  EXPECT_EQ(*store_->LoadImage(added.id), view.image);
  const auto words = AllWords(model);
  ASSERT_EQ(words.size(), 2u);
  EXPECT_EQ(words[0].second, view.words);
  absl::StatusOr<std::optional<ModelRecord>> active = store_->LoadActiveModel();
  ASSERT_TRUE(active.ok()) << active.status();
  ASSERT_TRUE(active->has_value());
  EXPECT_EQ((*active)->id, model);
  absl::StatusOr<std::optional<ViewRecord>> request = store_->FindRequest("req-2");
  ASSERT_TRUE(request.ok() && request->has_value());
}

TEST_F(SqliteStoreTest, ConnectionSettingsAreInEffect) {
  EXPECT_EQ(*internal::WriterPragmaForTesting(*store_, "journal_mode"), "wal");
  EXPECT_EQ(*internal::WriterPragmaForTesting(*store_, "synchronous"), "2");  // FULL
  EXPECT_EQ(*internal::WriterPragmaForTesting(*store_, "foreign_keys"), "1");
  EXPECT_EQ(*internal::WriterPragmaForTesting(*store_, "busy_timeout"), "5000");
  EXPECT_EQ(*internal::WriterPragmaForTesting(*store_, "page_size"), "16384");
  EXPECT_FALSE(internal::WriterPragmaForTesting(*store_, "x; DROP TABLE views").ok());

  SqliteOptions options;
  options.busy_timeout_ms = 1234;
  Open(options);
  EXPECT_EQ(*internal::WriterPragmaForTesting(*store_, "busy_timeout"), "1234");

  // WAL is a property of the file: a foreign connection sees it too.
  sqlite3* db = nullptr;
  ASSERT_EQ(sqlite3_open(path_.c_str(), &db), SQLITE_OK);
  sqlite3_stmt* stmt = nullptr;
  ASSERT_EQ(sqlite3_prepare_v2(db, "PRAGMA journal_mode", -1, &stmt, nullptr), SQLITE_OK);
  ASSERT_EQ(sqlite3_step(stmt), SQLITE_ROW);
  EXPECT_STREQ(reinterpret_cast<const char*>(sqlite3_column_text(stmt, 0)), "wal");
  sqlite3_finalize(stmt);
  sqlite3_close(db);
}

TEST_F(SqliteStoreTest, BadOptionsAndPathsAreInvalidArguments) {
  SqliteOptions options;
  options.read_connections = 0;
  EXPECT_EQ(OpenSqliteStore(dir_.File("a.db"), options).status().code(),
            absl::StatusCode::kInvalidArgument);
  options = {};
  options.busy_timeout_ms = -1;
  EXPECT_EQ(OpenSqliteStore(dir_.File("a.db"), options).status().code(),
            absl::StatusCode::kInvalidArgument);
  for (int bad : {-1, 17}) {
    options = {};
    options.prefetch_threads = bad;
    absl::StatusOr<std::unique_ptr<Store>> refused = OpenSqliteStore(dir_.File("a.db"), options);
    EXPECT_EQ(refused.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(refused.status().message().find("prefetch_threads is " + std::to_string(bad)),
              std::string::npos)
        << refused.status();
  }
  EXPECT_EQ(OpenSqliteStore(":memory:").status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(OpenSqliteStore("").status().code(), absl::StatusCode::kInvalidArgument);
  // The storage itself failed: INTERNAL (not UNAVAILABLE, which clients retry), no path.
  const absl::Status cannot_open = OpenSqliteStore(dir_.File("no/such/dir.db")).status();
  EXPECT_EQ(cannot_open.code(), absl::StatusCode::kInternal) << cannot_open;
  EXPECT_EQ(cannot_open.message().find("no/such"), absl::string_view::npos) << cannot_open;
}

// ---------------------------------------------------------------------------------------------
// Schema versions

TEST(SqliteSchemaTest, EmptyFileIsMigratedToTheCurrentVersion) {
  TempDir dir;
  const std::string path = dir.File("empty.db");
  std::ofstream(path).close();  // version 0: a new, empty file
  ASSERT_EQ(fs::file_size(path), 0u);
  {
    absl::StatusOr<std::unique_ptr<Store>> store = OpenSqliteStore(path);
    ASSERT_TRUE(store.ok()) << store.status();
    EXPECT_TRUE((*store)->AddView(MakeView("mug", "req-1", 3)).ok());
  }
  RawDb raw(path);
  EXPECT_EQ(raw.Int("SELECT version FROM schema_version"), SqliteSchemaVersion());
  EXPECT_EQ(raw.Int("SELECT COUNT(*) FROM schema_version"), 1);
  EXPECT_EQ(raw.Int("SELECT COUNT(*) FROM views"), 1);
  EXPECT_GE(SqliteSchemaVersion(), 1);
}

TEST(SqliteSchemaTest, VersionZeroTableIsMigrated) {
  TempDir dir;
  const std::string path = dir.File("v0.db");
  {
    RawDb raw(path);
    raw.Exec(
        "CREATE TABLE schema_version(version INTEGER NOT NULL); "
        "INSERT INTO schema_version VALUES (0);");
  }
  absl::StatusOr<std::unique_ptr<Store>> store = OpenSqliteStore(path);
  ASSERT_TRUE(store.ok()) << store.status();
  EXPECT_TRUE((*store)->AddView(MakeView("mug", "req-1", 3)).ok());
  // An existing file keeps its page size (SQLite's default when made by hand).
  EXPECT_EQ(*internal::WriterPragmaForTesting(**store, "page_size"), "4096");
  RawDb raw(path);
  EXPECT_EQ(raw.Int("SELECT version FROM schema_version"), SqliteSchemaVersion());
}

TEST(SqliteSchemaTest, NewerVersionIsRefused) {
  TempDir dir;
  const std::string path = dir.File("future.db");
  {
    RawDb raw(path);
    raw.Exec(
        "CREATE TABLE schema_version(version INTEGER NOT NULL); "
        "INSERT INTO schema_version VALUES (999);");
  }
  absl::StatusOr<std::unique_ptr<Store>> store = OpenSqliteStore(path);
  ASSERT_EQ(store.status().code(), absl::StatusCode::kFailedPrecondition) << store.status();
  EXPECT_NE(store.status().message().find("999"), std::string::npos) << store.status();
  EXPECT_NE(store.status().message().find(absl::StrCat("version ", SqliteSchemaVersion())),
            std::string::npos)
      << store.status();
  RawDb raw(path);
  EXPECT_EQ(raw.Int("SELECT version FROM schema_version"), 999);  // left alone
}

TEST(SqliteSchemaTest, ForeignDatabaseIsRefused) {
  TempDir dir;
  const std::string path = dir.File("foreign.db");
  {
    RawDb raw(path);
    raw.Exec("CREATE TABLE customers(name TEXT)");
  }
  EXPECT_EQ(OpenSqliteStore(path).status().code(), absl::StatusCode::kFailedPrecondition);
}

TEST(SqliteSchemaTest, GarbageFileIsDataLoss) {
  TempDir dir;
  for (const std::string& content :
       {std::string("hello, I am not a database"), std::string(8192, '\x5a')}) {
    const std::string path = dir.File("garbage.db");
    {
      std::ofstream out(path, std::ios::binary | std::ios::trunc);
      out << content;
    }
    absl::StatusOr<std::unique_ptr<Store>> store = OpenSqliteStore(path);
    EXPECT_EQ(store.status().code(), absl::StatusCode::kDataLoss) << store.status();
    EXPECT_EQ(store.status().message().find(path), std::string::npos) << store.status();
    EXPECT_NE(store.status().message().find("not a database"), std::string::npos) << store.status();
  }
}

// The migration mechanism on steps of its own: v1 -> v2 keeps data, a failing step changes
// nothing, a database newer than the steps is refused.
TEST(SqliteSchemaTest, MigrationStepsApplyInOrderAndAtomically) {
  TempDir dir;
  const std::string path = dir.File("steps.db");
  absl::StatusOr<std::unique_ptr<internal::Connection>> c =
      internal::Connection::Open(path, /*read_only=*/false, 1000);
  ASSERT_TRUE(c.ok()) << c.status();
  internal::Connection& connection = **c;

  const std::vector<internal::Migration> v1 = {{1, "CREATE TABLE t(a INTEGER);"}};
  ASSERT_TRUE(internal::Migrate(connection, v1).ok());
  EXPECT_EQ(*internal::ReadSchemaVersion(connection), 1);
  ASSERT_TRUE(connection.Exec("INSERT INTO t(a) VALUES (5)", "test").ok());
  ASSERT_TRUE(internal::Migrate(connection, v1).ok());  // nothing to do

  std::vector<internal::Migration> v2 = v1;
  v2.push_back({2, "ALTER TABLE t ADD COLUMN b INTEGER NOT NULL DEFAULT 7;"});
  ASSERT_TRUE(internal::Migrate(connection, v2).ok());
  EXPECT_EQ(*internal::ReadSchemaVersion(connection), 2);
  EXPECT_EQ(*connection.QueryText("SELECT a || ',' || b FROM t", "test"), "5,7");

  std::vector<internal::Migration> v3 = v2;
  v3.push_back({3, "CREATE TABLE u(x); SELECT no_such_column FROM t;"});
  EXPECT_FALSE(internal::Migrate(connection, v3).ok());
  EXPECT_EQ(*internal::ReadSchemaVersion(connection), 2);
  EXPECT_EQ(*connection.QueryText("SELECT COUNT(*) FROM sqlite_schema WHERE name = 'u'", "test"),
            "0");

  absl::Status newer = internal::Migrate(connection, v1);
  EXPECT_EQ(newer.code(), absl::StatusCode::kFailedPrecondition) << newer;

  const std::vector<internal::Migration> gap = {{1, "SELECT 1;"}, {3, "SELECT 1;"}};
  EXPECT_EQ(internal::Migrate(connection, gap).code(), absl::StatusCode::kInternal);
}

// ---------------------------------------------------------------------------------------------
// Maintenance and concurrency

TEST_F(SqliteStoreTest, IntegrityCheckIsOkAndFindsBrokenForeignKeys) {
  const int64_t model = CreateModel("tree");
  for (int i = 0; i < 5; ++i) Add(MakeView("mug", absl::StrCat("req-", i), 20, model));
  ASSERT_TRUE(store_->DeleteView(1).ok());
  absl::StatusOr<std::string> check = store_->IntegrityCheck();
  ASSERT_TRUE(check.ok()) << check.status();
  EXPECT_EQ(*check, "ok");

  {
    RawDb raw(path_);  // foreign_keys is off by default on a raw connection
    raw.Exec(
        "INSERT INTO features(view_id, feature_hash, width, height, keypoints, descriptors)"
        " VALUES (999, 1, 0, 0, X'', X'')");
  }
  check = store_->IntegrityCheck();
  ASSERT_TRUE(check.ok()) << check.status();
  EXPECT_NE(check->find("foreign key"), std::string::npos) << *check;
}

TEST_F(SqliteStoreTest, CheckpointEmptiesTheWal) {
  for (int i = 0; i < 10; ++i) Add(MakeView("mug", absl::StrCat("req-", i), 50));
  ASSERT_GT(fs::file_size(path_ + "-wal"), 0u);
  absl::Status status = store_->Checkpoint();
  ASSERT_TRUE(status.ok()) << status;
  EXPECT_EQ(fs::file_size(path_ + "-wal"), 0u);
  EXPECT_EQ(*store_->CountViews(), 10u);
}

TEST_F(SqliteStoreTest, BackupWhileAnotherThreadInserts) {
  const int64_t model = CreateModel("tree");
  ASSERT_TRUE(store_->ActivateModel(model, {}).ok());
  for (int i = 0; i < 20; ++i) Add(MakeView("mug", absl::StrCat("pre-", i), 100, model, i));

  std::atomic<bool> stop{false};
  std::atomic<int> inserted{0};
  absl::Status writer_status;
  std::thread writer([&] {
    for (int i = 0; i < 400 && !stop.load(); ++i) {
      absl::StatusOr<AddViewResult> added = store_->AddView(
          MakeView(i % 2 ? "cup" : "bowl", absl::StrCat("during-", i), 100, model, 1000 + i));
      if (!added.ok()) {
        writer_status = added.status();
        return;
      }
      inserted.fetch_add(1);
    }
  });
  while (inserted.load() < 10 && writer_status.ok()) std::this_thread::yield();
  const std::string backup_path = dir_.File("backup.db");
  absl::Status first = store_->Backup(backup_path);
  absl::Status second = store_->Backup(backup_path);  // replaces the first
  const int inserted_after_backup = inserted.load();
  stop = true;
  writer.join();
  ASSERT_TRUE(writer_status.ok()) << writer_status;
  ASSERT_TRUE(first.ok()) << first;
  ASSERT_TRUE(second.ok()) << second;
  EXPECT_FALSE(fs::exists(backup_path + ".partial"));

  absl::StatusOr<std::unique_ptr<Store>> copy = OpenSqliteStore(backup_path);
  ASSERT_TRUE(copy.ok()) << copy.status();
  absl::StatusOr<uint64_t> views = (*copy)->CountViews();
  ASSERT_TRUE(views.ok()) << views.status();
  EXPECT_GE(*views, 30u);
  EXPECT_LE(*views, 20u + static_cast<uint64_t>(inserted_after_backup));
  // A snapshot: every view it has comes with its words and features.
  uint64_t with_words = 0;
  ASSERT_TRUE((*copy)
                  ->ForEachWords(model,
                                 [&](const ViewRecord& v, std::vector<uint32_t>&& words) {
                                   ++with_words;
                                   EXPECT_EQ(words.size(), 100u) << v.id;
                                   return absl::OkStatus();
                                 })
                  .ok());
  EXPECT_EQ(with_words, *views);
  absl::StatusOr<std::vector<uint64_t>> no_features =
      (*copy)->ViewsWithoutFeatures(0xF00DF00DCAFEBEEFULL);
  ASSERT_TRUE(no_features.ok());
  EXPECT_TRUE(no_features->empty());
  EXPECT_EQ(*(*copy)->IntegrityCheck(), "ok");
  absl::StatusOr<std::optional<ModelRecord>> active = (*copy)->LoadActiveModel();
  ASSERT_TRUE(active.ok() && active->has_value());
  EXPECT_EQ((*active)->id, model);

  EXPECT_EQ(store_->Backup(path_).code(), absl::StatusCode::kInvalidArgument);
}

TEST_P(StoreTest, ConcurrentReadersAndWriters) {
  const int64_t model = CreateModel("tree");
  ASSERT_TRUE(store_->ActivateModel(model, {}).ok());
  constexpr int kWriters = 2;
  constexpr int kViewsPerWriter = 60;
  constexpr int kReaders = 4;  // more than the pool below: extra connections are opened
  OpenWithPool(2);

  std::atomic<int> writers_done{0};
  std::vector<absl::Status> errors(kWriters + kReaders);
  std::vector<std::thread> threads;
  for (int w = 0; w < kWriters; ++w) {
    threads.emplace_back([&, w] {
      for (int i = 0; i < kViewsPerWriter; ++i) {
        absl::StatusOr<AddViewResult> added =
            store_->AddView(MakeView(absl::StrCat("object-", i % 7), absl::StrCat("w", w, "-", i),
                                     50, model, static_cast<uint32_t>(w * 1000 + i)));
        if (!added.ok()) {
          errors[w] = added.status();
          break;
        }
      }
      writers_done.fetch_add(1);
    });
  }
  for (int r = 0; r < kReaders; ++r) {
    threads.emplace_back([&, r] {
      absl::Status& error = errors[kWriters + r];
      uint64_t last_count = 0;
      while (writers_done.load() < kWriters && error.ok()) {
        absl::StatusOr<uint64_t> before = store_->CountViews();
        uint64_t seen = 0;
        absl::Status walked =
            store_->ForEachWords(model, [&](const ViewRecord& v, std::vector<uint32_t>&& words) {
              ++seen;
              if (words.size() != 50) {
                return absl::InternalError(absl::StrCat("view ", v.id, " has ", words.size()));
              }
              return absl::OkStatus();
            });
        absl::StatusOr<uint64_t> after = store_->CountViews();
        absl::StatusOr<std::vector<ObjectRecord>> objects = store_->ListObjects();
        if (!before.ok())
          error = before.status();
        else if (!walked.ok())
          error = walked;
        else if (!after.ok())
          error = after.status();
        else if (!objects.ok())
          error = objects.status();
        else if (*before < last_count || seen < *before || *after < seen) {
          error = absl::InternalError(absl::StrCat("counts ", last_count, " ", *before, " ", seen,
                                                   " ", *after, " not monotonic"));
        }
        if (before.ok()) last_count = *before;
      }
    });
  }
  for (std::thread& t : threads) t.join();
  for (const absl::Status& e : errors) EXPECT_TRUE(e.ok()) << e;
  EXPECT_EQ(*store_->CountViews(), static_cast<uint64_t>(kWriters * kViewsPerWriter));
  EXPECT_EQ(*store_->CountObjects(), 7u);
  EXPECT_EQ(AllWords(model).size(), static_cast<size_t>(kWriters * kViewsPerWriter));
  EXPECT_EQ(*store_->IntegrityCheck(), "ok");
}

// Another process holding the write lock past busy_timeout: UNAVAILABLE, nothing changed, and
// reads go on meanwhile.
TEST_F(SqliteStoreTest, WriteLockHeldElsewhereIsUnavailable) {
  SqliteOptions options;
  options.busy_timeout_ms = 50;
  Open(options);
  Add(MakeView("mug", "req-1", 3));
  {
    RawDb other(path_);
    other.Exec("BEGIN IMMEDIATE");
    const auto start = std::chrono::steady_clock::now();
    absl::StatusOr<AddViewResult> added = store_->AddView(MakeView("cup", "req-2", 3));
    const double waited =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    EXPECT_EQ(added.status().code(), absl::StatusCode::kUnavailable) << added.status();
    EXPECT_NE(added.status().message().find("AddView"), std::string::npos) << added.status();
    // No server path: the message reaches callers.
    EXPECT_EQ(added.status().message().find(path_), std::string::npos) << added.status();
    EXPECT_NE(added.status().message().find("database is locked"), std::string::npos)
        << added.status();
    EXPECT_GE(waited, 0.04);
    EXPECT_EQ(*store_->CountViews(), 1u);
    other.Exec("COMMIT");
  }
  Add(MakeView("cup", "req-2", 3));
  EXPECT_EQ(*store_->CountViews(), 2u);
}

// A ForEach callback that reads the store again must not wait for its own connection.
TEST_P(StoreTest, CallbacksMayReadAndWriteTheStore) {
  OpenWithPool(1);
  const int64_t model = CreateModel("tree");
  for (int i = 0; i < 5; ++i) Add(MakeView("mug", absl::StrCat("req-", i), 4, model, i));
  int visited = 0;
  absl::Status status =
      store_->ForEachWords(model, [&](const ViewRecord& v, std::vector<uint32_t>&&) {
        absl::StatusOr<ViewRecord> again = store_->GetView(v.id);
        if (!again.ok()) return again.status();
        // A write during the walk: the walk's snapshot does not see it.
        absl::StatusOr<AddViewResult> added =
            store_->AddView(MakeView("cup", absl::StrCat("later-", v.id), 4, model));
        if (!added.ok()) return added.status();
        ++visited;
        return absl::OkStatus();
      });
  EXPECT_TRUE(status.ok()) << status;
  EXPECT_EQ(visited, 5);
  EXPECT_EQ(*store_->CountViews(), 10u);
}

// A small measurement for the log (the full one is bench/bench_storage.cc): ForEachWords over
// 500 views of 1500 words.
TEST_P(StoreTest, ForEachWordsThroughput) {
  const int64_t model = CreateModel("tree");
  constexpr int kViews = 500;
  constexpr int kWords = 1500;
  std::vector<Store::ViewWords> words;
  for (int i = 0; i < kViews; ++i) {
    const ViewRecord v = Add(MakeView("mug", absl::StrCat("req-", i), 0, 0, i));
    words.push_back({v.id, MakeWords(kWords, i)});
  }
  ASSERT_TRUE(store_->PutWords(model, words).ok());
  const auto start = std::chrono::steady_clock::now();
  uint64_t total = 0;
  ASSERT_TRUE(store_
                  ->ForEachWords(model,
                                 [&](const ViewRecord&, std::vector<uint32_t>&& w) {
                                   total += w.size();
                                   return absl::OkStatus();
                                 })
                  .ok());
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  EXPECT_EQ(total, static_cast<uint64_t>(kViews) * kWords);
  RecordProperty("for_each_words_views_per_second", static_cast<int>(kViews / seconds));
  std::printf("ForEachWords: %d views x %d words in %.1f ms (%.0f views/s)\n", kViews, kWords,
              1e3 * seconds, kViews / seconds);
}

// ---------------------------------------------------------------------------------------------
// PostgreSQL only

// A libpq connection of the test's own (to hold locks while the store works).
class RawPg {
 public:
  explicit RawPg(const std::string& uri) : conn_(PQconnectdb(uri.c_str())) {
    EXPECT_EQ(PQstatus(conn_), CONNECTION_OK) << PQerrorMessage(conn_);
  }
  ~RawPg() { PQfinish(conn_); }
  void Exec(const std::string& sql) {
    PGresult* r = PQexec(conn_, sql.c_str());
    EXPECT_TRUE(PQresultStatus(r) == PGRES_COMMAND_OK || PQresultStatus(r) == PGRES_TUPLES_OK)
        << sql << ": " << PQresultErrorMessage(r);
    PQclear(r);
  }

 private:
  PGconn* conn_;
};

TEST_F(PostgresStoreTest, BadOptionsAndUrisAreInvalidArguments) {
  PostgresOptions options;
  options.connections = 0;
  EXPECT_EQ(OpenPostgresStore(uri_, options).status().code(), absl::StatusCode::kInvalidArgument);
  options = {};
  options.lock_timeout_ms = 0;
  EXPECT_EQ(OpenPostgresStore(uri_, options).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(OpenPostgresStore("host=127.0.0.1").status().code(),
            absl::StatusCode::kInvalidArgument);
  // A password in the URI would show in process lists and logs: refused, and not echoed.
  const std::string with_password = absl::StrReplaceAll(uri_, {{"odu@", "odu:s3cret@"}});
  const absl::Status refused = OpenPostgresStore(with_password).status();
  EXPECT_EQ(refused.code(), absl::StatusCode::kInvalidArgument) << refused;
  EXPECT_NE(refused.message().find("PGPASSFILE"), absl::string_view::npos) << refused;
  EXPECT_EQ(refused.message().find("s3cret"), absl::string_view::npos) << refused;
  const absl::Status query_password = OpenPostgresStore(uri_ + "?password=s3cret").status();
  EXPECT_EQ(query_password.code(), absl::StatusCode::kInvalidArgument) << query_password;
  EXPECT_TRUE(IsPostgresUri("postgres://a@b/c"));
  EXPECT_FALSE(IsPostgresUri("/var/lib/odufinder/library.db"));
}

TEST_F(PostgresStoreTest, UnreachableServerIsUnavailable) {
  PostgresOptions options;
  options.connect_timeout_s = 2;
  // A port nothing listens on (the test server's port + 1 may be taken: try a few).
  const absl::Status refused =
      OpenPostgresStore("postgresql://odu@127.0.0.1:1/odu", options).status();
  EXPECT_EQ(refused.code(), absl::StatusCode::kUnavailable) << refused;
}

TEST_F(PostgresStoreTest, SchemaIsVersionedNewerAndForeignDatabasesAreRefused) {
  EXPECT_EQ(RawInt("SELECT version FROM schema_version"), PostgresSchemaVersion());
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM schema_version"), 1);
  store_.reset();
  RawExec("UPDATE schema_version SET version = 999");
  const absl::Status newer = OpenPostgresStore(uri_).status();
  EXPECT_EQ(newer.code(), absl::StatusCode::kFailedPrecondition) << newer;
  EXPECT_NE(newer.message().find("999"), absl::string_view::npos) << newer;
  EXPECT_EQ(RawInt("SELECT version FROM schema_version"), 999);  // left alone

  absl::StatusOr<std::string> foreign = Postgres().server->CreateDatabase();
  ASSERT_TRUE(foreign.ok()) << foreign.status();
  ASSERT_TRUE(
      Postgres()
          .server
          ->Query(foreign->substr(foreign->rfind('/') + 1), "CREATE TABLE customers(name TEXT)")
          .ok());
  const absl::Status not_ours = OpenPostgresStore(*foreign).status();
  EXPECT_EQ(not_ours.code(), absl::StatusCode::kFailedPrecondition) << not_ours;
  EXPECT_NE(not_ours.message().find("not an odufinder store"), absl::string_view::npos) << not_ours;
}

// Replicas starting together: the schema is created once, every opener succeeds.
TEST_F(PostgresStoreTest, ConcurrentOpensMigrateOnce) {
  absl::StatusOr<std::string> fresh = Postgres().server->CreateDatabase();
  ASSERT_TRUE(fresh.ok()) << fresh.status();
  constexpr int kOpeners = 6;
  std::vector<absl::Status> results(kOpeners);
  std::vector<std::thread> threads;
  for (int i = 0; i < kOpeners; ++i) {
    threads.emplace_back([&, i] { results[i] = OpenPostgresStore(*fresh).status(); });
  }
  for (std::thread& t : threads) t.join();
  for (const absl::Status& r : results) EXPECT_TRUE(r.ok()) << r;
  absl::StatusOr<std::string> rows = Postgres().server->Query(
      fresh->substr(fresh->rfind('/') + 1), "SELECT COUNT(*) FROM schema_version");
  ASSERT_TRUE(rows.ok()) << rows.status();
  EXPECT_EQ(*rows, "1");
}

// Another server holding the write lock past lock_timeout: UNAVAILABLE naming the call,
// nothing changed, reads go on meanwhile, and the write goes through once the lock is free.
TEST_F(PostgresStoreTest, WriteLockHeldElsewhereIsUnavailable) {
  PostgresOptions options;
  options.lock_timeout_ms = 100;
  OpenPostgres(options);
  Add(MakeView("mug", "req-1", 3));
  {
    RawPg other(uri_);
    other.Exec("BEGIN");
    other.Exec(absl::StrCat("SELECT pg_advisory_xact_lock(", internal::pg::kWriteLockKey, ")"));
    const auto start = std::chrono::steady_clock::now();
    absl::StatusOr<AddViewResult> added = store_->AddView(MakeView("cup", "req-2", 3));
    const double waited =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    EXPECT_EQ(added.status().code(), absl::StatusCode::kUnavailable) << added.status();
    EXPECT_NE(added.status().message().find("AddView"), std::string::npos) << added.status();
    EXPECT_EQ(added.status().message().find(uri_), std::string::npos) << added.status();
    EXPECT_GE(waited, 0.09);
    EXPECT_EQ(*store_->CountViews(), 1u);
    other.Exec("COMMIT");
  }
  Add(MakeView("cup", "req-2", 3));
  EXPECT_EQ(*store_->CountViews(), 2u);
}

// The database restarted under a running store: calls fail UNAVAILABLE (retryable) while it
// is down, and the next call after it is back reconnects; nothing acknowledged is lost.
TEST_F(PostgresStoreTest, DatabaseRestartIsUnavailableThenReconnects) {
  const ViewRecord before = Add(MakeView("mug", "req-1", 3));
  ASSERT_TRUE(Postgres().server->Stop().ok());
  const absl::StatusOr<uint64_t> down = store_->CountViews();
  EXPECT_EQ(down.status().code(), absl::StatusCode::kUnavailable) << down.status();
  const absl::Status add_down = store_->AddView(MakeView("cup", "req-2", 3)).status();
  EXPECT_EQ(add_down.code(), absl::StatusCode::kUnavailable) << add_down;
  const absl::Status started = Postgres().server->StartAgain();
  ASSERT_TRUE(started.ok()) << started;
  absl::StatusOr<uint64_t> up = store_->CountViews();
  ASSERT_TRUE(up.ok()) << up.status();
  EXPECT_EQ(*up, 1u);
  EXPECT_TRUE(store_->GetView(before.id).ok());
  // The client retries with the same request id: added once.
  Add(MakeView("cup", "req-2", 3));
  absl::StatusOr<AddViewResult> again = store_->AddView(MakeView("cup", "req-2", 3));
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_TRUE(again->duplicate);
  EXPECT_EQ(*store_->CountViews(), 2u);
}

// Text PostgreSQL cannot store (SQLite keeps any bytes; the service checks UTF-8 first).
TEST_F(PostgresStoreTest, TextThatIsNotUtf8IsInvalidArgument) {
  const absl::Status bad = store_->AddView(MakeView("mug\xff", "req-1", 3)).status();
  EXPECT_EQ(bad.code(), absl::StatusCode::kInvalidArgument) << bad;
  EXPECT_EQ(*store_->CountViews(), 0u);
  Add(MakeView("mug", "req-1", 3));
}

// Idle pooled connections that the restart closed are noticed when taken, not used: the first
// calls after the database is back succeed although none was made while it was down.
TEST_F(PostgresStoreTest, IdleConnectionsClosedByARestartAreNotUsed) {
  Add(MakeView("mug", "req-1", 3));
  // Several idle connections in the pool: readers at once.
  std::vector<std::thread> readers;
  for (int i = 0; i < 4; ++i) {
    readers.emplace_back([&] {
      for (int k = 0; k < 20; ++k) EXPECT_TRUE(store_->CountViews().ok());
    });
  }
  for (std::thread& t : readers) t.join();
  ASSERT_TRUE(Postgres().server->Stop().ok());
  ASSERT_TRUE(Postgres().server->StartAgain().ok());
  for (int i = 0; i < 6; ++i) {
    absl::StatusOr<uint64_t> n = store_->CountViews();
    ASSERT_TRUE(n.ok()) << "call " << i << " after the restart: " << n.status();
    EXPECT_EQ(*n, 1u);
  }
  Add(MakeView("cup", "req-2", 3));
}

// The change log: one row per change a replica must apply, in commit order.
TEST_F(PostgresStoreTest, ChangeLogRecordsEveryChangeInOrder) {
  const int64_t model = CreateModel("tree");
  const ViewRecord a = Add(MakeView("mug", "req-1", 3, model, 1));
  const ViewRecord b = Add(MakeView("mug", "req-2", 3, model, 2));
  const ViewRecord c = Add(MakeView("cup", "req-3", 3, model, 3));
  ASSERT_TRUE(store_->ActivateModel(model, {}).ok());
  ASSERT_TRUE(store_->DeleteView(c.id).ok());
  ASSERT_TRUE(store_->DeleteObject("mug").ok());
  ASSERT_TRUE(store_->AddView(MakeView("mug", "req-1", 3, model, 1)).ok());  // a new view
  absl::StatusOr<std::string> log = Postgres().server->Query(
      dbname_,
      "SELECT string_agg(kind || ':' || COALESCE(view_id, 0) || ':' || COALESCE(model_id, 0),"
      " ',' ORDER BY seq) FROM changes");
  ASSERT_TRUE(log.ok()) << log.status();
  EXPECT_EQ(*log, absl::StrCat("view_added:", a.id, ":", model, ",view_added:", b.id, ":", model,
                               ",view_added:", c.id, ":", model, ",model_activated:0:", model,
                               ",view_deleted:", c.id, ":0,view_deleted:", a.id,
                               ":0,view_deleted:", b.id, ":0,view_added:", c.id + 1, ":", model));
  // A refused write logs nothing.
  EXPECT_FALSE(store_->DeleteView(c.id).ok());
  EXPECT_EQ(RawInt("SELECT COUNT(*) FROM changes"), 8);

  // Read back through the Store interface, in pages.
  absl::StatusOr<int64_t> last = store_->LastChange();
  ASSERT_TRUE(last.ok()) << last.status();
  absl::StatusOr<std::vector<Change>> all = store_->ChangesAfter(0, 100);
  ASSERT_TRUE(all.ok()) << all.status();
  ASSERT_EQ(all->size(), 8u);
  EXPECT_EQ(all->back().seq, *last);
  EXPECT_EQ((*all)[0].kind, Change::Kind::kViewAdded);
  EXPECT_EQ((*all)[0].view_id, a.id);
  EXPECT_EQ((*all)[0].model_id, model);
  EXPECT_EQ((*all)[3].kind, Change::Kind::kModelActivated);
  EXPECT_EQ((*all)[3].model_id, model);
  EXPECT_EQ((*all)[4].kind, Change::Kind::kViewDeleted);
  EXPECT_EQ((*all)[4].view_id, c.id);
  absl::StatusOr<std::vector<Change>> page = store_->ChangesAfter((*all)[2].seq, 2);
  ASSERT_TRUE(page.ok()) << page.status();
  ASSERT_EQ(page->size(), 2u);
  EXPECT_EQ((*page)[0].seq, (*all)[3].seq);
  EXPECT_TRUE(store_->ChangesAfter(*last, 10)->empty());
  EXPECT_EQ(store_->ChangesAfter(0, 0).status().code(), absl::StatusCode::kInvalidArgument);
  // Trimmed past what a replica has seen: it must reload.
  RawExec(absl::StrCat("UPDATE changes_trimmed SET upto = ", (*all)[1].seq));
  const absl::Status gone = store_->ChangesAfter((*all)[0].seq, 10).status();
  EXPECT_EQ(gone.code(), absl::StatusCode::kOutOfRange) << gone;
  EXPECT_TRUE(store_->ChangesAfter((*all)[1].seq, 10).ok());
}

// LISTEN/NOTIFY wakes a waiting replica as soon as another commits; without a change the wait
// lasts its timeout.
TEST_F(PostgresStoreTest, WaitForChangeWakesOnACommitElsewhere) {
  ASSERT_TRUE(store_->WaitForChange(10).ok());  // sets up the listener
  const auto t0 = std::chrono::steady_clock::now();
  ASSERT_TRUE(store_->WaitForChange(300).ok());
  const double idle = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  EXPECT_GE(idle, 0.25);
  absl::StatusOr<std::unique_ptr<Store>> other = OpenPostgresStore(uri_);
  ASSERT_TRUE(other.ok()) << other.status();
  std::thread writer([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
    EXPECT_TRUE((*other)->AddView(MakeView("mug", "req-1", 3)).ok());
  });
  const auto t1 = std::chrono::steady_clock::now();
  ASSERT_TRUE(store_->WaitForChange(10000).ok());
  const double woken = std::chrono::duration<double>(std::chrono::steady_clock::now() - t1).count();
  writer.join();
  EXPECT_LT(woken, 5.0);
  EXPECT_EQ(store_->ChangesAfter(0, 10)->size(), 1u);
}

// One retrain fleet-wide: the lease names its holder, lapses when not renewed, and the next
// holder learns whose lapsed.
TEST_F(PostgresStoreTest, RetrainLeaseIsExclusiveAndLapses) {
  absl::StatusOr<std::unique_ptr<Store>> other = OpenPostgresStore(uri_);
  ASSERT_TRUE(other.ok()) << other.status();
  std::optional<RetrainLease> lapsed;
  ASSERT_TRUE(store_->AcquireRetrainLease("a:1 retrain 1", 60000, &lapsed).ok());
  EXPECT_FALSE(lapsed.has_value());
  const absl::Status busy = (*other)->AcquireRetrainLease("b:2 retrain 1", 60000, &lapsed);
  EXPECT_EQ(busy.code(), absl::StatusCode::kFailedPrecondition) << busy;
  EXPECT_NE(busy.message().find("a:1 retrain 1"), absl::string_view::npos) << busy;
  EXPECT_TRUE(store_->RenewRetrainLease("a:1 retrain 1", 60000).ok());
  EXPECT_EQ((*other)->RenewRetrainLease("b:2 retrain 1", 60000).code(),
            absl::StatusCode::kFailedPrecondition);
  ASSERT_TRUE(store_->ReleaseRetrainLease("a:1 retrain 1").ok());
  ASSERT_TRUE((*other)->AcquireRetrainLease("b:2 retrain 1", 100, &lapsed).ok());
  EXPECT_FALSE(lapsed.has_value());  // released, not lapsed
  // b dies: its lease lapses, c takes it and hears of b; b's renewal then fails.
  std::this_thread::sleep_for(std::chrono::milliseconds(250));
  ASSERT_TRUE(store_->AcquireRetrainLease("c:3 retrain 1", 60000, &lapsed).ok());
  ASSERT_TRUE(lapsed.has_value());
  EXPECT_EQ(lapsed->owner, "b:2 retrain 1");
  EXPECT_EQ((*other)->RenewRetrainLease("b:2 retrain 1", 60000).code(),
            absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(store_->AcquireRetrainLease("x", 0, nullptr).code(),
            absl::StatusCode::kInvalidArgument);
}

TEST_F(SqliteStoreTest, HasNoChangeLog) {
  EXPECT_EQ(store_->LastChange().status().code(), absl::StatusCode::kUnimplemented);
  EXPECT_EQ(store_->ChangesAfter(0, 10).status().code(), absl::StatusCode::kUnimplemented);
  EXPECT_EQ(store_->WaitForChange(10).code(), absl::StatusCode::kUnimplemented);
}

TEST_F(PostgresStoreTest, IntegrityCheckFindsWhatTheBlobsNoLongerMean) {
  const int64_t model = CreateModel("tree");
  const ViewRecord v = Add(MakeView("mug", "req-1", 5, model));
  ASSERT_TRUE(store_->ProbeWrite().ok());
  EXPECT_EQ(*store_->IntegrityCheck(), "ok");
  RawExec("UPDATE models SET tree = '\\x0011'::bytea");
  RawExec("UPDATE features SET descriptors = '\\x00'::bytea");
  absl::StatusOr<std::string> check = store_->IntegrityCheck();
  ASSERT_TRUE(check.ok()) << check.status();
  EXPECT_NE(check->find(absl::StrCat("model ", model, ": tree does not match")), std::string::npos)
      << *check;
  EXPECT_NE(check->find(absl::StrCat("view ", v.id, ": features")), std::string::npos) << *check;
}

// Backup is pg_dump's custom format: restored into an empty database, it is the library.
TEST_F(PostgresStoreTest, BackupIsAPgDumpThatRestores) {
  const int64_t model = CreateModel("tree");
  ASSERT_TRUE(store_->ActivateModel(model, {}).ok());
  for (int i = 0; i < 10; ++i) Add(MakeView("mug", absl::StrCat("req-", i), 20, model, i));
  const std::string path = dir_.File("library.pgdump");
  absl::Status backup = store_->Backup(path);
  ASSERT_TRUE(backup.ok()) << backup;
  EXPECT_FALSE(fs::exists(path + ".partial"));
  ASSERT_GT(fs::file_size(path), 0u);

  absl::StatusOr<std::string> target = Postgres().server->CreateDatabase();
  ASSERT_TRUE(target.ok()) << target.status();
  const char* bin = std::getenv("ODU_PG_BIN");
  const std::string restore =
      absl::StrCat(bin != nullptr ? bin : "/usr/lib/postgresql/15/bin", "/pg_restore --no-owner",
                   " --dbname='", *target, "' '", path, "'");
  ASSERT_EQ(std::system(restore.c_str()), 0) << restore;
  absl::StatusOr<std::unique_ptr<Store>> copy = OpenPostgresStore(*target);
  ASSERT_TRUE(copy.ok()) << copy.status();
  EXPECT_EQ(*(*copy)->CountViews(), 10u);
  absl::StatusOr<std::optional<ModelRecord>> active = (*copy)->LoadActiveModel();
  ASSERT_TRUE(active.ok() && active->has_value()) << active.status();
  EXPECT_EQ((*active)->id, model);
  EXPECT_EQ(*(*copy)->IntegrityCheck(), "ok");
  // Ids go on where the original's did (the identity sequences are in the dump).
  absl::StatusOr<AddViewResult> next = (*copy)->AddView(MakeView("cup", "req-new", 3));
  ASSERT_TRUE(next.ok()) << next.status();
  EXPECT_EQ(next->view.id, 11u);

  PostgresOptions options;
  options.pg_dump = "/nonexistent/pg_dump";
  OpenPostgres(options);
  EXPECT_EQ(store_->Backup(path).code(), absl::StatusCode::kFailedPrecondition);
}

}  // namespace
}  // namespace odu::storage
