#include "odu/core/inverted_index.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <map>
#include <memory>
#include <random>
#include <span>
#include <thread>
#include <vector>

namespace odu::core {
namespace {

using Doc = std::vector<uint32_t>;

constexpr float kTolerance = 1e-5f;
// idf_refresh_fraction that never refreshes by itself (after the first document).
constexpr double kNever = std::numeric_limits<double>::infinity();

std::unique_ptr<InvertedIndex> MakeIndex(uint32_t num_words, double stop_word_fraction = 1.0,
                                         double idf_refresh_fraction = 0.1) {
  InvertedIndex::Options options;
  options.stop_word_fraction = stop_word_fraction;
  options.idf_refresh_fraction = idf_refresh_fraction;
  auto index = InvertedIndex::Create(num_words, options);
  EXPECT_TRUE(index.ok()) << index.status();
  return std::move(index).value();
}

// Words with a skewed (Zipf-like) frequency, so that some are in most documents, some in one,
// and term frequencies above 1 occur.
class DocGenerator {
 public:
  DocGenerator(uint32_t num_words, uint64_t seed) : num_words_(num_words), rng_(seed) {
    std::vector<double> weights(num_words);
    for (uint32_t r = 0; r < num_words; ++r) weights[r] = 1.0 / std::pow(r + 1.0, 0.9);
    zipf_ = std::discrete_distribution<uint32_t>(weights.begin(), weights.end());
  }
  Doc Make(int min_len, int max_len) {
    std::uniform_int_distribution<int> len(min_len, max_len);
    Doc doc(static_cast<size_t>(len(rng_)));
    for (uint32_t& w : doc) w = zipf_(rng_);
    return doc;
  }
  // Half of `doc`'s words and as many fresh ones: a noisy second view of the same object.
  Doc Perturb(const Doc& doc) {
    Doc out;
    std::bernoulli_distribution keep(0.5);
    for (uint32_t w : doc) {
      if (keep(rng_)) out.push_back(w);
    }
    const size_t fresh = doc.size() - out.size();
    for (size_t i = 0; i < fresh; ++i) out.push_back(zipf_(rng_));
    return out;
  }
  std::mt19937_64& rng() { return rng_; }
  uint32_t num_words() const { return num_words_; }

