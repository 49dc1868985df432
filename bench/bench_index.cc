// bench_index: scoring time and memory of the TF-IDF inverted file (odu::core::InvertedIndex)
// as it grows to 1k, 10k, 100k and 1M synthetic documents, side by side with the original
// ODUfinder approach (vt::Database::find: an L1 distance against every stored document
// vector), measured in the same run on the same documents, queries and IDF table.
//
// Synthetic data: a vocabulary of 1M words (K=10, L=6) with Zipf-distributed word
// frequencies, exponent s per sweep (default 0.8 up to 1M documents, then 0.6 up to 100k; the
// printed unbalance u = V * sum p_i^2 says how skewed each is); rank -> word id through a fixed
// bijection. Each document draws words until it has 300..600 distinct ones (repeats are its
// term frequencies). A query is 1000 words: 40 % of the occurrences of a random stored
// document plus fresh draws, a noisy second view of that object, so the source document should
// come first ("self@1"). Documents are regenerated from their index instead of being kept, so
// the RSS growth is the index's.
//
// Usage: bench_index [--sweeps=0.8:1000000,0.6:100000] [--linear_max=100000]
//                    [--refresh_fraction=inf]
#include <malloc.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <limits>
#include <memory>
#include <numeric>
#include <optional>
#include <string>
#include <vector>

#include "bench_flags.h"
#include "odu/core/inverted_index.h"

