// odufinder-load: a load generator for odufinder-server (docs/BENCHMARKS.md, "Overload").
//
//   odufinder-load --server ADDR --queries QUERIES.tsv [--clients N] [--rate CALLS_PER_S | --max]
//                  [--duration S] [--add-view-every K] [--token-file F --tls-ca PEM] --json OUT
//
// QUERIES.tsv: one image per line, "PATH" or "PATH<TAB>LABEL" (the label names the views
// --add-view-every adds; "load" without one); '#' lines are skipped. Each client has its own
// connection (a robot) and sends Recognize calls with the images in turn: --max back to back,
// --rate R at R calls per second over all clients (open loop: a call is sent at its time
// whether or not the last one was answered, up to 64 outstanding per client). Every K-th call
// of client 0 is an AddView instead. No call is retried: the codes are the server's.
//
// The JSON: {"calls", "codes": {"OK": n, ...}, "calls_per_s", "ok_p50_ms", "ok_p99_ms",
// "refused_p50_ms", "refused_p99_ms", "model_versions": [...], "views_added": [ids]}.
#include <grpcpp/grpcpp.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <fstream>
#include <iostream>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "bench_flags.h"
#include "bench_stats.h"
#include "odufinder/v1/odufinder.grpc.pb.h"

namespace {

namespace v1 = odufinder::v1;
using Clock = std::chrono::steady_clock;

struct Query {
  std::string image, label;
};

struct Flags {
  std::string server, queries, json_out, token_file, tls_ca, tls_server_name;
  int clients = 4;
  double rate = 0;
  bool max = false;
  double duration_s = 10;
  int add_view_every = 0;
  double deadline_s = 30;
};

std::string ReadFile(const std::string& path, bool* ok) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  *ok = static_cast<bool>(in) || in.eof();
  return ss.str();
}

const char* CodeName(grpc::StatusCode c) {
  static const char* const kNames[] = {"OK",
                                       "CANCELLED",
                                       "UNKNOWN",
                                       "INVALID_ARGUMENT",
                                       "DEADLINE_EXCEEDED",
                                       "NOT_FOUND",
                                       "ALREADY_EXISTS",
                                       "PERMISSION_DENIED",
                                       "RESOURCE_EXHAUSTED",
                                       "FAILED_PRECONDITION",
                                       "ABORTED",
                                       "OUT_OF_RANGE",
                                       "UNIMPLEMENTED",
                                       "INTERNAL",
                                       "UNAVAILABLE",
                                       "DATA_LOSS",
                                       "UNAUTHENTICATED"};
  const int i = static_cast<int>(c);
  return i >= 0 && i < 17 ? kNames[i] : "UNKNOWN";
}

// What all clients saw, merged at the end.
struct Results {
  std::mutex mu;
  std::map<std::string, int64_t> codes;
  std::vector<double> ok_ms, refused_ms;
  std::set<int64_t> versions;
  std::vector<uint64_t> views_added;
  std::string first_error;
};

