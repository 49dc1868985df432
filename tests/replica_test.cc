// Replicas (issue 14): three real odufinder-server processes on one real PostgreSQL 15
// (odu_pg_testing), driven over gRPC. What a robot fleet relies on: an AddView acknowledged by
// any replica is found by the next Recognize there and on every other replica within a second;
// deletes likewise; a retrain anywhere is served by all; one retrain at a time fleet-wide, and a
// replica killed mid-retrain does not block the others past its lease; the database restarted
// under them costs AddView an UNAVAILABLE (retried with the same request id), never Recognize.
// Skips with the reason when PostgreSQL cannot start here.
#include <gtest/gtest.h>

#include <chrono>
#include <cstdio>
#include <memory>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <thread>
#include <vector>

#include "channel_target.h"
#include "odu/client/client.h"
#include "odu/storage/pg_test_server.h"
#include "server_harness.h"
#include "test_support.h"

namespace odu::testing {
namespace {

using namespace std::chrono_literals;
namespace v1 = odufinder::v1;
using Clock = std::chrono::steady_clock;

double SecondsSince(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

std::string Jpeg(const cv::Mat& image, int quality) {
  std::vector<uint8_t> buf;
  cv::imencode(".jpg", image, buf, {cv::IMWRITE_JPEG_QUALITY, quality});
  return std::string(buf.begin(), buf.end());
}

std::string Stem(const std::string& name) { return name.substr(0, name.find('.')); }

struct Sample {
  std::string label;
  std::string jpeg;   // the view
  std::string query;  // a warped photo of it
};

Sample MakeSample(const std::string& name, uint64_t seed) {
  const cv::Mat image = LoadSample(name);
  return {Stem(name), Jpeg(image, 95), Jpeg(RandomWarp(image, seed), 90)};
}

grpc::Status AddView(ServerProcess& s, const Sample& sample, const std::string& request_id,
                     v1::AddViewResponse* resp = nullptr) {
  v1::AddViewRequest req;
  req.set_label(sample.label);
  req.set_image(sample.jpeg);
  req.set_request_id(request_id);
  v1::AddViewResponse ignored;
  return s.stub().AddView(ContextWithTimeout(60s).get(), req, resp ? resp : &ignored);
}

// The first detection's label ("" for none) and the model version of a Recognize.
struct Answer {
  grpc::Status status;
  std::string label;
  int64_t version = 0;
};
Answer Recognize(ServerProcess& s, const std::string& image) {
  v1::RecognizeRequest req;
  req.set_image(image);
  v1::RecognizeResponse resp;
  Answer a;
  a.status = s.stub().Recognize(ContextWithTimeout(60s).get(), req, &resp);
  if (resp.detections_size() > 0 && resp.detections(0).accepted()) {
    a.label = resp.detections(0).label();
  }
  a.version = resp.model_version();
  return a;
}

struct RetrainRun {
  grpc::Status status;
  std::vector<v1::RetrainProgress> progress;
};
RetrainRun Retrain(ServerProcess& s) {
  RetrainRun run;
  auto ctx = ContextWithTimeout(600s);
  auto reader = s.stub().Retrain(ctx.get(), v1::RetrainRequest());
  v1::RetrainProgress p;
  while (reader->Read(&p)) run.progress.push_back(p);
  run.status = reader->Finish();
  return run;
}

// Polls `s` until `done(answer)`; the seconds it took, or -1 after `timeout_s`.
double SecondsUntil(ServerProcess& s, const std::string& query,
                    const std::function<bool(const Answer&)>& done, double timeout_s = 20) {
  const Clock::time_point t0 = Clock::now();
  while (SecondsSince(t0) < timeout_s) {
    const Answer a = Recognize(s, query);
    if (a.status.ok() && done(a)) return SecondsSince(t0);
    std::this_thread::sleep_for(20ms);
  }
  return -1;
}

class Replicas : public ::testing::Test {
 protected:
  void SetUp() override {
    absl::StatusOr<std::unique_ptr<storage::PostgresTestServer>> pg =
        storage::PostgresTestServer::Start();
    if (!pg.ok()) GTEST_SKIP() << "PostgreSQL cannot start here: " << pg.status();
    pg_ = *std::move(pg);
    absl::StatusOr<std::string> uri = pg_->CreateDatabase();
    ASSERT_TRUE(uri.ok()) << uri.status();
    uri_ = *uri;
    const std::vector<std::string>& names = SampleCatalog();
    for (size_t i = 0; i + 1 < names.size(); ++i) catalog_.push_back(MakeSample(names[i], 100 + i));
    extra_ = MakeSample(names.back(), 999);  // added during the tests
  }

  std::unique_ptr<ServerProcess> StartReplica(const std::string& name,
                                              std::vector<std::string> extra = {}) {
    ServerOptions o;
    o.db = uri_;
    o.extra_args = {"--replica-name", name, "--follow-poll-ms", "200"};
    o.extra_args.insert(o.extra_args.end(), extra.begin(), extra.end());
    auto s = std::make_unique<ServerProcess>(o);
    EXPECT_TRUE(s->Start());
    return s;
  }

  // Replica `a` gets the catalog and a model.
  void Seed(ServerProcess& a) {
    for (size_t i = 0; i < catalog_.size(); ++i) {
      const grpc::Status st = AddView(a, catalog_[i], "seed-" + std::to_string(i));
      ASSERT_TRUE(st.ok()) << st.error_message();
    }
    const RetrainRun run = Retrain(a);
    ASSERT_TRUE(run.status.ok()) << run.status.error_message();
  }

  std::unique_ptr<storage::PostgresTestServer> pg_;
  std::string uri_;
  std::vector<Sample> catalog_;
  Sample extra_;
};

TEST_F(Replicas, ViewsDeletesAndRetrainsReachEveryReplica) {
  auto a = StartReplica("a");
  ASSERT_NO_FATAL_FAILURE(Seed(*a));
  auto b = StartReplica("b");
  auto c = StartReplica("c");
  ASSERT_TRUE(a->running() && b->running() && c->running());
  std::vector<ServerProcess*> all = {a.get(), b.get(), c.get()};
  const int64_t v1 = Recognize(*a, catalog_[0].query).version;
  ASSERT_GT(v1, 0);
  for (ServerProcess* s : all) {
    const Answer ans = Recognize(*s, catalog_[0].query);
    ASSERT_TRUE(ans.status.ok()) << ans.status.error_message();
    EXPECT_EQ(ans.version, v1);
    EXPECT_EQ(ans.label, catalog_[0].label);
  }
  ASSERT_EQ(Recognize(*b, extra_.query).label, "");  // not in the library yet

  // Added on b: b finds it at once (read your writes), a and c within a second.
  ASSERT_TRUE(AddView(*b, extra_, "extra-1").ok());
  EXPECT_EQ(Recognize(*b, extra_.query).label, extra_.label);
  for (ServerProcess* s : {a.get(), c.get()}) {
    const double seen = SecondsUntil(*s, extra_.query,
                                     [&](const Answer& ans) { return ans.label == extra_.label; });
    std::printf("view added on b found on another replica after %.3f s\n", seen);
    EXPECT_GE(seen, 0) << "never found";
    EXPECT_LT(seen, 2.0);  // the target is 1 s; the bound leaves room for a loaded machine
  }

  // Deleted on c: gone everywhere.
  {
    v1::DeleteObjectRequest req;
    req.set_label(extra_.label);
    v1::DeleteObjectResponse resp;
    const grpc::Status st = c->stub().DeleteObject(ContextWithTimeout(30s).get(), req, &resp);
    ASSERT_TRUE(st.ok()) << st.error_message();
    EXPECT_EQ(resp.views_deleted(), 1u);
  }
  EXPECT_EQ(Recognize(*c, extra_.query).label, "");
  for (ServerProcess* s : {a.get(), b.get()}) {
    const double gone =
        SecondsUntil(*s, extra_.query, [&](const Answer& ans) { return ans.label.empty(); });
    std::printf("object deleted on c gone on another replica after %.3f s\n", gone);
    EXPECT_GE(gone, 0) << "still found";
    EXPECT_LT(gone, 2.0);
  }

  // A retrain on c: every replica serves the new model, and still knows the catalog.
  ASSERT_TRUE(AddView(*a, extra_, "extra-2").ok());
  const Clock::time_point t0 = Clock::now();
  const RetrainRun run = Retrain(*c);
  ASSERT_TRUE(run.status.ok()) << run.status.error_message();
  const int64_t v2 = run.progress.back().model().version();
  EXPECT_GT(v2, v1);
  for (ServerProcess* s : all) {
    const double swapped =
        SecondsUntil(*s, catalog_[1].query, [&](const Answer& ans) { return ans.version == v2; });
    std::printf("model %lld served after %.3f s from the retrain's start\n",
                static_cast<long long>(v2), SecondsSince(t0));
    EXPECT_GE(swapped, 0) << "model " << v2 << " never served";
    const Answer ans = Recognize(*s, catalog_[1].query);
    EXPECT_EQ(ans.label, catalog_[1].label);
    EXPECT_EQ(Recognize(*s, extra_.query).label, extra_.label);
  }
}

// One retrain fleet-wide, also between two servers of one name; a replica killed mid-retrain
// holds the lease until it lapses, then another replica's retrain runs and deletes the
// unfinished model.
TEST_F(Replicas, OneRetrainAtATimeAndAKilledReplicasLeaseLapses) {
  auto a = StartReplica("a", {"--retrain-lease-seconds", "3", "--calibration-queries", "3000"});
  for (size_t i = 0; i < catalog_.size(); ++i) {
    ASSERT_TRUE(AddView(*a, catalog_[i], "seed-" + std::to_string(i)).ok());
  }
  // The same name on purpose (a misconfigured fleet, or a restarted server): the lease still
  // tells the two processes apart.
  auto b = StartReplica("a", {"--retrain-lease-seconds", "3"});
  // a's retrain runs long (3000 calibration queries); b's Retrain names it.
  auto ctx = ContextWithTimeout(600s);
  auto reader = a->stub().Retrain(ctx.get(), v1::RetrainRequest());
  v1::RetrainProgress p;
  bool calibrating = false;
  while (reader->Read(&p)) {
    if (p.phase() == "calibration") {
      calibrating = true;
      break;
    }
  }
  ASSERT_TRUE(calibrating);
  const RetrainRun refused = Retrain(*b);
  EXPECT_EQ(refused.status.error_code(), grpc::StatusCode::FAILED_PRECONDITION)
      << refused.status.error_message();
  EXPECT_NE(refused.status.error_message().find("a retrain 1"), std::string::npos)
      << refused.status.error_message();

  a->Kill();  // mid-retrain: its lease is never released
  ctx->TryCancel();
  const Clock::time_point killed = Clock::now();
  RetrainRun run;
  double waited = -1;
  while (SecondsSince(killed) < 30) {
    const double issued = SecondsSince(killed);
    run = Retrain(*b);
    if (run.status.error_code() != grpc::StatusCode::FAILED_PRECONDITION) {
      waited = issued;
      break;
    }
    std::this_thread::sleep_for(200ms);
  }
  std::printf("retrain on b started %.2f s after a was killed (lease 3 s)\n", waited);
  ASSERT_TRUE(run.status.ok()) << run.status.error_message();
  EXPECT_GE(waited, 1.0);  // not before the lease could lapse
  const std::string log = b->Log();
  EXPECT_NE(log.find("retrain a retrain 1 ["), std::string::npos) << "no lapsed retrain of a";
  EXPECT_NE(log.find("] lapsed without finishing"), std::string::npos);
  EXPECT_EQ(Recognize(*b, catalog_[2].query).label, catalog_[2].label);
  // Only b's model is left (a's unfinished one was deleted).
  absl::StatusOr<std::string> models =
      pg_->Query(uri_.substr(uri_.rfind('/') + 1), "SELECT COUNT(*) FROM models");
  ASSERT_TRUE(models.ok()) << models.status();
  EXPECT_EQ(*models, "1");
}

// The database restarted under two replicas: Recognize goes on from memory, AddView answers
// UNAVAILABLE while it is down and succeeds (once) when retried with its request id, and the
// other replica catches up.
TEST_F(Replicas, DatabaseRestartCostsAddViewARetryAndRecognizeNothing) {
  auto a = StartReplica("a");
  ASSERT_NO_FATAL_FAILURE(Seed(*a));
  auto b = StartReplica("b");
  // Warm: the views verified below are in the feature caches.
  ASSERT_EQ(Recognize(*a, catalog_[3].query).label, catalog_[3].label);
  ASSERT_EQ(Recognize(*b, catalog_[3].query).label, catalog_[3].label);

  ASSERT_TRUE(pg_->Stop().ok());
  for (ServerProcess* s : {a.get(), b.get()}) {
    const Answer ans = Recognize(*s, catalog_[3].query);
    EXPECT_TRUE(ans.status.ok()) << ans.status.error_message();
    EXPECT_EQ(ans.label, catalog_[3].label);
  }
  const grpc::Status down = AddView(*a, extra_, "extra-1");
  EXPECT_EQ(down.error_code(), grpc::StatusCode::UNAVAILABLE) << down.error_message();

  ASSERT_TRUE(pg_->StartAgain().ok());
  v1::AddViewResponse first;
  v1::AddViewResponse again;
  grpc::Status added;
  for (int i = 0; i < 50; ++i) {  // the pool reconnects at the next call
    added = AddView(*a, extra_, "extra-1", &first);
    if (added.ok()) break;
    std::this_thread::sleep_for(100ms);
  }
  ASSERT_TRUE(added.ok()) << added.error_message();
  ASSERT_TRUE(AddView(*a, extra_, "extra-1", &again).ok());
  EXPECT_TRUE(again.duplicate());
  EXPECT_EQ(again.view_id(), first.view_id());
  const double seen =
      SecondsUntil(*b, extra_.query, [&](const Answer& ans) { return ans.label == extra_.label; });
  EXPECT_GE(seen, 0) << "b never caught up";
  absl::StatusOr<std::string> views =
      pg_->Query(uri_.substr(uri_.rfind('/') + 1), "SELECT COUNT(*) FROM views");
  ASSERT_TRUE(views.ok()) << views.status();
  EXPECT_EQ(*views, std::to_string(catalog_.size() + 1));
}

// A robot's client given both replicas spreads its calls over them and, when one dies, goes on
// with the other without a failed call.
TEST_F(Replicas, ClientWithSeveralAddressesMovesOnWhenAReplicaDies) {
  auto a = StartReplica("a");
  ASSERT_NO_FATAL_FAILURE(Seed(*a));
  auto b = StartReplica("b");
  client::ClientOptions o;
  o.address = "127.0.0.1:" + std::to_string(a->port()) + ",localhost:" + std::to_string(b->port());
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok()) << c.status();
  auto count_calls = [](const ServerProcess& s) {
    const std::string log = s.Log();
    size_t n = 0;
    for (size_t at = log.find("Recognize"); at != std::string::npos;
         at = log.find("Recognize", at + 1)) {
      ++n;
    }
    return n;
  };
  const size_t a0 = count_calls(*a);
  const size_t b0 = count_calls(*b);
  for (int i = 0; i < 8; ++i) {
    absl::StatusOr<client::Recognition> r = (*c)->Recognize(catalog_[i % 4].query);
    ASSERT_TRUE(r.ok()) << r.status();
    ASSERT_FALSE(r->detections.empty());
    EXPECT_EQ(r->detections[0].label, catalog_[i % 4].label);
  }
  EXPECT_GT(count_calls(*a), a0) << "no call reached a";
  EXPECT_GT(count_calls(*b), b0) << "no call reached b";
  a->Kill();
  for (int i = 0; i < 8; ++i) {
    absl::StatusOr<client::Recognition> r = (*c)->Recognize(catalog_[i % 4].query);
    ASSERT_TRUE(r.ok()) << "call " << i << " after a died: " << r.status();
    EXPECT_EQ(r->detections[0].label, catalog_[i % 4].label);
  }
}

TEST(ChannelTarget, ListsBecomeStaticTargetsAndBadEntriesAreRefused) {
  EXPECT_EQ(*client::internal::ChannelTarget("db.example:50051"), "db.example:50051");
  EXPECT_EQ(*client::internal::ChannelTarget("dns:///odufinder:50051"), "dns:///odufinder:50051");
  EXPECT_EQ(*client::internal::ChannelTarget("10.0.0.1:1,10.0.0.2:2"),
            "ipv4:10.0.0.1:1,10.0.0.2:2");
  EXPECT_EQ(*client::internal::ChannelTarget("[::1]:1,[::2]:2"), "ipv6:[::1]:1,[::2]:2");
  EXPECT_EQ(*client::internal::ChannelTarget("localhost:7,10.0.0.2:2"),
            "ipv4:127.0.0.1:7,10.0.0.2:2");
  // A host without a port is on odufinder's port, 50051 (gRPC alone would dial 443).
  EXPECT_EQ(*client::internal::ChannelTarget("robot-hub"), "robot-hub:50051");
  EXPECT_EQ(*client::internal::ChannelTarget("[::1]"), "[::1]:50051");
  EXPECT_EQ(*client::internal::ChannelTarget("::1"), "[::1]:50051");
  EXPECT_EQ(*client::internal::ChannelTarget("unix:/run/odufinder.sock"),
            "unix:/run/odufinder.sock");
  EXPECT_EQ(*client::internal::ChannelTarget("10.0.0.1,10.0.0.2:2"),
            "ipv4:10.0.0.1:50051,10.0.0.2:2");
  for (const char* bad : {"10.0.0.1:1,dns:///x:2", "10.0.0.1:1,[::1]:2"}) {
    absl::StatusOr<std::string> t = client::internal::ChannelTarget(bad);
    EXPECT_EQ(t.status().code(), absl::StatusCode::kInvalidArgument) << bad << ": " << t.status();
  }
}

}  // namespace
}  // namespace odu::testing
