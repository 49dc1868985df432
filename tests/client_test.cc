// The robot client library (client/include/odu/client/*.h) against a real odufinder-server:
// the API end to end, automatic request ids, retries on UNAVAILABLE, learning an object in
// hand, and several robot processes sharing one library.
#include "odu/client/client.h"

#include <arpa/inet.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <latch>
#include <mutex>
#include <opencv2/imgcodecs.hpp>
#include <set>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include "odu/client/learn.h"
#include "server_harness.h"
#include "test_support.h"

namespace odu::testing {
namespace {
using Clock = std::chrono::steady_clock;
using namespace std::chrono_literals;

std::string Jpeg(const cv::Mat& img) {
  std::vector<uint8_t> buf;
  cv::imencode(".jpg", img, buf, {cv::IMWRITE_JPEG_QUALITY, 95});
  return std::string(buf.begin(), buf.end());
}

std::string Stem(const std::string& name) { return name.substr(0, name.find('.')); }

std::unique_ptr<client::Client> Connect(const ServerProcess& s, int attempts = 4) {
  client::ClientOptions o;
  o.address = "127.0.0.1:" + std::to_string(s.port());
  o.deadline_s = 60;
  o.max_attempts = attempts;
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(o);
  EXPECT_TRUE(c.ok()) << c.status();
  return c.ok() ? *std::move(c) : nullptr;
}

// A server with the first six sample images as a trained library, through the client.
std::unique_ptr<ServerProcess> TrainedServer(std::unique_ptr<client::Client>* c) {
  auto server = std::make_unique<ServerProcess>();
  if (!server->Start()) return nullptr;
  *c = Connect(*server);
  for (size_t i = 0; i < 6; ++i) {
    const std::string& name = SampleCatalog()[i];
    absl::StatusOr<client::AddViewResult> r = (*c)->AddView(Stem(name), Jpeg(LoadSample(name)));
    EXPECT_TRUE(r.ok()) << r.status();
  }
  std::vector<std::string> phases;
  absl::StatusOr<client::ModelStats> m =
      (*c)->Retrain({}, [&](const client::RetrainProgress& p) { phases.push_back(p.phase); });
  EXPECT_TRUE(m.ok()) << m.status();
  if (!m.ok()) return nullptr;
  EXPECT_EQ(m->views, 6u);
  EXPECT_FALSE(phases.empty());
  return server;
}

TEST(ClientTest, OptionsAreValidated) {
  client::ClientOptions o;
  o.address = "";
  EXPECT_EQ(client::Client::Connect(o).status().code(), absl::StatusCode::kInvalidArgument);
  o.address = "localhost:1";
  o.max_attempts = 0;
  EXPECT_EQ(client::Client::Connect(o).status().code(), absl::StatusCode::kInvalidArgument);
  o.max_attempts = 3;
  o.deadline_s = -1;
  EXPECT_EQ(client::Client::Connect(o).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(ClientTest, RequestIdsAreUuidV4AndDistinct) {
  std::set<std::string> ids;
  for (int i = 0; i < 1000; ++i) {
    const std::string id = client::NewRequestId();
    ASSERT_EQ(id.size(), 36u);
    EXPECT_EQ(id[14], '4');
    EXPECT_TRUE(id[19] == '8' || id[19] == '9' || id[19] == 'a' || id[19] == 'b') << id;
    ids.insert(id);
  }
  EXPECT_EQ(ids.size(), 1000u);
}

// Retries give up within the deadline and say which address failed.
TEST(ClientTest, UnreachableServerIsUnavailableAfterBackoff) {
  client::ClientOptions o;
  o.address = "127.0.0.1:1";  // nothing listens on port 1
  o.deadline_s = 5;
  o.max_attempts = 3;
  o.initial_backoff_s = 0.1;
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok());
  const auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<client::Recognition> r = (*c)->Recognize(Jpeg(LoadSample("box.png")));
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_NE(r.status().message().find("127.0.0.1:1"), std::string::npos) << r.status();
  EXPECT_GE(s, 0.2);  // two backoffs of ~0.1 and ~0.2 s
  EXPECT_LT(s, 5.5);

  // A frame's images: once the link is down, the ones not sent yet are not sent (the frame
  // fails in about one image's time, not in one per image), and each says so.
  const std::string jpeg = Jpeg(LoadSample("box.png"));
  const std::vector<std::string_view> frame(6, jpeg);
  absl::StatusOr<std::vector<absl::StatusOr<client::Recognition>>> all =
      (*c)->RecognizeAll(frame, {}, 2);
  ASSERT_TRUE(all.ok()) << all.status();
  ASSERT_EQ(all->size(), frame.size());
  int not_sent = 0;
  for (const absl::StatusOr<client::Recognition>& one : *all) {
    EXPECT_EQ(one.status().code(), absl::StatusCode::kUnavailable) << one.status();
    not_sent += one.status().message().find("not sent") != std::string::npos;
  }
  EXPECT_GE(not_sent, 4);  // at most the 2 in flight at once were sent
}

// A TCP proxy on 127.0.0.1 that holds every new connection for `delay` before it connects
// to the upstream port and forwards bytes both ways: a server slow to answer the HTTP/2
// handshake, as on a loaded machine or a bad Wi-Fi link.
class SlowHandshakeProxy {
 public:
  SlowHandshakeProxy(int upstream_port, std::chrono::milliseconds delay)
      : upstream_port_(upstream_port), delay_(delay) {
    listen_fd_ = socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    socklen_t len = sizeof(a);
    if (bind(listen_fd_, reinterpret_cast<sockaddr*>(&a), len) != 0 || listen(listen_fd_, 8) != 0 ||
        getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&a), &len) != 0) {
      ADD_FAILURE() << "proxy: cannot listen";
      return;
    }
    port_ = ntohs(a.sin_port);
    accept_thread_ = std::thread([this] { AcceptLoop(); });
  }
  ~SlowHandshakeProxy() {
    stop_ = true;
    shutdown(listen_fd_, SHUT_RDWR);
    if (accept_thread_.joinable()) accept_thread_.join();
    for (std::thread& t : pumps_) t.join();
    close(listen_fd_);
  }
  int port() const { return port_; }
  int connections() const { return connections_; }