class LoadClient {
 public:
  LoadClient(int index, const Flags& f, const std::shared_ptr<grpc::ChannelCredentials>& creds,
             const std::string& token, const std::vector<Query>& queries, Results& results)
      : index_(index), flags_(f), token_(token), queries_(queries), results_(results) {
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);  // its own connection, as a robot
    args.SetMaxSendMessageSize(64 << 20);
    args.SetMaxReceiveMessageSize(64 << 20);
    if (!f.tls_server_name.empty()) args.SetSslTargetNameOverride(f.tls_server_name);
    stub_ = v1::Odufinder::NewStub(grpc::CreateCustomChannel(f.server, creds, args));
  }

  // One call (number n of this client); records its outcome.
  void Call(int64_t n) {
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() +
                     std::chrono::milliseconds(static_cast<int64_t>(flags_.deadline_s * 1000)));
    if (!token_.empty()) ctx.AddMetadata("authorization", "Bearer " + token_);
    const Query& q = queries_[static_cast<size_t>(n + index_) % queries_.size()];
    const Clock::time_point t0 = Clock::now();
    grpc::Status s;
    int64_t version = 0;
    uint64_t view = 0;
    if (index_ == 0 && flags_.add_view_every > 0 &&
        n % flags_.add_view_every == flags_.add_view_every - 1) {
      v1::AddViewRequest req;
      req.set_label(q.label);
      req.set_image(q.image);
      req.set_request_id("odufinder-load-" + std::to_string(getpid()) + "-" + std::to_string(n));
      req.set_source("odufinder-load");
      v1::AddViewResponse resp;
      s = stub_->AddView(&ctx, req, &resp);
      version = resp.model_version();
      view = resp.view_id();
    } else {
      v1::RecognizeRequest req;
      req.set_image(q.image);
      req.set_robot_id("odufinder-load-" + std::to_string(index_));
      v1::RecognizeResponse resp;
      s = stub_->Recognize(&ctx, req, &resp);
      version = resp.model_version();
    }
    const double ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
    std::lock_guard<std::mutex> lock(results_.mu);
    ++results_.codes[CodeName(s.error_code())];
    if (s.ok()) {
      results_.ok_ms.push_back(ms);
      results_.versions.insert(version);
      if (view != 0) results_.views_added.push_back(view);
    } else if (s.error_code() == grpc::RESOURCE_EXHAUSTED) {
      results_.refused_ms.push_back(ms);
    } else if (results_.first_error.empty()) {
      results_.first_error = std::string(CodeName(s.error_code())) + ": " + s.error_message();
    }
  }

 private:
  const int index_;
  const Flags& flags_;
  const std::string token_;
  const std::vector<Query>& queries_;
  Results& results_;
  std::unique_ptr<v1::Odufinder::Stub> stub_;
};