 private:
  uint32_t num_words_;
  std::mt19937_64 rng_;
  std::discrete_distribution<uint32_t> zipf_;
};

std::vector<InvertedIndex::Hit> QueryAll(const InvertedIndex& index, const Doc& q) {
  return index.Query(q, index.NumDocuments() + 1);
}

float DistanceOrDie(const InvertedIndex& index, const Doc& q, uint64_t id) {
  absl::StatusOr<float> d = index.Distance(q, id);
  EXPECT_TRUE(d.ok()) << d.status();
  return d.value_or(-1.0f);
}

// Every hit's distance equals the brute-force one; every document not returned is at 2; hits
// are in [0, 2], ascending, ties by id.
void ExpectQueryMatchesBruteForce(const InvertedIndex& index, const std::map<uint64_t, Doc>& docs,
                                  const Doc& q) {
  const std::vector<InvertedIndex::Hit> hits = QueryAll(index, q);
  std::map<uint64_t, float> returned;
  for (size_t i = 0; i < hits.size(); ++i) {
    const auto& h = hits[i];
    EXPECT_GE(h.distance, 0.0f);
    EXPECT_LE(h.distance, 2.0f);
    if (i > 0) {
      EXPECT_TRUE(hits[i - 1].distance < h.distance ||
                  (hits[i - 1].distance == h.distance && hits[i - 1].doc_id < h.doc_id));
    }
    EXPECT_TRUE(returned.emplace(h.doc_id, h.distance).second) << "returned twice: " << h.doc_id;
  }
  for (const auto& [id, doc] : docs) {
    const float brute = DistanceOrDie(index, q, id);
    const auto it = returned.find(id);
    if (it == returned.end()) {
      EXPECT_EQ(brute, 2.0f) << "document " << id << " missing from the result";
    } else {
      EXPECT_NEAR(it->second, brute, kTolerance) << "document " << id;
    }
  }
}

void ExpectSameResults(const InvertedIndex& a, const InvertedIndex& b, const Doc& q) {
  const auto ha = QueryAll(a, q);
  const auto hb = QueryAll(b, q);
  ASSERT_EQ(ha.size(), hb.size());
  for (size_t i = 0; i < ha.size(); ++i) {
    EXPECT_EQ(ha[i].doc_id, hb[i].doc_id) << "rank " << i;
    EXPECT_NEAR(ha[i].distance, hb[i].distance, 1e-6f) << "rank " << i;
  }
}

TEST(InvertedIndexOptionsTest, ValidateNamesTheBadValue) {
  InvertedIndex::Options options;
  EXPECT_TRUE(options.Validate().ok());
  options.stop_word_fraction = 0.0;
  EXPECT_EQ(options.Validate().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(options.Validate().message().find("stop_word_fraction is 0"), std::string::npos)
      << options.Validate();
  options.stop_word_fraction = 1.5;
  EXPECT_NE(options.Validate().message().find("1.5"), std::string::npos);
  options.stop_word_fraction = std::nan("");
  EXPECT_FALSE(options.Validate().ok());
  options.stop_word_fraction = 1.0;
  options.idf_refresh_fraction = -0.25;
  EXPECT_NE(options.Validate().message().find("idf_refresh_fraction is -0.25"), std::string::npos)
      << options.Validate();
  options.idf_refresh_fraction = std::nan("");
  EXPECT_FALSE(options.Validate().ok());
  options.idf_refresh_fraction = kNever;  // refresh on demand only
  EXPECT_TRUE(options.Validate().ok());

  options.idf_refresh_fraction = -1.0;
  EXPECT_EQ(InvertedIndex::Create(10, options).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(InvertedIndex::Create(0, {}).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(InvertedIndexTest, ErrorsLeaveTheIndexUnchanged) {
  auto index = MakeIndex(100);
  ASSERT_TRUE(index->Add(1, Doc{1, 2, 3}).ok());
  ASSERT_TRUE(index->Add(2, Doc{3, 4}).ok());
  const size_t postings = index->NumPostings();

  absl::Status s = index->Add(1, Doc{5});
  EXPECT_EQ(s.code(), absl::StatusCode::kAlreadyExists) << s;
  s = index->Add(3, Doc{});
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  s = index->Add(3, Doc{5, 100});
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_NE(s.message().find("100"), std::string::npos) << s;
  EXPECT_EQ(index->NumDocuments(), 2u);
  EXPECT_EQ(index->NumPostings(), postings);
  EXPECT_TRUE(index->Add(3, Doc{5, 6}).ok());  // the failed id was not taken

  EXPECT_EQ(index->Remove(42).code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(index->Distance(Doc{1}, 42).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(index->Distance(Doc{1, 100}, 1).status().code(), absl::StatusCode::kInvalidArgument);
  ASSERT_TRUE(index->Remove(3).ok());
  EXPECT_EQ(index->Remove(3).code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(index->NumWords(), 100u);
}

TEST(InvertedIndexTest, InvertedFileEqualsBruteForce) {
  for (const double stop : {1.0, 0.3}) {
    for (const double refresh : {0.1, kNever}) {
      SCOPED_TRACE(::testing::Message() << "stop " << stop << " refresh " << refresh);
      DocGenerator gen(3000, 7);
      auto index = MakeIndex(3000, stop, refresh);
      std::map<uint64_t, Doc> docs;
      for (uint64_t id = 0; id < 300; ++id) {
        docs[id * 7 + 3] = gen.Make(5, 150);
        ASSERT_TRUE(index->Add(id * 7 + 3, docs[id * 7 + 3]).ok());
        if (id == 150) index->RefreshIdf();  // later documents: added under an older table
      }
      for (int trial = 0; trial < 60; ++trial) {
        const Doc q = trial % 2 == 0 ? gen.Make(1, 300) : gen.Perturb(docs[(trial % 300) * 7 + 3]);
        ExpectQueryMatchesBruteForce(*index, docs, q);
      }
    }
  }
}

// More documents than one accumulator block (64 Ki slots) of Query, with posting lists
// spanning all of them.
TEST(InvertedIndexTest, InvertedFileEqualsBruteForceAcrossBlocks) {
  DocGenerator gen(400, 29);
  auto index = MakeIndex(400, 1.0, kNever);
  std::map<uint64_t, Doc> docs;
  for (uint64_t id = 0; id < 140'000; ++id) {
    docs[id] = gen.Make(2, 6);
    ASSERT_TRUE(index->Add(id, docs[id]).ok());
  }
  index->RefreshIdf();
  for (int trial = 0; trial < 4; ++trial) {
    ExpectQueryMatchesBruteForce(*index, docs, gen.Make(5, 40));
  }
}

TEST(InvertedIndexTest, EveryDocumentFindsItselfFirst) {
  DocGenerator gen(5000, 11);
  auto index = MakeIndex(5000);
  std::vector<Doc> docs;
  for (uint64_t id = 0; id < 200; ++id) {
    docs.push_back(gen.Make(30, 200));
    ASSERT_TRUE(index->Add(id, docs.back()).ok());
  }
  for (uint64_t id = 0; id < docs.size(); ++id) {
    // Same bag in another order: order must not matter.
    Doc shuffled = docs[id];
    std::shuffle(shuffled.begin(), shuffled.end(), gen.rng());
    const auto hits = index->Query(shuffled, 3);
    ASSERT_FALSE(hits.empty());
    EXPECT_EQ(hits[0].doc_id, id);
    EXPECT_NEAR(hits[0].distance, 0.0f, kTolerance);
    if (hits.size() > 1) {
      EXPECT_GT(hits[1].distance, 0.1f);
    }
  }
}

// The hand-computed IDF policy: a word unseen at the last refresh gets ln(N_refresh), and a
// document added between refreshes is weighted with the same table as the old ones.
TEST(InvertedIndexTest, IdfPolicyByHand) {
  auto index = MakeIndex(10, 1.0, kNever);
  ASSERT_TRUE(index->Add(1, Doc{0, 1}).ok());  // refreshes by itself: the table was empty
  ASSERT_TRUE(index->Add(2, Doc{0, 2}).ok());
  index->RefreshIdf();  // N=2: idf0 = 0, idf1 = idf2 = ln 2, unseen words ln 2
  ASSERT_TRUE(index->Add(3, Doc{1, 3}).ok());  // no refresh: idf3 = ln 2 (unseen at refresh)

  auto hits = index->Query(Doc{1}, 10);
  ASSERT_EQ(hits.size(), 2u);
  EXPECT_EQ(hits[0].doc_id, 1u);  // word 0 has idf 0, so doc 1 is (0, 1)
  EXPECT_NEAR(hits[0].distance, 0.0f, kTolerance);
  EXPECT_EQ(hits[1].doc_id, 3u);  // (ln2, ln2) normalized: (0.5, 0.5)
  EXPECT_NEAR(hits[1].distance, 1.0f, kTolerance);
  // The new document finds itself at 0 before any refresh.
  hits = index->Query(Doc{3, 1}, 1);
  ASSERT_EQ(hits.size(), 1u);
  EXPECT_EQ(hits[0].doc_id, 3u);
  EXPECT_NEAR(hits[0].distance, 0.0f, kTolerance);

  index->RefreshIdf();  // N=3: idf0 = idf1 = ln 1.5, idf2 = idf3 = ln 3
  const double a = std::log(1.5);
  const double b = std::log(3.0);
  hits = index->Query(Doc{1}, 10);
  ASSERT_EQ(hits.size(), 2u);
  EXPECT_EQ(hits[0].doc_id, 1u);
  EXPECT_NEAR(hits[0].distance, 1.0f, kTolerance);
  EXPECT_EQ(hits[1].doc_id, 3u);
  EXPECT_NEAR(hits[1].distance, 2.0 * b / (a + b), kTolerance);
}

TEST(InvertedIndexTest, AfterRefreshEqualsFreshBuild) {
  DocGenerator gen(2000, 3);
  auto grown = MakeIndex(2000);  // default: refreshes by itself as it grows
  std::map<uint64_t, Doc> docs;
  for (uint64_t id = 0; id < 400; ++id) {
    docs[id] = gen.Make(10, 120);
    ASSERT_TRUE(grown->Add(id, docs[id]).ok());
    if (id % 5 == 4) {  // churn: removes interleaved with adds
      const uint64_t victim = id - 3;
      ASSERT_TRUE(grown->Remove(victim).ok());
      docs.erase(victim);
    }
  }
  grown->RefreshIdf();

  auto fresh = MakeIndex(2000);
  for (auto it = docs.rbegin(); it != docs.rend(); ++it) {  // other order, other slots
    ASSERT_TRUE(fresh->Add(it->first, it->second).ok());
  }
  fresh->RefreshIdf();

  EXPECT_EQ(grown->NumDocuments(), fresh->NumDocuments());
  EXPECT_EQ(grown->NumPostings(), fresh->NumPostings());
  for (int trial = 0; trial < 50; ++trial) {
    const Doc q = trial % 2 ? gen.Make(1, 200) : gen.Perturb(docs.begin()->second);
    ExpectSameResults(*grown, *fresh, q);
  }
}

// A bulk load with refreshes off and one RefreshIdf at the end (the server's start-up) scores
// exactly as an index that refreshed as it grew; and the fraction can be set back afterwards.
TEST(InvertedIndexTest, BulkLoadWithoutRefreshesEqualsGrownIndex) {
  DocGenerator gen(2000, 5);
  auto grown = MakeIndex(2000);
  auto bulk = MakeIndex(2000);
  bulk->SetIdfRefreshFraction(std::numeric_limits<double>::infinity());
  std::vector<Doc> docs;
  for (uint64_t id = 0; id < 300; ++id) {
    docs.push_back(gen.Make(10, 120));
    ASSERT_TRUE(grown->Add(id, docs.back()).ok());
    ASSERT_TRUE(bulk->Add(id, docs.back()).ok());
  }
  grown->RefreshIdf();
  bulk->RefreshIdf();
  for (int trial = 0; trial < 30; ++trial) {
    ExpectSameResults(*grown, *bulk, trial % 2 ? gen.Make(1, 200) : gen.Perturb(docs[trial]));
  }
  bulk->SetIdfRefreshFraction(0.1);
  for (uint64_t id = 300; id < 340; ++id) {  // +13 %: both refresh by themselves again
    docs.push_back(gen.Make(10, 120));
    ASSERT_TRUE(grown->Add(id, docs.back()).ok());
    ASSERT_TRUE(bulk->Add(id, docs.back()).ok());
  }
  for (int trial = 0; trial < 30; ++trial) {
    ExpectSameResults(*grown, *bulk, gen.Perturb(docs[300 + trial]));
  }
}

// AddBatch on several threads, then a threaded refresh, scores exactly as Add one by one on
// one thread; long documents (the radix-sorted path) and a vocabulary needing 3 sort passes.
TEST(InvertedIndexTest, AddBatchOnThreadsEqualsAddOneByOne) {
  for (uint32_t num_words : {3000u, (1u << 22) + 1}) {  // 12 and 23 bits: 2 and 3 passes
    DocGenerator gen(num_words, 17);
    auto single = MakeIndex(num_words);
    auto batched = MakeIndex(num_words);
    batched->SetIdfRefreshFraction(kNever);
    batched->SetThreads(3);
    std::vector<Doc> docs;
    std::vector<InvertedIndex::Document> batch;
    for (uint64_t id = 0; id < 400; ++id) docs.push_back(gen.Make(id % 2 ? 10 : 600, 2500));
    // Words far apart in the vocabulary as well (Zipf favours the low ones).
    for (Doc& d : docs) {
      for (size_t i = 0; i < d.size(); i += 7) d[i] = num_words - 1 - d[i];
    }
    for (uint64_t id = 0; id < docs.size(); ++id) {
      ASSERT_TRUE(single->Add(id, docs[id]).ok());
      batch.push_back({id, docs[id]});
    }
    ASSERT_TRUE(batched->AddBatch(std::span(batch).first(150)).ok());
    ASSERT_TRUE(batched->AddBatch(std::span(batch).subspan(150)).ok());
    single->RefreshIdf();
    batched->SetIdfRefreshFraction(0.1);
    batched->RefreshIdf();
    EXPECT_EQ(single->NumPostings(), batched->NumPostings());
    EXPECT_EQ(single->NumDocuments(), batched->NumDocuments());
    std::map<uint64_t, Doc> by_id;
    for (uint64_t id = 0; id < docs.size(); ++id) by_id[id] = docs[id];
    for (int trial = 0; trial < 20; ++trial) {
      const Doc q = trial % 2 ? gen.Make(300, 2000) : gen.Perturb(docs[trial * 7]);
      const auto a = QueryAll(*single, q);
      const auto b = QueryAll(*batched, q);
      ASSERT_EQ(a.size(), b.size());
      for (size_t i = 0; i < a.size(); ++i) {
        EXPECT_EQ(a[i].doc_id, b[i].doc_id) << "rank " << i;
        EXPECT_EQ(a[i].distance, b[i].distance) << "rank " << i;  // bit for bit
      }
      if (trial < 4) ExpectQueryMatchesBruteForce(*batched, by_id, q);
    }
    // Then churn and refresh both again: the threaded in-place rewrite of existing lists and the
    // compaction of removed slots, not only the fill from the forward index.
    for (uint64_t id = 0; id < 200; id += 3) {
      ASSERT_TRUE(single->Remove(id).ok());
      ASSERT_TRUE(batched->Remove(id).ok());
    }
    for (uint64_t id = 400; id < 460; ++id) {
      const Doc d = gen.Make(300, 1500);
      ASSERT_TRUE(single->Add(id, d).ok());
      ASSERT_TRUE(batched->Add(id, d).ok());
    }
    single->RefreshIdf();
    batched->RefreshIdf();
    EXPECT_EQ(single->NumPostings(), batched->NumPostings());
    for (int trial = 0; trial < 10; ++trial) {
      const Doc q = gen.Perturb(docs[200 + trial * 13]);
      const auto a = QueryAll(*single, q);
      const auto b = QueryAll(*batched, q);
      ASSERT_EQ(a.size(), b.size());
      for (size_t i = 0; i < a.size(); ++i) {
        EXPECT_EQ(a[i].doc_id, b[i].doc_id) << "rank " << i;
        EXPECT_EQ(a[i].distance, b[i].distance) << "rank " << i;
      }
    }
  }
}

// A batch with one bad document adds none of them.
TEST(InvertedIndexTest, AddBatchIsAllOrNothing) {
  auto index = MakeIndex(100);
  ASSERT_TRUE(index->Add(7, Doc{1, 2, 3}).ok());
  const Doc good = {4, 5, 6};
  const Doc out_of_range = {4, 100};
  const Doc empty;
  struct Case {
    std::vector<InvertedIndex::Document> batch;
    absl::StatusCode code;
  };
  const std::vector<Case> cases = {
      {{{1, good}, {2, out_of_range}}, absl::StatusCode::kInvalidArgument},
      {{{1, good}, {2, empty}}, absl::StatusCode::kInvalidArgument},
      {{{1, good}, {7, good}}, absl::StatusCode::kAlreadyExists},  // already indexed
      {{{1, good}, {1, good}}, absl::StatusCode::kAlreadyExists},  // twice in the batch
  };
  for (const Case& c : cases) {
    EXPECT_EQ(index->AddBatch(c.batch).code(), c.code);
    EXPECT_EQ(index->NumDocuments(), 1u);
    EXPECT_TRUE(absl::IsNotFound(index->Distance(good, 1).status()));
  }
  EXPECT_TRUE(index->AddBatch({}).ok());
}

// The refresh is automatic once the count has moved by more than idf_refresh_fraction, and
// not before.
TEST(InvertedIndexTest, RefreshesAutomaticallyPastTheFraction) {
  // Refreshes at N = 1, 2, 4, 7 (each time |N - N_refresh| > 0.5 N_refresh).
  std::vector<Doc> docs = {{0, 1}, {1, 2}, {2, 3}, {3, 4}, {4, 5}, {5, 6}, {6, 7}};
  auto index = MakeIndex(10, 1.0, 0.5);
  auto reference = [&](size_t n) {
    auto fresh = MakeIndex(10, 1.0, kNever);
    for (size_t i = 0; i < n; ++i) EXPECT_TRUE(fresh->Add(i, docs[i]).ok());
    fresh->RefreshIdf();
    return fresh;
  };
  for (size_t i = 0; i < 6; ++i) ASSERT_TRUE(index->Add(i, docs[i]).ok());
  // N = 6, table from N = 4: words 5 and 6 were unseen then (idf ln 4, not ln 6).
  auto fresh6 = reference(6);
  const Doc q{4, 5, 6};
  EXPECT_GT(std::abs(DistanceOrDie(*index, q, 4) - DistanceOrDie(*fresh6, q, 4)), 1e-3f);

  ASSERT_TRUE(index->Add(6, docs[6]).ok());
  auto fresh7 = reference(7);
  for (const Doc& d : docs) ExpectSameResults(*index, *fresh7, d);
  ExpectSameResults(*index, *fresh7, q);
}

TEST(InvertedIndexTest, RemovedDocumentIsNeverReturned) {
  DocGenerator gen(1000, 5);
  auto index = MakeIndex(1000, 1.0, kNever);  // no refresh hides a missed posting
  std::map<uint64_t, Doc> docs;
  for (uint64_t id = 0; id < 100; ++id) {
    docs[id] = gen.Make(20, 80);
    ASSERT_TRUE(index->Add(id, docs[id]).ok());
  }
  index->RefreshIdf();
  const size_t postings = index->NumPostings();
  for (uint64_t id = 0; id < 100; id += 3) {
    ASSERT_TRUE(index->Remove(id).ok());
    for (const auto& h : QueryAll(*index, docs[id])) EXPECT_NE(h.doc_id, id);
    EXPECT_EQ(index->Distance(docs[id], id).status().code(), absl::StatusCode::kNotFound);
  }
  EXPECT_LT(index->NumPostings(), postings);
  for (uint64_t id = 0; id < 100; id += 3) docs.erase(id);
  EXPECT_EQ(index->NumDocuments(), docs.size());
  for (const auto& [id, doc] : docs) ExpectQueryMatchesBruteForce(*index, docs, doc);

  index->RefreshIdf();
  auto fresh = MakeIndex(1000, 1.0, kNever);
  for (const auto& [id, doc] : docs) ASSERT_TRUE(fresh->Add(id, doc).ok());
  fresh->RefreshIdf();
  for (const auto& [id, doc] : docs) ExpectSameResults(*index, *fresh, doc);

  // The id can be used again.
  ASSERT_TRUE(index->Add(0, Doc{1, 2, 3}).ok());
  EXPECT_EQ(index->Query(Doc{1, 2, 3}, 1).at(0).doc_id, 0u);
}

TEST(InvertedIndexTest, ChurnCompactsWithoutChangingScores) {
  DocGenerator gen(500, 9);
  auto index = MakeIndex(500, 1.0, kNever);
  std::map<uint64_t, Doc> docs;
  for (uint64_t id = 0; id < 50; ++id) {
    docs[id] = gen.Make(10, 40);
    ASSERT_TRUE(index->Add(id, docs[id]).ok());
  }
  index->RefreshIdf();
  // A sliding window of 50 live documents over 3000 adds: far more removed slots than live
  // ones, so the slots are compacted (and the live documents moved) along the way.
  for (uint64_t id = 50; id < 3050; ++id) {
    docs[id] = gen.Make(10, 40);
    ASSERT_TRUE(index->Add(id, docs[id]).ok());
    ASSERT_TRUE(index->Remove(id - 50).ok());
    docs.erase(id - 50);
    if (id % 700 == 0) {
      for (const auto& [live_id, doc] : docs) ExpectQueryMatchesBruteForce(*index, docs, doc);
    }
  }
  for (const auto& [id, doc] : docs) {
    ExpectQueryMatchesBruteForce(*index, docs, doc);
    const auto hits = index->Query(doc, 1);
    ASSERT_EQ(hits.size(), 1u);
    EXPECT_EQ(hits[0].doc_id, id);
  }
}

TEST(InvertedIndexTest, StopWordsAreSkippedInQueryAndDocuments) {
  // Word 0 is in 6 of 10 documents: a stop word at fraction 0.5.
  auto make = [](double stop) {
    auto index = MakeIndex(100, stop);
    for (uint64_t id = 0; id < 10; ++id) {
      Doc d{static_cast<uint32_t>(10 + id), static_cast<uint32_t>(20 + id)};
      if (id < 6) d.push_back(0);
      EXPECT_TRUE(index->Add(id, d).ok());
    }
    index->RefreshIdf();
    return index;
  };
  auto keep = make(1.0);
  auto stop = make(0.5);
  EXPECT_EQ(keep->Query(Doc{0}, 10).size(), 6u);
  EXPECT_TRUE(stop->Query(Doc{0}, 10).empty());
  EXPECT_EQ(stop->NumPostings(), 20u);  // the stop word has no postings
  // Excluded from both norms: doc 1 = {0, 11, 21} scores as {11, 21}.
  EXPECT_NEAR(DistanceOrDie(*stop, Doc{11, 21}, 1), 0.0f, kTolerance);
  EXPECT_NEAR(DistanceOrDie(*stop, Doc{0, 0, 11, 21}, 1), 0.0f, kTolerance);
  EXPECT_GT(DistanceOrDie(*keep, Doc{11, 21}, 1), 0.01f);
  const auto hits = stop->Query(Doc{0, 11, 21}, 10);
  ASSERT_EQ(hits.size(), 1u);
  EXPECT_EQ(hits[0].doc_id, 1u);
  EXPECT_NEAR(hits[0].distance, 0.0f, kTolerance);
}

// Words move in and out of the scored set between refreshes (stop word or not, in every
// document or not); each refresh must still equal a fresh build.
TEST(InvertedIndexTest, WordsChangingStopStatusAcrossRefreshes) {
  DocGenerator gen(300, 23);
  auto index = MakeIndex(300, 0.4, kNever);
  std::map<uint64_t, Doc> docs;
  uint64_t next_id = 0;
  for (int round = 0; round < 12; ++round) {
    // Odd rounds add documents holding the common words 0..2, even rounds remove them, so
    // their document frequencies swing across 40 % (and word 0 across 100 %).
    if (round % 2 == 1) {
      for (int i = 0; i < 15; ++i) {
        Doc d = gen.Make(3, 20);
        d.insert(d.end(), {0, 1, 2});
        docs[next_id] = d;
        ASSERT_TRUE(index->Add(next_id++, d).ok());
      }
    } else {
      for (int i = 0; i < 15 && !docs.empty(); ++i) {
        auto it = std::find_if(docs.begin(), docs.end(), [](const auto& kv) {
          return std::count(kv.second.begin(), kv.second.end(), 1u) > 0;
        });
        if (it == docs.end()) it = docs.begin();
        ASSERT_TRUE(index->Remove(it->first).ok());
        docs.erase(it);
      }
      for (int i = 0; i < 10; ++i) {
        Doc d = gen.Make(3, 20);
        d.push_back(0);
        docs[next_id] = d;
        ASSERT_TRUE(index->Add(next_id++, d).ok());
      }
    }
    index->RefreshIdf();
    auto fresh = MakeIndex(300, 0.4, kNever);
    for (const auto& [id, doc] : docs) ASSERT_TRUE(fresh->Add(id, doc).ok());
    fresh->RefreshIdf();
    ASSERT_EQ(index->NumPostings(), fresh->NumPostings()) << "round " << round;
    for (const auto& [id, doc] : docs) ExpectSameResults(*index, *fresh, doc);
    ExpectSameResults(*index, *fresh, Doc{0, 1, 2});
  }
}

TEST(InvertedIndexTest, FilterKeepsTheBestPassingDocuments) {
  DocGenerator gen(800, 13);
  auto index = MakeIndex(800);
  std::vector<Doc> docs;
  for (uint64_t id = 0; id < 300; ++id) {
    docs.push_back(gen.Make(10, 60));
    ASSERT_TRUE(index->Add(id, docs.back()).ok());
  }
  const auto even = [](uint64_t id) { return id % 2 == 0; };
  for (int trial = 0; trial < 20; ++trial) {
    const Doc q = gen.Perturb(docs[static_cast<size_t>(trial) * 7 + 1]);  // an odd document
    std::vector<InvertedIndex::Hit> expected;
    for (const auto& h : QueryAll(*index, q)) {
      if (even(h.doc_id)) expected.push_back(h);
    }
    expected.resize(std::min<size_t>(expected.size(), 5));
    const auto got = index->Query(q, 5, even);
    ASSERT_EQ(got.size(), expected.size());
    for (size_t i = 0; i < got.size(); ++i) {
      EXPECT_EQ(got[i].doc_id, expected[i].doc_id);
      EXPECT_EQ(got[i].distance, expected[i].distance);
    }
  }
  EXPECT_TRUE(index->Query(docs[0], 10, [](uint64_t) { return false; }).empty());
}

TEST(InvertedIndexTest, TopNOrderAndTiesById) {
  auto index = MakeIndex(100);
  // Three identical documents, added out of id order, and one that differs.
  ASSERT_TRUE(index->Add(9, Doc{1, 2, 3}).ok());
  ASSERT_TRUE(index->Add(3, Doc{3, 2, 1}).ok());
  ASSERT_TRUE(index->Add(5, Doc{1, 2, 3}).ok());
  ASSERT_TRUE(index->Add(7, Doc{1, 50}).ok());
  ASSERT_TRUE(index->Add(8, Doc{60, 61}).ok());
  index->RefreshIdf();
  auto hits = index->Query(Doc{1, 2, 3}, 10);
  ASSERT_EQ(hits.size(), 4u);  // doc 8 shares no word: never returned
  EXPECT_EQ(hits[0].doc_id, 3u);
  EXPECT_EQ(hits[1].doc_id, 5u);
  EXPECT_EQ(hits[2].doc_id, 9u);
  EXPECT_EQ(hits[3].doc_id, 7u);
  EXPECT_EQ(hits[0].distance, hits[2].distance);
  EXPECT_LT(hits[2].distance, hits[3].distance);
  hits = index->Query(Doc{1, 2, 3}, 2);
  ASSERT_EQ(hits.size(), 2u);
  EXPECT_EQ(hits[0].doc_id, 3u);
  EXPECT_EQ(hits[1].doc_id, 5u);
  EXPECT_TRUE(index->Query(Doc{1, 2, 3}, 0).empty());
  EXPECT_TRUE(index->Query(Doc{}, 10).empty());
  EXPECT_TRUE(index->Query(Doc{70, 71}, 10).empty());
  EXPECT_TRUE(index->Query(Doc{500}, 10).empty());  // out of the vocabulary: ignored
  EXPECT_EQ(index->Query(Doc{1, 2, 3, 500}, 1).at(0).distance, hits[0].distance);
}

// With one document every idf is ln(1/1) = 0, and a document made only of words that are in
// every document has a zero vector: it is at distance 2 from everything and never returned.
TEST(InvertedIndexTest, ZeroVectorsAreAtDistanceTwo) {
  auto index = MakeIndex(100);
  ASSERT_TRUE(index->Add(1, Doc{1, 2}).ok());
  EXPECT_TRUE(index->Query(Doc{1, 2}, 10).empty());
  EXPECT_EQ(DistanceOrDie(*index, Doc{1, 2}, 1), 2.0f);
  EXPECT_EQ(index->NumPostings(), 0u);

  ASSERT_TRUE(index->Add(2, Doc{1, 3}).ok());  // word 1 is in every document
  ASSERT_TRUE(index->Add(3, Doc{1, 4}).ok());
  ASSERT_TRUE(index->Add(4, Doc{1}).ok());
  index->RefreshIdf();
  EXPECT_EQ(DistanceOrDie(*index, Doc{1}, 4), 2.0f);
  EXPECT_EQ(DistanceOrDie(*index, Doc{1, 2}, 4), 2.0f);
  EXPECT_TRUE(index->Query(Doc{1}, 10).empty());
  const auto hits = index->Query(Doc{1, 2}, 10);
  ASSERT_EQ(hits.size(), 1u);
  EXPECT_EQ(hits[0].doc_id, 1u);
  EXPECT_NEAR(hits[0].distance, 0.0f, kTolerance);

  // Removing everything leaves an empty, usable index.
  for (uint64_t id = 1; id <= 4; ++id) ASSERT_TRUE(index->Remove(id).ok());
  EXPECT_EQ(index->NumDocuments(), 0u);
  EXPECT_EQ(index->NumPostings(), 0u);
  EXPECT_TRUE(index->Query(Doc{1, 2}, 10).empty());
  ASSERT_TRUE(index->Add(5, Doc{1, 2}).ok());
  ASSERT_TRUE(index->Add(6, Doc{3, 4}).ok());
  EXPECT_EQ(index->Query(Doc{3, 4}, 10).at(0).doc_id, 6u);
}

TEST(InvertedIndexTest, ConcurrentAndReentrantQueries) {
  DocGenerator gen(2000, 17);
  auto index = MakeIndex(2000);
  std::vector<Doc> docs;
  for (uint64_t id = 0; id < 300; ++id) {
    docs.push_back(gen.Make(20, 100));
    ASSERT_TRUE(index->Add(id, docs.back()).ok());
  }
  std::vector<std::vector<InvertedIndex::Hit>> expected;
  expected.reserve(docs.size());
  for (const Doc& d : docs) expected.push_back(index->Query(d, 5));

  auto check = [&](size_t begin, std::vector<int>* mismatches) {
    for (int round = 0; round < 3; ++round) {
      for (size_t i = begin; i < docs.size(); i += 2) {
        const auto hits = index->Query(docs[i], 5);
        bool same = hits.size() == expected[i].size();
        for (size_t k = 0; same && k < hits.size(); ++k) {
          same = hits[k].doc_id == expected[i][k].doc_id &&
                 hits[k].distance == expected[i][k].distance;
        }
        if (!same) mismatches->push_back(static_cast<int>(i));
      }
    }
  };
  std::vector<int> m0;
  std::vector<int> m1;
  std::thread t0(check, 0, &m0);
  std::thread t1(check, 1, &m1);
  t0.join();
  t1.join();
  EXPECT_TRUE(m0.empty());
  EXPECT_TRUE(m1.empty());

  // A filter that queries the same index on the same thread.
  int inner_ok = 0;
  const auto hits = index->Query(docs[0], 5, [&](uint64_t id) {
    const auto inner = index->Query(docs[id], 1);
    inner_ok += !inner.empty() && inner[0].doc_id == id;
    return true;
  });
  ASSERT_EQ(hits.size(), expected[0].size());
  for (size_t k = 0; k < hits.size(); ++k) {
    EXPECT_EQ(hits[k].doc_id, expected[0][k].doc_id);
    EXPECT_EQ(hits[k].distance, expected[0][k].distance);
  }
  EXPECT_GE(inner_ok, static_cast<int>(hits.size()));
}

TEST(InvertedIndexTest, CountsAndMemory) {
  auto index = MakeIndex(1000);
  const size_t empty = index->MemoryBytes();
  EXPECT_GE(empty, 1000 * (sizeof(std::vector<int>) + 2 * sizeof(float)));
  DocGenerator gen(1000, 19);
  for (uint64_t id = 0; id < 200; ++id) ASSERT_TRUE(index->Add(id, gen.Make(50, 50)).ok());
  index->RefreshIdf();
  EXPECT_EQ(index->NumDocuments(), 200u);
  EXPECT_GT(index->NumPostings(), 200u * 10);
  EXPECT_LE(index->NumPostings(), 200u * 50);
  // At least 8 bytes per posting and per forward entry (as many as postings, or more).
  EXPECT_GE(index->MemoryBytes(), empty + 16 * index->NumPostings());
}

}  // namespace
}  // namespace odu::core