 private:
  void AcceptLoop() {
    while (!stop_) {
      const int fd = accept(listen_fd_, nullptr, nullptr);
      if (fd < 0) return;
      ++connections_;
      pumps_.emplace_back([this, fd] { Pump(fd); });
    }
  }
  void Pump(int down) {
    std::this_thread::sleep_for(delay_);
    const int up = socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons(static_cast<uint16_t>(upstream_port_));
    if (connect(up, reinterpret_cast<sockaddr*>(&a), sizeof(a)) == 0) {
      pollfd p[2] = {{down, POLLIN, 0}, {up, POLLIN, 0}};
      char buf[16384];
      while (!stop_) {
        if (poll(p, 2, 100) < 0) break;
        bool closed = false;
        for (int i = 0; i < 2 && !closed; ++i) {
          if (!(p[i].revents & (POLLIN | POLLHUP | POLLERR))) continue;
          const ssize_t n = read(p[i].fd, buf, sizeof(buf));
          closed = n <= 0 || write(p[1 - i].fd, buf, static_cast<size_t>(n)) != n;
        }
        if (closed) break;
      }
    }
    close(up);
    close(down);
  }
  int upstream_port_;
  std::chrono::milliseconds delay_;
  int listen_fd_ = -1;
  int port_ = 0;
  std::atomic<bool> stop_{false};
  std::atomic<int> connections_{0};
  std::thread accept_thread_;
  std::vector<std::thread> pumps_;  // touched by the accept thread only, joined after it
};

// A handshake slower than the retry backoff still connects: the connection attempt has its own
// timeout (CI found health failing on a loaded machine when gRPC's minimum connect timeout
// was set to the 0.1 s backoff).
TEST(ClientTest, SlowHandshakeStillConnects) {
  ServerProcess server;
  ASSERT_TRUE(server.Start());
  SlowHandshakeProxy proxy(server.port(), std::chrono::milliseconds(800));
  client::ClientOptions o;
  o.address = "127.0.0.1:" + std::to_string(proxy.port());
  o.deadline_s = 10;
  o.initial_backoff_s = 0.1;
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok()) << c.status();
  absl::StatusOr<bool> h = (*c)->Health();
  ASSERT_TRUE(h.ok()) << h.status();
  EXPECT_TRUE(*h);
  EXPECT_EQ(proxy.connections(), 1);  // one patient attempt, not a series of abandoned ones
  c->reset();                         // close the channel before the proxy and the server go
}

