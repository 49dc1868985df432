// Prometheus metrics of odufinder-server (--metrics-listen HOST:PORT, text format at /metrics;
// docs/SERVICE.md lists them). Labels are bounded: methods and status codes are the service's
// own names, stages a fixed list, identities come from the tokens file or client certificates
// (at most kMaxIdentities, the rest "other"), never from strings a robot chose (robot ids,
// labels, request ids).
#pragma once

#include <prometheus/counter.h>
#include <prometheus/family.h>
#include <prometheus/gauge.h>
#include <prometheus/histogram.h>
#include <prometheus/registry.h>

#include <functional>
#include <memory>
#include <string>
#include <string_view>

#include "absl/container/flat_hash_set.h"
#include "absl/status/statusor.h"
#include "odu/core/mutex.h"

namespace prometheus {
class Exposer;
class Collectable;
}  // namespace prometheus

namespace odu::server {

// The per-stage times of one Recognize, seconds.
struct StageSeconds {
  double decode = 0, sift = 0, quantize = 0, query = 0, verify = 0;
};

class Metrics {
 public:
  static constexpr size_t kMaxIdentities = 1000;

  Metrics();
  // One answered call: its method, status code name ("OK", "RESOURCE_EXHAUSTED", ...), time,
  // and the caller's identity ("" when it had none).
  void CountCall(std::string_view method, std::string_view code, double seconds,
                 const std::string& identity);
  // A call refused at admission: "slots" (the method's limit) or "caller_share".
  void CountRefusal(std::string_view method, std::string_view reason);
  void ObserveStages(const StageSeconds& s);
  // Calls of `method` admitted and not yet answered.
  void AddInFlight(std::string_view method, double delta);

  std::shared_ptr<prometheus::Registry> registry() const { return registry_; }

 private:
  std::shared_ptr<prometheus::Registry> registry_;
  prometheus::Family<prometheus::Counter>& calls_;
  prometheus::Family<prometheus::Histogram>& call_seconds_;
  prometheus::Family<prometheus::Histogram>& stage_seconds_;
  prometheus::Family<prometheus::Counter>& refused_;
  prometheus::Family<prometheus::Gauge>& in_flight_;
  prometheus::Family<prometheus::Counter>& by_identity_;
  core::Mutex identities_mu_;
  absl::flat_hash_set<std::string> identities_ ABSL_GUARDED_BY(identities_mu_);
};

// The values read at each scrape (library size, model, retrain, storage), as gauges.
struct ScrapeValues {
  double model_version = 0, views = 0, objects = 0, words = 0, index_bytes = 0;
  std::string retrain_phase = "idle";  // a library::kPhase* name while one runs
  double retrain_done = 0, retrain_total = 0;
  double storage_writable = 1, storage_write_faults = 0;
};

// Serves `metrics` and the ScrapeValues `read` returns (called once per scrape) over HTTP at
// `listen`/metrics. The port actually bound is *port (listen may end in ":0").
// INVALID_ARGUMENT naming `listen` when it cannot be bound.
class MetricsServer {
 public:
  static absl::StatusOr<std::unique_ptr<MetricsServer>> Start(const std::string& listen,
                                                              const Metrics& metrics,
                                                              std::function<ScrapeValues()> read);
  ~MetricsServer();
  int port() const { return port_; }

 private:
  MetricsServer() = default;
  std::unique_ptr<prometheus::Exposer> exposer_;
  std::shared_ptr<prometheus::Collectable> scraped_;
  int port_ = 0;
};

}  // namespace odu::server
