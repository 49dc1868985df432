#include "metrics.h"

#include <prometheus/collectable.h>
#include <prometheus/exposer.h>
#include <prometheus/metric_family.h>

#include <exception>
#include <vector>

#include "absl/strings/str_cat.h"

namespace odu::server {
namespace {

// Call latencies: 1 ms (a refusal) to 30 s (a large AddView on a loaded server).
const prometheus::Histogram::BucketBoundaries& CallBuckets() {
  static const prometheus::Histogram::BucketBoundaries b = {
      0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30};
  return b;
}

std::string S(std::string_view v) { return std::string(v); }

prometheus::MetricFamily Gauge(const char* name, const char* help, double value,
                               std::vector<prometheus::ClientMetric::Label> labels = {}) {
  prometheus::MetricFamily f;
  f.name = name;
  f.help = help;
  f.type = prometheus::MetricType::Gauge;
  prometheus::ClientMetric m;
  m.label = std::move(labels);
  m.gauge.value = value;
  f.metric.push_back(std::move(m));
  return f;
}

// Reads ScrapeValues at each scrape.
class Scraped final : public prometheus::Collectable {
 public:
  explicit Scraped(std::function<ScrapeValues()> read) : read_(std::move(read)) {}
  std::vector<prometheus::MetricFamily> Collect() const override {
    const ScrapeValues v = read_();
    std::vector<prometheus::MetricFamily> out;
    out.push_back(
        Gauge("odufinder_model_version", "active model version (0: none)", v.model_version));
    out.push_back(Gauge("odufinder_views", "views in the library", v.views));
    out.push_back(Gauge("odufinder_objects", "objects in the library", v.objects));
    out.push_back(Gauge("odufinder_words", "visual words of the active model", v.words));
    out.push_back(
        Gauge("odufinder_index_bytes", "memory of the inverted index and the tree", v.index_bytes));
    out.push_back(Gauge("odufinder_retrain_phase",
                        "1 for the phase the running retrain is in (idle: none runs)", 1,
                        {{"phase", v.retrain_phase}}));
    out.push_back(
        Gauge("odufinder_retrain_done", "items done in the retrain's phase", v.retrain_done));
    out.push_back(
        Gauge("odufinder_retrain_total", "items in the retrain's phase", v.retrain_total));
    out.push_back(Gauge("odufinder_storage_writable",
                        "1 while the storage writes (health odufinder.storage)",
                        v.storage_writable));
    prometheus::MetricFamily faults =
        Gauge("odufinder_storage_write_faults_total", "writes that failed because the storage did",
              v.storage_write_faults);
    faults.type = prometheus::MetricType::Counter;
    faults.metric[0].counter.value = v.storage_write_faults;
    out.push_back(std::move(faults));
    return out;
  }

 private:
  std::function<ScrapeValues()> read_;
};

}  // namespace

Metrics::Metrics()
    : registry_(std::make_shared<prometheus::Registry>()),
      calls_(prometheus::BuildCounter()
                 .Name("odufinder_calls_total")
                 .Help("answered calls by method and status code")
                 .Register(*registry_)),
      call_seconds_(prometheus::BuildHistogram()
                        .Name("odufinder_call_seconds")
                        .Help("time from a call's arrival at its handler to its answer")
                        .Register(*registry_)),
      stage_seconds_(prometheus::BuildHistogram()
                         .Name("odufinder_recognize_stage_seconds")
                         .Help("time of each stage of an answered Recognize")
                         .Register(*registry_)),
      refused_(prometheus::BuildCounter()
                   .Name("odufinder_refused_total")
                   .Help("calls refused at admission (slots: the method's limit; caller_share: "
                         "the caller's share of it)")
                   .Register(*registry_)),
      in_flight_(prometheus::BuildGauge()
                     .Name("odufinder_in_flight")
                     .Help("calls admitted and not yet answered, by method")
                     .Register(*registry_)),
      by_identity_(prometheus::BuildCounter()
                       .Name("odufinder_calls_by_identity_total")
                       .Help("answered calls by caller identity (tokens file or certificate)")
                       .Register(*registry_)) {}

void Metrics::CountCall(std::string_view method, std::string_view code, double seconds,
                        const std::string& identity) {
  calls_.Add({{"method", S(method)}, {"code", S(code)}}).Increment();
  call_seconds_.Add({{"method", S(method)}}, CallBuckets()).Observe(seconds);
  if (identity.empty()) return;
  std::string name = identity;
  {
    core::MutexLock lock(&identities_mu_);
    if (!identities_.contains(name)) {
      if (identities_.size() >= kMaxIdentities) {
        name = "other";
      } else {
        identities_.insert(name);
      }
    }
  }
  by_identity_.Add({{"identity", name}}).Increment();
}

void Metrics::CountRefusal(std::string_view method, std::string_view reason) {
  refused_.Add({{"method", S(method)}, {"reason", S(reason)}}).Increment();
}

void Metrics::ObserveStages(const StageSeconds& s) {
  const std::pair<const char*, double> stages[] = {{"decode", s.decode},
                                                   {"sift", s.sift},
                                                   {"quantize", s.quantize},
                                                   {"query", s.query},
                                                   {"verify", s.verify}};
  for (const auto& [stage, seconds] : stages) {
    stage_seconds_.Add({{"stage", stage}}, CallBuckets()).Observe(seconds);
  }
}

void Metrics::AddInFlight(std::string_view method, double delta) {
  in_flight_.Add({{"method", S(method)}}).Increment(delta);
}

absl::StatusOr<std::unique_ptr<MetricsServer>> MetricsServer::Start(
    const std::string& listen, const Metrics& metrics, std::function<ScrapeValues()> read) {
  std::unique_ptr<MetricsServer> server(new MetricsServer());
  try {
    server->exposer_ = std::make_unique<prometheus::Exposer>(listen, 2);
  } catch (const std::exception& e) {
    return absl::InvalidArgumentError(
        absl::StrCat("--metrics-listen ", listen, ": cannot serve there: ", e.what()));
  }
  const std::vector<int> ports = server->exposer_->GetListeningPorts();
  if (ports.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("--metrics-listen ", listen, ": not bound"));
  }
  server->port_ = ports.front();
  server->scraped_ = std::make_shared<Scraped>(std::move(read));
  server->exposer_->RegisterCollectable(metrics.registry());
  server->exposer_->RegisterCollectable(server->scraped_);
  return server;
}

MetricsServer::~MetricsServer() = default;

}  // namespace odu::server