// A connect timeout outside 0.1..300 s is refused with the value.
TEST(ClientTest, ConnectTimeoutIsValidated) {
  client::ClientOptions o;
  o.connect_timeout_s = 0;
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(o);
  ASSERT_EQ(c.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(c.status().message().find("connect_timeout_s is 0"), std::string::npos) << c.status();
}

// Starts `command` under /bin/sh in a child; the strings are made before fork(), so the child
// only execs (the parent has gRPC threads: nothing else is safe between fork and exec).
pid_t Spawn(const std::string& command) {
  const char* argv[] = {"/bin/sh", "-c", command.c_str(), nullptr};
  pid_t pid = fork();
  if (pid == 0) {
    execv("/bin/sh", const_cast<char* const*>(argv));
    _exit(127);
  }
  return pid;
}

int ExitCode(pid_t pid) {
  int st = 0;
  if (waitpid(pid, &st, 0) != pid) return -1;
  return WIFEXITED(st) ? WEXITSTATUS(st) : 128 + WTERMSIG(st);
}

// A Recognize issued while the server is down succeeds once it is back (retry on UNAVAILABLE).
TEST(ClientTest, RecognizeRetriesUntilTheServerIsBack) {
  std::unique_ptr<client::Client> c;
  std::unique_ptr<ServerProcess> server = TrainedServer(&c);
  ASSERT_NE(server, nullptr);
  const int port = server->port();
  ASSERT_EQ(server->Stop(), 0);
  // The same database comes back on the same port 1.5 s later, while the client retries.
  const pid_t back = Spawn("sleep 1.5; exec " + std::string(ODU_SERVER_BIN) +
                           " --listen 127.0.0.1:" + std::to_string(port) + " --db " +
                           server->db_path() + " 2>/dev/null");
  client::ClientOptions co;
  co.address = "127.0.0.1:" + std::to_string(port);
  co.deadline_s = 60;
  co.max_attempts = 20;
  co.initial_backoff_s = 0.2;
  co.max_backoff_s = 1;
  absl::StatusOr<std::unique_ptr<client::Client>> retrying = client::Client::Connect(co);
  ASSERT_TRUE(retrying.ok());
  absl::StatusOr<client::Recognition> r =
      (*retrying)->Recognize(Jpeg(LoadSample("box_in_scene.png")));
  kill(back, SIGTERM);
  ExitCode(back);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_FALSE(r->detections.empty());
  EXPECT_EQ(r->detections[0].label, "box");
}

// An in-process stand-in for a server in its last instant of shutdown: the first `cancelled`
// Recognize calls end CANCELLED, as gRPC ends a call that arrives after Server::Shutdown began
// (grpc/grpc#41785), the next is answered.
class ShuttingDownServer final : public odufinder::v1::Odufinder::Service {
 public:
  explicit ShuttingDownServer(int cancelled) : cancelled_(cancelled) {}
  grpc::Status Recognize(grpc::ServerContext*, const odufinder::v1::RecognizeRequest*,
                         odufinder::v1::RecognizeResponse* resp) override {
    if (calls_.fetch_add(1) < cancelled_) return grpc::Status(grpc::CANCELLED, "CANCELLED");
    odufinder::v1::Detection* d = resp->add_detections();
    d->set_label("box");
    d->set_score(0.9);
    return grpc::Status::OK;
  }
  int calls() const { return calls_; }

 private:
  const int cancelled_;
  std::atomic<int> calls_{0};
};

// An in-process gRPC server for a stand-in service, on a free loopback port.
std::unique_ptr<grpc::Server> StartInProcess(grpc::Service* service, int* port) {
  grpc::ServerBuilder builder;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), port);
  builder.RegisterService(service);
  return builder.BuildAndStart();
}