namespace {

using odu::core::InvertedIndex;
using Clock = std::chrono::steady_clock;

constexpr uint32_t kNumWords = 1'000'000;
constexpr int kMinDistinct = 300;
constexpr int kMaxDistinct = 600;
constexpr size_t kQueryWords = 1000;
constexpr double kQueryOverlap = 0.4;
constexpr int kNumQueries = 10;
// The linear scan takes ~1 s a query at 100k documents: it runs the first few queries only,
// and its ratio is taken against the index on those same queries.
constexpr int kNumLinearQueries = 3;
constexpr int kRepetitions = 5;
constexpr size_t kTopN = 10;
constexpr int kNumRemoves = 100;
constexpr uint64_t kSeed = 20240611;

double Seconds(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

size_t RssBytes() {
  std::ifstream statm("/proc/self/statm");
  size_t pages = 0;
  size_t resident = 0;
  statm >> pages >> resident;
  return resident * static_cast<size_t>(sysconf(_SC_PAGESIZE));
}

class SplitMix64 {
 public:
  explicit SplitMix64(uint64_t seed) : state_(seed) {}
  uint64_t Next() {
    uint64_t z = (state_ += 0x9e3779b97f4a7c15ULL);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
  }
  uint32_t Below(uint32_t n) {  // Lemire's multiply-shift; the bias is far below 1e-6 here
    return static_cast<uint32_t>(((Next() >> 32) * n) >> 32);
  }
  double Uniform() { return static_cast<double>(Next() >> 11) * 0x1.0p-53; }

 private:
  uint64_t state_;
};

// Zipf over kNumWords ranks, sampled in O(1) with Vose's alias method (one cache miss a draw).
class ZipfWords {
 public:
  explicit ZipfWords(double exponent) : table_(kNumWords) {
    std::vector<double> p(kNumWords);
    double sum = 0.0;
    for (uint32_t r = 0; r < kNumWords; ++r) sum += p[r] = std::pow(r + 1.0, -exponent);
    double sum_sq = 0.0;
    for (double& x : p) {
      x /= sum;
      sum_sq += x * x;
    }
    unbalance_ = kNumWords * sum_sq;
    top_probability_ = p[0];
    std::vector<uint32_t> small;
    std::vector<uint32_t> large;
    for (uint32_t r = 0; r < kNumWords; ++r) {
      p[r] *= kNumWords;
      (p[r] < 1.0 ? small : large).push_back(r);
    }
    while (!small.empty() && !large.empty()) {
      const uint32_t s = small.back();
      small.pop_back();
      const uint32_t l = large.back();
      table_[s] = {static_cast<float>(p[s]), Word(l)};
      p[l] -= 1.0 - p[s];
      if (p[l] < 1.0) {
        large.pop_back();
        small.push_back(l);
      }
    }
    for (uint32_t r : small) table_[r] = {1.0f, Word(r)};
    for (uint32_t r : large) table_[r] = {1.0f, Word(r)};
  }
  uint32_t Draw(SplitMix64& rng) const {
    const uint64_t u = rng.Next();
    const auto r = static_cast<uint32_t>(((u >> 32) * kNumWords) >> 32);
    const Column& c = table_[r];
    return static_cast<float>(u & 0xffffff) * 0x1.0p-24f < c.prob ? Word(r) : c.alias;
  }
  double unbalance() const { return unbalance_; }
  double top_probability() const { return top_probability_; }

 private:
  struct Column {
    float prob;
    uint32_t alias;  // as a word id
  };
  // Rank -> word id: a fixed bijection of [0, 10^6) (the multiplier is prime to 10^6), so the
  // frequent words are spread over the id space as a tree's leaves would be.
  static uint32_t Word(uint32_t rank) {
    return static_cast<uint32_t>((uint64_t{rank} * 738'677 + 12'345) % kNumWords);
  }
  std::vector<Column> table_;
  double unbalance_ = 0.0;  // Jegou's u = V sum p_i^2: 1 for uniform words
  double top_probability_ = 0.0;
};

// Document `k`, always the same words: draws until 300..600 distinct words.
class DocGenerator {
 public:
  explicit DocGenerator(const ZipfWords& zipf) : zipf_(zipf), seen_(kSeenSlots) {}
  const std::vector<uint32_t>& Make(uint64_t k) {
    SplitMix64 rng(kSeed * 0x9e3779b97f4a7c15ULL + k);
    const int distinct_target =
        kMinDistinct + static_cast<int>(rng.Below(kMaxDistinct - kMinDistinct + 1));
    std::fill(seen_.begin(), seen_.end(), kEmpty);
    words_.clear();
    distinct_.clear();
    int distinct = 0;
    while (distinct < distinct_target) {
      const uint32_t w = zipf_.Draw(rng);
      words_.push_back(w);
      // Small open-addressing set (fits L1): is w new in this document?
      uint32_t h = (w * 2'654'435'761u) >> (32 - kSeenBits);
      while (seen_[h] != kEmpty && seen_[h] != w) h = (h + 1) & (kSeenSlots - 1);
      if (seen_[h] == kEmpty) {
        seen_[h] = w;
        distinct_.push_back(w);
        ++distinct;
      }
    }
    return words_;
  }
  // The distinct words of the last document made.
  const std::vector<uint32_t>& distinct() const { return distinct_; }

 private:
  static constexpr int kSeenBits = 11;  // 2048 slots for at most 600 words
  static constexpr uint32_t kSeenSlots = 1u << kSeenBits;
  static constexpr uint32_t kEmpty = 0xffffffffu;
  const ZipfWords& zipf_;
  std::vector<uint32_t> seen_;
  std::vector<uint32_t> words_;
  std::vector<uint32_t> distinct_;
};

struct TermCount {
  uint32_t word;
  uint32_t tf;
};

std::vector<TermCount> CountTerms(std::vector<uint32_t> words) {
  std::sort(words.begin(), words.end());
  std::vector<TermCount> terms;
  for (uint32_t w : words) {
    if (!terms.empty() && terms.back().word == w) {
      ++terms.back().tf;
    } else {
      terms.push_back({w, 1});
    }
  }
  return terms;
}

// The original approach with its IDF bug fixed (same table as the index, so the two must
// agree): every document is a stored, normalized sparse vector, and a query computes the full
// L1 distance to each of them. Stored flat (one array), which is kinder to it than the original
// per-document containers.
class LinearScan {
 public:
  struct Entry {
    uint32_t word;
    float weight;
  };
  LinearScan(const std::vector<double>& idf, size_t num_docs, DocGenerator& gen) : idf_(idf) {
    offsets_.reserve(num_docs + 1);
    offsets_.push_back(0);
    for (size_t k = 0; k < num_docs; ++k) {
      Normalize(CountTerms(gen.Make(k)), &entries_);
      offsets_.push_back(entries_.size());
    }
  }
  // Best (distance, doc) of the top kTopN; ties by doc.
  std::vector<std::pair<float, uint64_t>> Query(const std::vector<uint32_t>& words) const {
    std::vector<Entry> q;
    Normalize(CountTerms(words), &q);
    std::vector<std::pair<float, uint64_t>> scores;
    scores.reserve(offsets_.size() - 1);
    for (size_t k = 0; k + 1 < offsets_.size(); ++k) {
      const Entry* d = entries_.data() + offsets_[k];
      const Entry* d_end = entries_.data() + offsets_[k + 1];
      float l1 = 0.0f;
      size_t i = 0;
      while (i < q.size() || d != d_end) {
        if (d == d_end || (i < q.size() && q[i].word < d->word)) {
          l1 += q[i++].weight;
        } else if (i == q.size() || d->word < q[i].word) {
          l1 += (d++)->weight;
        } else {
          l1 += std::abs(q[i++].weight - (d++)->weight);
        }
      }
      scores.emplace_back(l1, k);
    }
    const size_t n = std::min(kTopN, scores.size());
    std::partial_sort(scores.begin(), scores.begin() + static_cast<std::ptrdiff_t>(n),
                      scores.end());
    scores.resize(n);
    return scores;
  }
  size_t Bytes() const {
    return entries_.capacity() * sizeof(Entry) + offsets_.capacity() * sizeof(size_t);
  }

 private:
  void Normalize(const std::vector<TermCount>& terms, std::vector<Entry>* out) const {
    double norm = 0.0;
    for (const TermCount& t : terms) norm += t.tf * idf_[t.word];
    for (const TermCount& t : terms) {
      if (idf_[t.word] > 0.0 && norm > 0.0) {
        out->push_back({t.word, static_cast<float>(t.tf * idf_[t.word] / norm)});
      }
    }
  }
  const std::vector<double>& idf_;
  std::vector<Entry> entries_;
  std::vector<size_t> offsets_;
};

struct Sweep {
  double zipf;      // exponent of the word distribution
  size_t max_docs;  // 1k, 10k, ... up to this
};

struct Options {
  // The stress distribution to 1M documents, a milder one to 100k: two 1M builds take
  // longer than the ~8 minutes this benchmark may run on the shared 2-core machine.
  std::vector<Sweep> sweeps = {{0.8, 1'000'000}, {0.6, 100'000}};
  size_t linear_max = 100'000;
  // Bulk load by default: RefreshIdf runs once per point instead of at every 10 % of growth
  // (which would cost ~11 refreshes of the final size; refresh_s shows one).
  double refresh_fraction = std::numeric_limits<double>::infinity();
};

// "ZIPF:MAX_DOCS[,ZIPF:MAX_DOCS...]", e.g. "0.8:1000000,0.6:100000"; nullopt when the text is
// not that.
std::optional<std::vector<Sweep>> ParseSweeps(const std::string& text) {
  std::vector<Sweep> sweeps;
  const char* c = text.c_str();
  while (true) {
    char* end = nullptr;
    Sweep sweep{std::strtod(c, &end), 0};
    if (end == c || *end != ':' || !std::isdigit(static_cast<unsigned char>(end[1]))) {
      return std::nullopt;
    }
    c = end + 1;
    sweep.max_docs = std::strtoull(c, &end, 10);
    sweeps.push_back(sweep);
    if (*end == '\0') return sweeps;
    if (*end != ',') return std::nullopt;
    c = end + 1;
  }
}

// The sweeps as --sweeps spells them, for --help ("%g" may round: the defaults are not read back).
std::string SweepsText(const std::vector<Sweep>& sweeps) {
  std::string text;
  for (const Sweep& sweep : sweeps) {
    char item[64];
    std::snprintf(item, sizeof(item), "%s%g:%zu", text.empty() ? "" : ",", sweep.zipf,
                  sweep.max_docs);
    text += item;
  }
  return text;
}

// nullopt: go on; otherwise main's exit code (0 after --help, 2 after CLI11's message).
std::optional<int> ParseArgs(int argc, char** argv, Options* o) {
  CLI::App app{"bench_index: InvertedIndex scoring time and memory vs a linear L1 scan"};
  std::string sweeps = SweepsText(o->sweeps);
  const CLI::Option* sweeps_flag =
      app.add_option("--sweeps", sweeps,
                     "per sweep, the Zipf exponent and the largest index (1k, 10k, ... up to it)")
          ->check(CLI::Validator(
              [](std::string& value) -> std::string {
                return ParseSweeps(value) ? "" : "'" + value + "' is not ZIPF:MAX_DOCS[,...]";
              },
              ""))
          ->type_name("ZIPF:MAX_DOCS[,...]")
          ->capture_default_str();
  app.add_option("--linear_max", o->linear_max, "documents up to which the linear scan runs")
      ->capture_default_str();
  app.add_option("--refresh_fraction", o->refresh_fraction,
                 "InvertedIndex idf_refresh_fraction (inf: RefreshIdf once per point)")
      ->capture_default_str();
  if (const std::optional<int> exit_code = odu::bench::ParseFlags(app, argc, argv)) {
    return exit_code;
  }
  if (sweeps_flag->count() > 0) o->sweeps = *ParseSweeps(sweeps);
  return std::nullopt;
}

// A point's queries: noisy views of random stored documents.
struct Queries {
  std::vector<std::vector<uint32_t>> words;
  std::vector<uint64_t> sources;  // the document each one is a view of
};

// kNumQueries queries of the first `point` documents; `rng` goes on to draw the removals.
Queries MakeQueries(size_t point, const ZipfWords& zipf, DocGenerator& query_gen, SplitMix64& rng) {
  Queries queries;
  for (int i = 0; i < kNumQueries; ++i) {
    const uint64_t src = rng.Below(static_cast<uint32_t>(point));
    std::vector<uint32_t> q;
    for (uint32_t w : query_gen.Make(src)) {
      if (q.size() < kQueryWords && rng.Uniform() < kQueryOverlap) q.push_back(w);
    }
    SplitMix64 fresh(rng.Next());
    while (q.size() < kQueryWords) q.push_back(zipf.Draw(fresh));
    queries.words.push_back(std::move(q));
    queries.sources.push_back(src);
  }
  return queries;
}

// Postings a query walks, on average: its distinct words' document frequencies (all idf > 0
// here unless a word is in every document).
double TouchedPostings(const Queries& queries, const std::vector<uint32_t>& doc_freq,
                       size_t point) {
  double touched = 0.0;
  for (const auto& q : queries.words) {
    for (const TermCount& t : CountTerms(q)) {
      if (doc_freq[t.word] < point) touched += doc_freq[t.word];
    }
  }
  return touched / kNumQueries;
}

// The index's times, kRepetitions x kNumQueries in that order, and its hits for each query.
struct IndexTimes {
  std::vector<double> ms;
  std::vector<std::vector<InvertedIndex::Hit>> hits;
};

IndexTimes TimeIndex(const InvertedIndex& idx, const Queries& queries) {
  IndexTimes out;
  out.hits.resize(kNumQueries);
  for (int rep = 0; rep < kRepetitions; ++rep) {
    for (int i = 0; i < kNumQueries; ++i) {
      const auto a = Clock::now();
      out.hits[i] = idx.Query(queries.words[i], kTopN);
      out.ms.push_back(1e3 * Seconds(a, Clock::now()));
    }
  }
  return out;
}

// Removes and re-adds documents that no query came from; the count moves by far less than
// idf_refresh_fraction, so no refresh hides in these times, and the table stays. The Remove
// times in us; nullopt when a re-add failed.
std::optional<std::vector<double>> TimeRemoves(InvertedIndex& idx, DocGenerator& gen,
                                               SplitMix64& rng, size_t point,
                                               const std::vector<uint64_t>& sources) {
  std::vector<double> remove_us;
  for (int i = 0; i < kNumRemoves; ++i) {
    const uint64_t victim = rng.Below(static_cast<uint32_t>(point));
    if (std::find(sources.begin(), sources.end(), victim) != sources.end()) continue;
    const auto a = Clock::now();
    if (!idx.Remove(victim).ok()) continue;  // drawn twice
    remove_us.push_back(1e6 * Seconds(a, Clock::now()));
    if (!idx.Add(victim, gen.Make(victim)).ok()) return std::nullopt;
  }
  return remove_us;
}

// The baseline's columns: its median ms a query, its ratio to the index, its agreement.
struct LinearColumns {
  char ms[32] = "skipped";
  char ratio[32] = "-";
  char agree[32] = "-";
};

// The baseline over the first `point` documents, same table: idf_i = ln(N / max(1, n_i)).
// Timed on the first kNumLinearQueries queries, against the index's times on those same ones.
LinearColumns TimeLinear(const ZipfWords& zipf, size_t point, const std::vector<uint32_t>& doc_freq,
                         const Queries& queries, const IndexTimes& index) {
  std::vector<double> idf(kNumWords);
  for (uint32_t w = 0; w < kNumWords; ++w) {
    idf[w] = std::log(static_cast<double>(point) / std::max<uint32_t>(1, doc_freq[w]));
  }
  DocGenerator linear_gen(zipf);
  LinearScan linear(idf, point, linear_gen);
  std::vector<double> linear_ms;
  std::vector<double> index_subset_ms;
  int agree = 0;
  for (int rep = 0; rep < kRepetitions; ++rep) {
    for (int i = 0; i < kNumLinearQueries; ++i) {
      index_subset_ms.push_back(
          index.ms[static_cast<size_t>(rep) * kNumQueries + static_cast<size_t>(i)]);
      const auto a = Clock::now();
      const auto hits = linear.Query(queries.words[i]);
      linear_ms.push_back(1e3 * Seconds(a, Clock::now()));
      if (rep == 0 && !hits.empty() && !index.hits[i].empty() &&
          hits[0].second == index.hits[i][0].doc_id &&
          std::abs(hits[0].first - index.hits[i][0].distance) < 1e-4f) {
        ++agree;
      }
    }
  }
  LinearColumns out;
  const double lin = Median(linear_ms);
  std::snprintf(out.ms, sizeof(out.ms), "%.2f", lin);
  std::snprintf(out.ratio, sizeof(out.ratio), "%.0fx", lin / Median(index_subset_ms));
  std::snprintf(out.agree, sizeof(out.agree), "%d/%d", agree, kNumLinearQueries);
  return out;
}

// One sweep 1k..max_docs for one word distribution; prints its table. False on an error.
bool RunSweep(const Options& opt, double exponent, size_t max_docs) {
  const ZipfWords zipf(exponent);
  DocGenerator gen(zipf);
  DocGenerator query_gen(zipf);
  std::vector<uint32_t> doc_freq(kNumWords, 0);  // bench-side, for the baseline's table

  std::printf("\nZipf s=%.2f: top word p=%.4f, unbalance u = V*sum(p_i^2) = %.0f (1 = uniform)\n",
              exponent, zipf.top_probability(), zipf.unbalance());
  std::printf("%9s %12s %8s %8s %9s %9s %10s %10s %7s %9s %9s %9s %11s %8s %6s\n", "docs",
              "postings", "post/doc", "build_s", "refresh_s", "remove_us", "touched/q",
              "index_ms/q", "self@1", "MemB/doc", "RSS+_MB", "RSS/doc", "linear_ms/q", "lin/idx",
              "agree");

  InvertedIndex::Options index_options;
  index_options.idf_refresh_fraction = opt.refresh_fraction;
  auto index = InvertedIndex::Create(kNumWords, index_options);
  if (!index.ok()) {
    std::fprintf(stderr, "%s\n", index.status().ToString().c_str());
    return false;
  }
  InvertedIndex& idx = **index;
  malloc_trim(0);
  const size_t rss0 = RssBytes();

  size_t num_docs = 0;
  double build_seconds = 0.0;
  for (size_t point = 1000; point <= max_docs; point *= 10) {
    for (; num_docs < point; ++num_docs) {
      const std::vector<uint32_t>& words = gen.Make(num_docs);
      const auto a = Clock::now();
      const absl::Status s = idx.Add(num_docs, words);
      build_seconds += Seconds(a, Clock::now());
      if (!s.ok()) {
        std::fprintf(stderr, "%s\n", s.ToString().c_str());
        return false;
      }
      for (uint32_t w : gen.distinct()) ++doc_freq[w];
    }
    const auto t1 = Clock::now();
    idx.RefreshIdf();
    const auto t2 = Clock::now();
    const size_t rss = RssBytes();
    SplitMix64 rng(kSeed + point);
    const Queries queries = MakeQueries(point, zipf, query_gen, rng);
    const double touched = TouchedPostings(queries, doc_freq, point);
    const IndexTimes index_times = TimeIndex(idx, queries);
    int self_at_1 = 0;
    for (int i = 0; i < kNumQueries; ++i) {
      const std::vector<InvertedIndex::Hit>& hits = index_times.hits[i];
      self_at_1 += !hits.empty() && hits[0].doc_id == queries.sources[i];
    }
    const std::optional<std::vector<double>> remove_us =
        TimeRemoves(idx, gen, rng, point, queries.sources);
    if (!remove_us) return false;

    const double memory_per_doc = static_cast<double>(idx.MemoryBytes()) / point;
    const double rss_mb = static_cast<double>(rss - rss0) / (1 << 20);
    const double rss_per_doc = static_cast<double>(rss - rss0) / point;
    const LinearColumns linear = point <= opt.linear_max
                                     ? TimeLinear(zipf, point, doc_freq, queries, index_times)
                                     : LinearColumns{};
    malloc_trim(0);

    std::printf(
        "%9zu %12zu %8.0f %8.1f %9.2f %9.0f %10.0f %10.3f %5d/%-2d %9.0f %9.0f %9.0f %11s "
        "%8s %6s\n",
        point, idx.NumPostings(), static_cast<double>(idx.NumPostings()) / point, build_seconds,
        Seconds(t1, t2), Median(*remove_us), touched, Median(index_times.ms), self_at_1,
        kNumQueries, memory_per_doc, rss_mb, rss_per_doc, linear.ms, linear.ratio, linear.agree);
    std::fflush(stdout);
  }
  return true;
}

}  // namespace

int Main(int argc, char** argv) {
  Options opt;
  if (const std::optional<int> exit_code = ParseArgs(argc, argv, &opt)) return *exit_code;
  const auto t_start = Clock::now();
  std::printf(
      "bench_index: %u words; documents of %d-%d distinct Zipf words; queries of %zu words "
      "(%.0f%% of a stored document's, the rest fresh), top %zu.\nTimes: median of %d "
      "repetitions x %d queries, wall clock. Index: stop_word_fraction 1, "
      "idf_refresh_fraction %g; RefreshIdf at each point (the baseline uses the same table).\n",
      kNumWords, kMinDistinct, kMaxDistinct, kQueryWords, kQueryOverlap * 100, kTopN, kRepetitions,
      kNumQueries, opt.refresh_fraction);
  for (const Sweep& sweep : opt.sweeps) {
    if (!RunSweep(opt, sweep.zipf, sweep.max_docs)) return 1;
    malloc_trim(0);
  }
  std::printf(
      "\nbuild_s: cumulative Add time (with the automatic refreshes, if any); refresh_s: one "
      "RefreshIdf; remove_us: median Remove (order-preserving erase in each posting list);\n"
      "touched/q: postings a query walks; self@1: queries whose source document came first; "
      "MemB/doc: MemoryBytes()/docs; RSS+: resident growth since the empty index;\nlinear: "
      "the original full L1 scan over stored vectors (skipped above %zu documents); agree: "
      "same top-1 document and distance (1e-4) as the index.\nTotal %.0f s.\n",
      opt.linear_max, Seconds(t_start, Clock::now()));
  return 0;
}

int main(int argc, char** argv) {
  return odu::bench::GuardedMain("bench_index", [&] { return Main(argc, argv); });
}
