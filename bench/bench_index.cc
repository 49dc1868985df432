// bench_index: scoring time and memory of the TF-IDF inverted file (odu::core::InvertedIndex)
// as it grows to 1k, 10k, 100k and 1M synthetic documents, side by side with the original
// ODUfinder approach (vt::Database::find: an L1 distance against every stored document
// vector), measured in the same run on the same documents, queries and IDF table.
//
// Synthetic data: a vocabulary of 1M words (K=10, L=6) with Zipf-distributed word
// frequencies (exponent --zipf, default 0.8; rank -> word id through a fixed random
// permutation); each document draws words until it has 300..600 distinct ones (repeats are its
// term frequencies). A query is 1000 words: 40 % of the occurrences of a random stored
// document plus fresh draws, a noisy second view of that object, so the source document should
// come first ("self@1"). Documents are regenerated from their index instead of being kept, so
// the RSS growth is the index's.
//
// Usage: bench_index [--max_docs=1000000] [--zipf=0.8] [--linear_max=100000]
#include <malloc.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <memory>
#include <numeric>
#include <string>
#include <vector>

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

// Zipf over kNumWords ranks, sampled in O(1) with Vose's alias method.
class ZipfWords {
 public:
  explicit ZipfWords(double exponent) : prob_(kNumWords), alias_(kNumWords), word_(kNumWords) {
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
      prob_[s] = static_cast<float>(p[s]);
      alias_[s] = l;
      p[l] -= 1.0 - p[s];
      if (p[l] < 1.0) {
        large.pop_back();
        small.push_back(l);
      }
    }
    for (uint32_t r : small) prob_[r] = 1.0f;
    for (uint32_t r : large) prob_[r] = 1.0f;
    std::iota(word_.begin(), word_.end(), 0u);
    SplitMix64 rng(kSeed ^ 0x5eedULL);
    for (uint32_t i = kNumWords - 1; i > 0; --i) std::swap(word_[i], word_[rng.Below(i + 1)]);
  }
  uint32_t Draw(SplitMix64& rng) const {
    const uint32_t r = rng.Below(kNumWords);
    return word_[rng.Uniform() < prob_[r] ? r : alias_[r]];
  }
  double unbalance() const { return unbalance_; }
  double top_probability() const { return top_probability_; }

 private:
  std::vector<float> prob_;
  std::vector<uint32_t> alias_;
  std::vector<uint32_t> word_;  // rank -> word id
  double unbalance_ = 0.0;      // Jegou's u = V sum p_i^2: 1 for uniform words
  double top_probability_ = 0.0;
};

// Document `k`, always the same words: draws until 300..600 distinct words.
class DocGenerator {
 public:
  explicit DocGenerator(const ZipfWords& zipf) : zipf_(zipf), stamp_(kNumWords, 0) {}
  const std::vector<uint32_t>& Make(uint64_t k) {
    SplitMix64 rng(kSeed * 0x9e3779b97f4a7c15ULL + k);
    const int distinct_target = kMinDistinct + static_cast<int>(rng.Below(kMaxDistinct -
                                                                          kMinDistinct + 1));
    ++generation_;
    words_.clear();
    int distinct = 0;
    while (distinct < distinct_target) {
      const uint32_t w = zipf_.Draw(rng);
      words_.push_back(w);
      if (stamp_[w] != generation_) {
        stamp_[w] = generation_;
        ++distinct;
      }
    }
    return words_;
  }

 private:
  const ZipfWords& zipf_;
  std::vector<uint32_t> stamp_;
  uint32_t generation_ = 0;
  std::vector<uint32_t> words_;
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

struct Options {
  size_t max_docs = 1'000'000;
  double zipf = 0.8;
  size_t linear_max = 100'000;
};

Options ParseArgs(int argc, char** argv) {
  Options o;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const auto value = [&](const char* name) -> const char* {
      const size_t n = std::strlen(name);
      return a.compare(0, n, name) == 0 ? a.c_str() + n : nullptr;
    };
    if (const char* v = value("--max_docs=")) {
      o.max_docs = std::strtoull(v, nullptr, 10);
    } else if (const char* v2 = value("--zipf=")) {
      o.zipf = std::strtod(v2, nullptr);
    } else if (const char* v3 = value("--linear_max=")) {
      o.linear_max = std::strtoull(v3, nullptr, 10);
    } else {
      std::fprintf(stderr, "usage: %s [--max_docs=N] [--zipf=S] [--linear_max=N]\n", argv[0]);
      std::exit(2);
    }
  }
  return o;
}

}  // namespace