TEST(ClientTest, RecognizeCancelledByAServerShuttingDownIsRetried) {
  for (const int attempts : {4, 1}) {
    ShuttingDownServer fake(1);
    int port = 0;
    std::unique_ptr<grpc::Server> server = StartInProcess(&fake, &port);
    ASSERT_NE(server, nullptr);
    client::ClientOptions co;
    co.address = "127.0.0.1:" + std::to_string(port);
    co.max_attempts = attempts;
    co.initial_backoff_s = 0.01;
    absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(co);
    ASSERT_TRUE(c.ok()) << c.status();
    absl::StatusOr<client::Recognition> r = (*c)->Recognize("not looked at by the stand-in");
    if (attempts == 1) {
      EXPECT_EQ(r.status().code(), absl::StatusCode::kCancelled) << r.status();
      EXPECT_EQ(fake.calls(), 1);
    } else {
      ASSERT_TRUE(r.ok()) << r.status();
      ASSERT_EQ(r->detections.size(), 1u);
      EXPECT_EQ(r->detections[0].label, "box");
      EXPECT_EQ(fake.calls(), 2);
    }
    server->Shutdown();
  }
}

// A stand-in that measures how many Recognize calls it holds at once. Each call waits (up to
// 5 s) until `expected` calls are in, so a client that overlaps its calls reaches it at once
// and one that does not is caught by the wait running out.
class ConcurrencyProbe final : public odufinder::v1::Odufinder::Service {
 public:
  explicit ConcurrencyProbe(int expected) : expected_(expected) {}
  grpc::Status Recognize(grpc::ServerContext*, const odufinder::v1::RecognizeRequest* req,
                         odufinder::v1::RecognizeResponse* resp) override {
    std::unique_lock<std::mutex> lock(mu_);
    max_in_ = std::max(max_in_, ++in_);
    cv_.notify_all();
    cv_.wait_for(lock, 5s, [this] { return reached_ || in_ >= expected_; });
    reached_ = reached_ || in_ >= expected_;
    --in_;
    resp->add_detections()->set_label(req->image());  // echo: the answer names its image
    return grpc::Status::OK;
  }
  int max_in() {
    std::lock_guard<std::mutex> lock(mu_);
    return max_in_;
  }

 private:
  const int expected_;
  std::mutex mu_;
  std::condition_variable cv_;
  int in_ = 0, max_in_ = 0;
  bool reached_ = false;
};