int Main(int argc, char** argv) {
  CLI::App app("odufinder-load: Recognize (and AddView) load against odufinder-server");
  Flags f;
  app.add_option("--server", f.server, "HOST:PORT of odufinder-server")->required();
  app.add_option("--queries", f.queries, "TSV of images: PATH or PATH<TAB>LABEL per line")
      ->required();
  app.add_option("--clients", f.clients, "clients, each with its own connection")
      ->check(CLI::Range(1, 1000));
  auto* rate = app.add_option("--rate", f.rate, "calls per second over all clients")
                   ->check(CLI::Range(0.1, 1e6));
  auto* max = app.add_flag("--max", f.max, "each client calls back to back");
  rate->excludes(max);
  app.add_option("--duration", f.duration_s, "seconds of load")->check(CLI::Range(0.1, 86400.0));
  app.add_option("--add-view-every", f.add_view_every,
                 "every K-th call of client 0 is an AddView (0: none)")
      ->check(CLI::Range(0, 1000000));
  app.add_option("--deadline", f.deadline_s, "per-call deadline, seconds")
      ->check(CLI::Range(0.01, 3600.0));
  app.add_option("--token-file", f.token_file, "bearer token file (odufinder token new)");
  app.add_option("--tls-ca", f.tls_ca, "PEM root certificates: TLS");
  app.add_option("--tls-server-name", f.tls_server_name, "name the server certificate has");
  app.add_option("--json", f.json_out, "write the results here")->required();
  if (const std::optional<int> code = odu::bench::ParseFlags(app, argc, argv)) return *code;
  if (!f.max && !(f.rate > 0)) {
    std::cerr << "odufinder-load: give --rate CALLS_PER_S or --max\n";
    return odu::bench::kExitBadFlags;
  }

  std::vector<Query> queries;
  {
    std::ifstream in(f.queries);
    if (!in) {
      std::cerr << "odufinder-load: cannot read --queries " << f.queries << "\n";
      return 1;
    }
    int line_no = 0;
    for (std::string line; std::getline(in, line);) {
      ++line_no;
      if (line.empty() || line[0] == '#') continue;
      const size_t tab = line.find('\t');
      const std::string path = line.substr(0, tab);
      bool ok = false;
      Query q{ReadFile(path, &ok), tab == std::string::npos ? "load" : line.substr(tab + 1)};
      if (!ok || q.image.empty()) {
        std::cerr << "odufinder-load: " << f.queries << " line " << line_no << ": cannot read "
                  << path << "\n";
        return 1;
      }
      queries.push_back(std::move(q));
    }
  }
  if (queries.empty()) {
    std::cerr << "odufinder-load: " << f.queries << " names no image\n";
    return 1;
  }
  std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials();
  if (!f.tls_ca.empty()) {
    bool ok = false;
    grpc::SslCredentialsOptions o;
    o.pem_root_certs = ReadFile(f.tls_ca, &ok);
    if (!ok) {
      std::cerr << "odufinder-load: cannot read --tls-ca " << f.tls_ca << "\n";
      return 1;
    }
    creds = grpc::SslCredentials(o);
  }
  std::string token;
  if (!f.token_file.empty()) {
    bool ok = false;
    token = ReadFile(f.token_file, &ok);
    while (!token.empty() && (token.back() == '\n' || token.back() == '\r')) token.pop_back();
    if (!ok || token.empty()) {
      std::cerr << "odufinder-load: cannot read a token from " << f.token_file << "\n";
      return 1;
    }
  }

  Results results;
  std::vector<std::unique_ptr<LoadClient>> clients;
  clients.reserve(static_cast<size_t>(f.clients));
  for (int i = 0; i < f.clients; ++i) {
    clients.push_back(std::make_unique<LoadClient>(i, f, creds, token, queries, results));
  }
  const Clock::time_point start = Clock::now();
  const Clock::time_point end =
      start + std::chrono::microseconds(static_cast<int64_t>(f.duration_s * 1e6));
  std::vector<std::thread> threads;
  threads.reserve(static_cast<size_t>(f.clients));
  for (int i = 0; i < f.clients; ++i) {
    threads.emplace_back([&, i] {
      LoadClient& c = *clients[static_cast<size_t>(i)];
      if (f.max) {
        for (int64_t n = 0; Clock::now() < end; ++n) c.Call(n);
        return;
      }
      // Open loop: this client's share of the rate, its calls on helper threads so that a slow
      // answer does not delay the next send; at most 64 outstanding.
      const double interval_s = f.clients / f.rate;
      std::mutex mu;
      std::condition_variable cv;
      int outstanding = 0;
      std::vector<std::thread> calls;
      for (int64_t n = 0;; ++n) {
        const Clock::time_point at =
            start + std::chrono::microseconds(
                        static_cast<int64_t>((n * interval_s + i * interval_s / f.clients) * 1e6));
        if (at >= end) break;
        std::this_thread::sleep_until(at);
        std::unique_lock<std::mutex> lock(mu);
        cv.wait(lock, [&] { return outstanding < 64; });
        ++outstanding;
        lock.unlock();
        calls.emplace_back([&, n] {
          c.Call(n);
          std::lock_guard<std::mutex> l(mu);
          --outstanding;
          cv.notify_all();
        });
      }
      for (std::thread& t : calls) t.join();
    });
  }
  for (std::thread& t : threads) t.join();
  const double elapsed = std::chrono::duration<double>(Clock::now() - start).count();

  int64_t calls = 0;
  nlohmann::json codes = nlohmann::json::object();
  for (const auto& [code, n] : results.codes) {
    codes[code] = n;
    calls += n;
  }
  const auto pct = [](const std::vector<double>& v, double p) -> nlohmann::json {
    if (v.empty()) return nullptr;
    return odu::bench::Percentile(v, p);
  };
  nlohmann::json out = {{"calls", calls},
                        {"codes", codes},
                        {"seconds", elapsed},
                        {"calls_per_s", calls / elapsed},
                        {"ok_p50_ms", pct(results.ok_ms, 0.5)},
                        {"ok_p99_ms", pct(results.ok_ms, 0.99)},
                        {"refused_p50_ms", pct(results.refused_ms, 0.5)},
                        {"refused_p99_ms", pct(results.refused_ms, 0.99)},
                        {"model_versions", results.versions},
                        {"views_added", results.views_added},
                        {"clients", f.clients},
                        {"mode", f.max ? "max" : "rate"},
                        {"rate", f.rate}};
  if (!results.first_error.empty()) out["first_error"] = results.first_error;
  std::ofstream(f.json_out) << out.dump(2) << "\n";
  std::cout << out.dump() << "\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("odufinder-load", [&] { return Main(argc, argv); });
}