int main(int argc, char** argv) {
  const Options opt = ParseArgs(argc, argv);
  const auto t_start = Clock::now();
  const ZipfWords zipf(opt.zipf);
  DocGenerator gen(zipf);
  DocGenerator query_gen(zipf);
  std::vector<uint32_t> doc_freq(kNumWords, 0);  // bench-side, for the baseline's table

  std::printf(
      "bench_index: %u words, Zipf s=%.2f (top word p=%.4f, unbalance u=V*sum(p^2)=%.0f), "
      "documents of %d-%d distinct words, queries of %zu words (%.0f%% from a stored "
      "document), top %zu.\nTimes: median over %d repetitions x %d queries. Index options: "
      "defaults (stop_word_fraction 1, idf_refresh_fraction 0.1); RefreshIdf before each "
      "point so the baseline uses the same table.\n\n",
      kNumWords, opt.zipf, zipf.top_probability(), zipf.unbalance(), kMinDistinct,
      kMaxDistinct, kQueryWords, kQueryOverlap * 100, kTopN, kRepetitions, kNumQueries);
  std::printf(
      "%9s %12s %8s %8s %9s %9s %10s %10s %8s %9s %9s %9s %11s %8s %6s\n", "docs", "postings",
      "post/doc", "build_s", "refresh_s", "remove_us", "touched/q", "index_ms/q", "self@1",
      "MemB/doc", "RSS+_MB", "RSS/doc", "linear_ms/q", "lin/idx", "agree");

  auto index = InvertedIndex::Create(kNumWords, {});
  if (!index.ok()) {
    std::fprintf(stderr, "%s\n", index.status().ToString().c_str());
    return 1;
  }
  InvertedIndex& idx = **index;
  malloc_trim(0);
  const size_t rss0 = RssBytes();

  size_t num_docs = 0;
  double build_seconds = 0.0;
  for (size_t point = 1000; point <= opt.max_docs; point *= 10) {
    const auto t0 = Clock::now();
    for (; num_docs < point; ++num_docs) {
      const std::vector<uint32_t>& words = gen.Make(num_docs);
      if (absl::Status s = idx.Add(num_docs, words); !s.ok()) {
        std::fprintf(stderr, "%s\n", s.ToString().c_str());
        return 1;
      }
      for (const TermCount& t : CountTerms(words)) ++doc_freq[t.word];
    }
    const auto t1 = Clock::now();
    build_seconds += Seconds(t0, t1);
    idx.RefreshIdf();
    const auto t2 = Clock::now();
    const size_t rss = RssBytes();

    // Queries: noisy views of random stored documents.
    SplitMix64 rng(kSeed + point);
    std::vector<std::vector<uint32_t>> queries;
    std::vector<uint64_t> sources;
    for (int i = 0; i < kNumQueries; ++i) {
      const uint64_t src = rng.Below(static_cast<uint32_t>(point));
      std::vector<uint32_t> q;
      for (uint32_t w : query_gen.Make(src)) {
        if (q.size() < kQueryWords && rng.Uniform() < kQueryOverlap) q.push_back(w);
      }
      SplitMix64 fresh(rng.Next());
      while (q.size() < kQueryWords) q.push_back(zipf.Draw(fresh));
      queries.push_back(std::move(q));
      sources.push_back(src);
    }
    // Postings a query walks: its distinct words' document frequencies (all idf > 0 here
    // unless a word is in every document).
    double touched = 0.0;
    for (const auto& q : queries) {
      for (const TermCount& t : CountTerms(q)) {
        if (doc_freq[t.word] < point) touched += doc_freq[t.word];
      }
    }
    touched /= kNumQueries;

    std::vector<double> index_ms;
    std::vector<std::vector<InvertedIndex::Hit>> index_hits(kNumQueries);
    for (int rep = 0; rep < kRepetitions; ++rep) {
      for (int i = 0; i < kNumQueries; ++i) {
        const auto a = Clock::now();
        index_hits[i] = idx.Query(queries[i], kTopN);
        index_ms.push_back(1e3 * Seconds(a, Clock::now()));
      }
    }
    int self_at_1 = 0;
    for (int i = 0; i < kNumQueries; ++i) {
      self_at_1 += !index_hits[i].empty() && index_hits[i][0].doc_id == sources[i];
    }

    // Remove and re-add documents that no query came from; the count moves by far less than
    // idf_refresh_fraction, so no refresh hides in these times.
    std::vector<double> remove_us;
    for (int i = 0; i < kNumRemoves; ++i) {
      const uint64_t victim = rng.Below(static_cast<uint32_t>(point));
      if (std::find(sources.begin(), sources.end(), victim) != sources.end()) continue;
      const auto a = Clock::now();
      if (!idx.Remove(victim).ok()) continue;  // drawn twice
      remove_us.push_back(1e6 * Seconds(a, Clock::now()));
      if (!idx.Add(victim, gen.Make(victim)).ok()) return 1;
    }
    idx.RefreshIdf();

    const double memory_per_doc = static_cast<double>(idx.MemoryBytes()) / point;
    const double rss_mb = static_cast<double>(rss - rss0) / (1 << 20);
    const double rss_per_doc = static_cast<double>(rss - rss0) / point;

    // Baseline, same table: idf_i = ln(N / max(1, n_i)).
    char linear_ms_text[32] = "skipped";
    char ratio_text[32] = "-";
    char agree_text[32] = "-";
    if (point <= opt.linear_max) {
      std::vector<double> idf(kNumWords);
      for (uint32_t w = 0; w < kNumWords; ++w) {
        idf[w] = std::log(static_cast<double>(point) / std::max<uint32_t>(1, doc_freq[w]));
      }
      DocGenerator linear_gen(zipf);
      LinearScan linear(idf, point, linear_gen);
      std::vector<double> linear_ms;
      int agree = 0;
      for (int rep = 0; rep < kRepetitions; ++rep) {
        for (int i = 0; i < kNumQueries; ++i) {
          const auto a = Clock::now();
          const auto hits = linear.Query(queries[i]);
          linear_ms.push_back(1e3 * Seconds(a, Clock::now()));
          if (rep == 0 && !hits.empty() && !index_hits[i].empty() &&
              hits[0].second == index_hits[i][0].doc_id &&
              std::abs(hits[0].first - index_hits[i][0].distance) < 1e-4f) {
            ++agree;
          }
        }
      }
      const double lin = Median(linear_ms);
      std::snprintf(linear_ms_text, sizeof(linear_ms_text), "%.2f", lin);
      std::snprintf(ratio_text, sizeof(ratio_text), "%.0fx", lin / Median(index_ms));
      std::snprintf(agree_text, sizeof(agree_text), "%d/%d", agree, kNumQueries);
    }
    malloc_trim(0);

    std::printf("%9zu %12zu %8.0f %8.1f %9.2f %9.0f %10.0f %10.3f %5d/%-2d %9.0f %9.0f %9.0f %11s "
                "%8s %6s\n",
                point, idx.NumPostings(), static_cast<double>(idx.NumPostings()) / point,
                build_seconds, Seconds(t1, t2), Median(remove_us), touched, Median(index_ms),
                self_at_1, kNumQueries, memory_per_doc, rss_mb, rss_per_doc, linear_ms_text,
                ratio_text, agree_text);
    std::fflush(stdout);
  }
  std::printf(
      "\nbuild_s: cumulative Add time including the automatic refreshes; refresh_s: one "
      "RefreshIdf; remove_us: median Remove (order-preserving erase in each posting list);\n"
      "touched/q: postings a query walks; RSS+: resident growth since the empty index (the "
      "baseline's vectors are built after it is read); linear: full L1 scan over stored "
      "vectors, %s above %zu documents.\nTotal %.0f s.\n",
      "skipped", opt.linear_max, Seconds(t_start, Clock::now()));
  return 0;
}