// RecognizeAll keeps exactly `max_in_flight` calls on the wire (not fewer: it overlaps them;
// not more: the server's limit), and answers in input order.
// A stand-in for a full server: the first `refused` Recognize calls are admission refusals
// (RESOURCE_EXHAUSTED with the server's odu-retry-after-ms trailer, or without it when
// `with_trailer` is false: a refusal that is not about load); the arrival time of each call is
// kept.
class FullServer final : public odufinder::v1::Odufinder::Service {
 public:
  FullServer(int refused, bool with_trailer) : refused_(refused), with_trailer_(with_trailer) {}
  grpc::Status Recognize(grpc::ServerContext* ctx, const odufinder::v1::RecognizeRequest*,
                         odufinder::v1::RecognizeResponse* resp) override {
    {
      std::lock_guard<std::mutex> lock(mu_);
      arrivals_.push_back(std::chrono::steady_clock::now());
    }
    if (calls_.fetch_add(1) < refused_) {
      if (with_trailer_) ctx->AddTrailingMetadata("odu-retry-after-ms", "20");
      return grpc::Status(grpc::RESOURCE_EXHAUSTED, "slots full");
    }
    resp->add_detections()->set_label("box");
    return grpc::Status::OK;
  }
  int calls() const { return calls_; }
  std::vector<std::chrono::steady_clock::time_point> arrivals() {
    std::lock_guard<std::mutex> lock(mu_);
    return arrivals_;
  }

 private:
  const int refused_;
  const bool with_trailer_;
  std::atomic<int> calls_{0};
  std::mutex mu_;
  std::vector<std::chrono::steady_clock::time_point> arrivals_;
};

// Admission refusals are retried after a random wait (full jitter over [0, 2 x hint]), so that
// robots refused together come back spread out; a RESOURCE_EXHAUSTED without the server's hint
// is not retried.
TEST(ClientTest, AdmissionRefusalsAreRetriedWithJitter) {
  {
    FullServer fake(2, true);
    int port = 0;
    std::unique_ptr<grpc::Server> server = StartInProcess(&fake, &port);
    ASSERT_NE(server, nullptr);
    client::ClientOptions co;
    co.address = "127.0.0.1:" + std::to_string(port);
    co.initial_backoff_s = 0.01;
    absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(co);
    ASSERT_TRUE(c.ok()) << c.status();
    absl::StatusOr<client::Recognition> r = (*c)->Recognize("not looked at");
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(fake.calls(), 3);
  }
  {
    FullServer fake(1, false);
    int port = 0;
    std::unique_ptr<grpc::Server> server = StartInProcess(&fake, &port);
    ASSERT_NE(server, nullptr);
    client::ClientOptions co;
    co.address = "127.0.0.1:" + std::to_string(port);
    absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(co);
    ASSERT_TRUE(c.ok()) << c.status();
    EXPECT_EQ((*c)->Recognize("not looked at").status().code(),
              absl::StatusCode::kResourceExhausted);
    EXPECT_EQ(fake.calls(), 1);
  }
  // 16 clients refused at the same instant come back spread over [0, 40 ms], not together.
  FullServer fake(16, true);
  int port = 0;
  std::unique_ptr<grpc::Server> server = StartInProcess(&fake, &port);
  ASSERT_NE(server, nullptr);
  std::vector<std::unique_ptr<client::Client>> clients;
  for (int i = 0; i < 16; ++i) {
    client::ClientOptions co;
    co.address = "127.0.0.1:" + std::to_string(port);
    co.initial_backoff_s = 0.01;  // below the hint: the hint sets the spread
    absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(co);
    ASSERT_TRUE(c.ok()) << c.status();
    clients.push_back(*std::move(c));
  }
  std::latch start(16);
  std::vector<std::thread> threads;
  for (auto& c : clients) {
    threads.emplace_back([&start, &c] {
      start.arrive_and_wait();
      EXPECT_TRUE(c->Recognize("not looked at").ok());
    });
  }
  for (std::thread& t : threads) t.join();
  std::vector<std::chrono::steady_clock::time_point> at = fake.arrivals();
  ASSERT_EQ(at.size(), 32u);
  std::sort(at.begin(), at.end());
  // The retries are the 16 latest arrivals; their spread is the jitter's.
  const double spread_ms = std::chrono::duration<double, std::milli>(at.back() - at[16]).count();
  std::cout << "16 refused clients retried over " << spread_ms << " ms\n";
  EXPECT_GT(spread_ms, 10) << "the retries came back together";
}

TEST(ClientTest, RecognizeAllOverlapsUpToMaxInFlight) {
  std::vector<std::string> images;
  for (int i = 0; i < 8; ++i) images.push_back("image " + std::to_string(i));
  const std::vector<std::string_view> views(images.begin(), images.end());
  for (const int in_flight : {1, 2, 4}) {
    ConcurrencyProbe probe(in_flight);
    int port = 0;
    std::unique_ptr<grpc::Server> server = StartInProcess(&probe, &port);
    ASSERT_NE(server, nullptr);
    client::ClientOptions co;
    co.address = "127.0.0.1:" + std::to_string(port);
    absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(co);
    ASSERT_TRUE(c.ok()) << c.status();
    const Clock::time_point t0 = Clock::now();
    absl::StatusOr<std::vector<absl::StatusOr<client::Recognition>>> all =
        (*c)->RecognizeAll(views, {}, in_flight);
    const double seconds = std::chrono::duration<double>(Clock::now() - t0).count();
    ASSERT_TRUE(all.ok()) << all.status();
    ASSERT_EQ(all->size(), images.size());
    for (size_t i = 0; i < images.size(); ++i) {
      ASSERT_TRUE((*all)[i].ok()) << (*all)[i].status();
      ASSERT_EQ((*all)[i]->detections.size(), 1u);
      EXPECT_EQ((*all)[i]->detections[0].label, images[i]);
    }
    EXPECT_EQ(probe.max_in(), in_flight);
    EXPECT_LT(seconds, 4) << "calls waited for company that never came (in flight " << in_flight
                          << ")";
    server->Shutdown();
  }
}

TEST(ClientTest, ApiEndToEnd) {
  std::unique_ptr<client::Client> c;
  std::unique_ptr<ServerProcess> server = TrainedServer(&c);
  ASSERT_NE(server, nullptr);
  absl::StatusOr<bool> health = c->Health();
  ASSERT_TRUE(health.ok() && *health);
  absl::StatusOr<client::Recognition> r = c->Recognize(Jpeg(LoadSample("box_in_scene.png")));
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_FALSE(r->unknown);
  EXPECT_EQ(r->detections[0].label, "box");
  EXPECT_TRUE(r->detections[0].box.has_value());
  EXPECT_GT(r->model_version, 0);
  EXPECT_GT(r->round_trip_ms, 0);
  client::RecognizeOptions scoped;
  scoped.scope = {"graf1"};
  absl::StatusOr<client::Recognition> s =
      c->Recognize(Jpeg(LoadSample("box_in_scene.png")), scoped);
  ASSERT_TRUE(s.ok());
  for (const client::Detection& d : s->detections) EXPECT_EQ(d.label, "graf1");
  // Automatic request id: one view per call; the same explicit id twice is one view.
  client::AddViewOptions same;
  same.request_id = "robot-7-view-1";
  absl::StatusOr<client::AddViewResult> a1 =
      c->AddView("box", Jpeg(RandomWarp(LoadSample("box.png"), 3)), same);
  absl::StatusOr<client::AddViewResult> a2 =
      c->AddView("box", Jpeg(RandomWarp(LoadSample("box.png"), 3)), same);
  ASSERT_TRUE(a1.ok() && a2.ok());
  EXPECT_EQ(a1->view_id, a2->view_id);
  EXPECT_TRUE(a2->duplicate);
  absl::StatusOr<client::AddViewResult> a3 =
      c->AddView("box", Jpeg(RandomWarp(LoadSample("box.png"), 4)));
  ASSERT_TRUE(a3.ok());
  EXPECT_NE(a3->view_id, a1->view_id);
  EXPECT_EQ(a3->request_id.size(), 36u);
  auto obj = c->GetObject("box");
  ASSERT_TRUE(obj.ok());
  EXPECT_EQ(obj->first.num_views, 3u);
  absl::StatusOr<std::vector<client::ObjectInfo>> objects = c->ListObjects();
  ASSERT_TRUE(objects.ok());
  EXPECT_EQ(objects->size(), 6u);
  absl::StatusOr<client::ServerStats> st = c->GetStats();
  ASSERT_TRUE(st.ok());
  EXPECT_EQ(st->views, 8u);
  absl::StatusOr<bool> dv = c->DeleteView(a3->view_id);
  ASSERT_TRUE(dv.ok());
  EXPECT_FALSE(*dv);
  absl::StatusOr<uint64_t> dobj = c->DeleteObject("baboon");
  ASSERT_TRUE(dobj.ok());
  EXPECT_EQ(*dobj, 1u);
  EXPECT_EQ(c->DeleteObject("baboon").status().code(), absl::StatusCode::kNotFound);
  // A bad request comes back with the server's code and message.
  absl::StatusOr<client::AddViewResult> bad = c->AddView("", Jpeg(LoadSample("box.png")));
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  absl::StatusOr<bool> cancelled = c->CancelRetrain();
  ASSERT_TRUE(cancelled.ok());
  EXPECT_FALSE(*cancelled);
}

// The ROIs of a frame at once: one answer per image, in input order, each with its own status.
TEST(ClientTest, RecognizeAllAnswersEveryImageInOrder) {
  std::unique_ptr<client::Client> c;
  std::unique_ptr<ServerProcess> server = TrainedServer(&c);
  ASSERT_NE(server, nullptr);
  std::vector<std::string> jpegs, labels;
  for (size_t i = 0; i < 6; ++i) {
    const std::string& name = SampleCatalog()[5 - i];  // not the order they were added in
    jpegs.push_back(Jpeg(RandomWarp(LoadSample(name), 40 + i)));
    labels.push_back(Stem(name));
  }
  jpegs.insert(jpegs.begin() + 2, "not a jpeg");
  labels.insert(labels.begin() + 2, "");
  const std::vector<std::string_view> views(jpegs.begin(), jpegs.end());
  for (int in_flight : {1, 3, client::Client::kMaxRecognizeInFlight}) {
    absl::StatusOr<std::vector<absl::StatusOr<client::Recognition>>> all =
        c->RecognizeAll(views, {}, in_flight);
    ASSERT_TRUE(all.ok()) << all.status();
    ASSERT_EQ(all->size(), views.size());
    for (size_t i = 0; i < views.size(); ++i) {
      const absl::StatusOr<client::Recognition>& r = (*all)[i];
      if (labels[i].empty()) {
        EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << r.status();
        continue;
      }
      ASSERT_TRUE(r.ok()) << i << ": " << r.status();
      ASSERT_FALSE(r->unknown) << labels[i];
      EXPECT_EQ(r->detections[0].label, labels[i]) << "in_flight " << in_flight;
    }
  }
  absl::StatusOr<std::vector<absl::StatusOr<client::Recognition>>> none = c->RecognizeAll({});
  ASSERT_TRUE(none.ok());
  EXPECT_TRUE(none->empty());
  for (int bad : {0, -1, client::Client::kMaxRecognizeInFlight + 1}) {
    absl::StatusOr<std::vector<absl::StatusOr<client::Recognition>>> r =
        c->RecognizeAll(views, {}, bad);
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(r.status().message().find(std::to_string(bad)), std::string::npos)
        << r.status().message();
  }
}

TEST(ClientTest, LearnObjectInHandExtendsAnExistingObjectOrAddsANewOne) {
  std::unique_ptr<client::Client> c;
  std::unique_ptr<ServerProcess> server = TrainedServer(&c);
  ASSERT_NE(server, nullptr);
  // The robot turns the box in its hand: warped views; the library knows "box".
  std::vector<client::CapturedView> box_views;
  for (int i = 0; i < 3; ++i)
    box_views.push_back({Jpeg(RandomWarp(LoadSample("box.png"), 20 + i)), ""});
  absl::StatusOr<client::LearnReport> known = client::LearnObjectInHand(*c, box_views, "new-thing");
  ASSERT_TRUE(known.ok()) << known.status();
  EXPECT_TRUE(known->existing_object);
  EXPECT_EQ(known->label, "box");
  EXPECT_EQ(known->added(), 3u);
  // An object the library has never seen goes under the new label, gripper mask and all.
  const cv::Mat fruit = LoadSample("fruits.jpg");
  cv::Mat mask(fruit.rows, fruit.cols, CV_8UC1, cv::Scalar(0));
  mask(cv::Rect(0, fruit.rows * 3 / 4, fruit.cols, fruit.rows / 4)).setTo(255);  // the gripper
  std::vector<uint8_t> png;
  cv::imencode(".png", mask, png);
  std::vector<client::CapturedView> fruit_views = {
      {Jpeg(fruit), std::string(png.begin(), png.end())}, {Jpeg(RandomWarp(fruit, 5)), ""}};
  absl::StatusOr<client::LearnReport> fresh =
      client::LearnObjectInHand(*c, fruit_views, "fruit-bowl");
  ASSERT_TRUE(fresh.ok()) << fresh.status();
  EXPECT_FALSE(fresh->existing_object) << fresh->reason;
  EXPECT_EQ(fresh->label, "fruit-bowl");
  ASSERT_EQ(fresh->views.size(), 2u);
  for (const client::LearnedView& v : fresh->views) EXPECT_TRUE(v.status.ok()) << v.status;
  // No label for a new object: refused before anything is added.
  absl::StatusOr<client::LearnReport> unnamed =
      client::LearnObjectInHand(*c, {{Jpeg(LoadSample("home.jpg")), ""}}, "");
  EXPECT_EQ(unnamed.status().code(), absl::StatusCode::kInvalidArgument);
}

// Several robot processes share one library: while two of them recognize in a loop, a third
// adds an object; the next Recognize of it from another process finds it.
TEST(ClientTest, SeveralRobotProcessesShareOneLibrary) {
  std::unique_ptr<client::Client> c;
  std::unique_ptr<ServerProcess> server = TrainedServer(&c);
  ASSERT_NE(server, nullptr);
  const std::string address = "127.0.0.1:" + std::to_string(server->port());
  const std::string scene = server->dir() + "/scene.png";
  const std::string aero = server->dir() + "/aero1.jpg";
  ASSERT_TRUE(cv::imwrite(scene, LoadSample("box_in_scene.png")));
  ASSERT_TRUE(cv::imwrite(aero, LoadSample("aero1.jpg")));
  const std::string cli = std::string(ODU_CLI_BIN) + " ";
  const std::string at = " --server " + address;
  // Before: aero1 is not in the library.
  absl::StatusOr<client::Recognition> before = c->Recognize(Jpeg(LoadSample("aero1.jpg")));
  ASSERT_TRUE(before.ok());
  ASSERT_TRUE(before->unknown || before->detections[0].label != "aero1");
  // Each robot is its own process (the odufinder command, over the same client library).
  const std::string loop = "for i in 1 2 3 4 5; do " + cli + "recognize " + scene + at +
                           " --json | grep -q '\"label\": \"box\"' || exit 11; done";
  std::vector<pid_t> loopers = {Spawn(loop), Spawn(loop)};
  EXPECT_EQ(ExitCode(Spawn(cli + "add-view aero1 " + aero + at + " > /dev/null")), 0);
  EXPECT_EQ(
      ExitCode(Spawn(cli + "recognize " + aero + at + " --json | grep -q '\"label\": \"aero1\"'")),
      0)
      << "the view added by one robot is not recognized by another";
  for (pid_t p : loopers) EXPECT_EQ(ExitCode(p), 0) << "a looping robot failed";
}

}  // namespace
}  // namespace odu::testing
