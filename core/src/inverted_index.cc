// TF-IDF inverted file; the contract is in odu/core/inverted_index.h.
//
// Layout. Documents live in dense slots. Each slot keeps its raw bag of words as sorted
// (word, tf) pairs (the forward index), which is the only source of truth: every posting weight
// is derived from it and the IDF table, so a refresh can always recompute them and the original
// bug (vectors frozen with whatever weights existed when they were inserted,
// ../shared/reference/anchors.md (b).3) cannot happen. Slots are handed out in increasing order and
// compacted on every rebuild, so each posting list stays sorted by slot: a query then sweeps the
// accumulator forward (friendly to the prefetcher on long lists) and Remove finds a posting by
// binary search.
//
// Length (~750 lines, over the ~700 guide): one class whose state is private to this file; the
// rebuild is split into named steps (ComputeSlotInfo, RewriteLists, FillFromForward,
// CompactSlots) rather than into another file, which would publish that state in a header.
#include "odu/core/inverted_index.h"

#include <algorithm>
#include <atomic>
#include <cassert>
#include <cmath>
#include <cstddef>
#include <limits>
#include <unordered_map>
#include <utility>

#include "absl/strings/str_cat.h"
#include "odu/core/thread_pool.h"

namespace odu::core {
namespace {

struct TermCount {
  uint32_t word;
  uint32_t tf;
};

struct Posting {
  uint32_t slot;
  float weight;  // tf * idf / |d|_1 under the current table, > 0
};

// Larger vocabularies are refused rather than risk an allocation failure (an exception) in
// Create: the per-word tables cost 32 bytes a word, 2 GiB at this limit.
constexpr uint32_t kMaxWords = 1u << 26;
// Longest document: keeps every term frequency small enough for RefreshIdf to recover it
// exactly from a float weight (see Rebuild). An image gives at most ~10^5 features.
constexpr size_t kMaxDocumentWords = size_t{1} << 22;
// Slots left behind by Remove are reclaimed by a compaction once they outnumber the live
// documents (and this floor), so add/remove churn cannot grow the slot range without bound.
constexpr size_t kMinFreeSlotsToCompact = 1024;
// Room a rebuild leaves in each posting list for the adds until the next refresh, as a
// fraction of its length (idf_refresh_fraction when smaller).
constexpr double kMaxListGrowth = 0.5;
// Accumulator block of a query: 64 Ki slots, 256 KiB of floats, within any L2 cache.
constexpr size_t kQueryBlockSlots = size_t{1} << 16;

// glibc malloc chunk of a request: 8 bytes of header, 16-byte granularity, 32 at least. Used so
// that MemoryBytes counts what the allocator really hands out for the many small vectors.
size_t HeapBytes(size_t request) {
  if (request == 0) return 0;
  return std::max<size_t>(32, (request + 8 + 15) & ~size_t{15});
}

template <typename T>
size_t VectorBytes(const std::vector<T>& v) {
  return HeapBytes(v.capacity() * sizeof(T));
}

// The one formula for a stored weight, tf * idf / |d|_1, so that a weight rewritten by a
// refresh is bit-identical to the one a freshly built index stores.
float Weight(uint32_t tf, float idf, double norm) {
  return static_cast<float>(static_cast<double>(tf) * idf / norm);
}

// |d|_1 of a document's TF-IDF vector under `idf`, always summed in word order.
double Norm(const std::vector<TermCount>& terms, const std::vector<float>& idf) {
  double norm = 0.0;
  for (const TermCount& t : terms) norm += static_cast<double>(t.tf) * idf[t.word];
  return norm;
}

// Sorts `v` ascending; every value < num_words. LSD radix sort (at most 11 bits a pass, as few
// passes as num_words needs) for long inputs: 4-8x faster than std::sort on a view's
// 1500 words, which was a fifth of a bulk load (bench_startup). `tmp` is scratch.
void SortWords(std::vector<uint32_t>* v, uint32_t num_words, std::vector<uint32_t>* tmp) {
  const size_t n = v->size();
  if (n < 256) {
    std::sort(v->begin(), v->end());
    return;
  }
  int bits = 1;
  while (bits < 32 && (uint64_t{1} << bits) < num_words) ++bits;
  const int passes = (bits + 10) / 11;
  const int digit = (bits + passes - 1) / passes;
  const uint32_t mask = (uint32_t{1} << digit) - 1;
  tmp->resize(n);
  uint32_t count[1u << 11];
  uint32_t* from = v->data();
  uint32_t* to = tmp->data();
  for (int pass = 0; pass < passes; ++pass) {
    const int shift = pass * digit;
    std::fill(count, count + mask + 1, 0u);
    for (size_t i = 0; i < n; ++i) ++count[(from[i] >> shift) & mask];
    uint32_t sum = 0;
    for (uint32_t d = 0; d <= mask; ++d) {
      const uint32_t c = count[d];
      count[d] = sum;
      sum += c;
    }
    for (size_t i = 0; i < n; ++i) to[count[(from[i] >> shift) & mask]++] = from[i];
    std::swap(from, to);
  }
  if (from != v->data()) v->swap(*tmp);
}

// Sorted, run-length-coded bag of `words`; words >= num_words are dropped. `sorted` and `tmp`
// are scratch. A `terms` without capacity gets exactly one allocation of the right
// size (the forward index dominates memory; no shrink_to_fit copy).
void CountTerms(std::span<const uint32_t> words, uint32_t num_words, std::vector<uint32_t>* sorted,
                std::vector<uint32_t>* tmp, std::vector<TermCount>* terms) {
  sorted->clear();
  sorted->reserve(words.size());
  for (uint32_t w : words) {
    if (w < num_words) sorted->push_back(w);
  }
  SortWords(sorted, num_words, tmp);
  size_t distinct = 0;
  for (size_t i = 0; i < sorted->size(); ++i) {
    distinct += i == 0 || (*sorted)[i] != (*sorted)[i - 1];
  }
  terms->clear();
  terms->reserve(distinct);
  for (uint32_t w : *sorted) {
    if (!terms->empty() && terms->back().word == w) {
      ++terms->back().tf;
    } else {
      terms->push_back({w, 1});
    }
  }
}

// Where a query is in one posting list, and the query's weight for that word.
struct ListCursor {
  const Posting* next;
  const Posting* end;
  float q;
};

// Per-thread query scratch. The accumulator is all zeros between queries; a query resets only
// the entries it touched, so its cost does not depend on the number of documents.
struct QueryScratch {
  std::vector<float> acc;
  std::vector<ListCursor> lists;
  std::vector<uint32_t> touched;
  std::vector<uint32_t> sorted;
  std::vector<uint32_t> tmp;
  std::vector<TermCount> terms;
  std::vector<InvertedIndex::Hit> heap;
};
thread_local QueryScratch tls_scratch;

// Takes the thread's scratch for the duration of one query and gives it back afterwards. The
// filter callback runs while the scratch is leased, so a filter that itself queries (any index)
// on this thread gets fresh buffers instead of corrupting ours. A lease that did not finish
// (the filter threw) drops its buffers: their accumulator may not be zero any more.
class ScratchLease {
 public:
  ScratchLease() : scratch_(std::move(tls_scratch)) {}
  ~ScratchLease() {
    if (clean_) tls_scratch = std::move(scratch_);
  }
  ScratchLease(const ScratchLease&) = delete;
  ScratchLease& operator=(const ScratchLease&) = delete;

  QueryScratch& get() { return scratch_; }
  void MarkClean() { clean_ = true; }

 private:
  QueryScratch scratch_;
  bool clean_ = false;
};

// What Rebuild needs of one slot: the document's norms under the old and the new table, and
// where compaction moves it.
struct SlotInfo {
  double old_norm;
  double new_norm;
  uint32_t new_slot;  // after compaction; order-preserving, so lists stay sorted
};

// Ascending distance, ties by doc id.
bool Better(const InvertedIndex::Hit& a, const InvertedIndex::Hit& b) {
  return a.distance < b.distance || (a.distance == b.distance && a.doc_id < b.doc_id);
}

class InvertedIndexImpl final : public InvertedIndex {
 public:
  InvertedIndexImpl(uint32_t num_words, const Options& options)
      : options_(options), postings_(num_words), doc_freq_(num_words, 0), idf_(num_words, 0.0f) {}

  absl::Status Add(uint64_t doc_id, std::span<const uint32_t> words) override;
  absl::Status AddBatch(std::span<const Document> documents) override;
  void SetThreads(int threads) override { threads_ = std::max(1, threads); }
  absl::Status Remove(uint64_t doc_id) override;
  void RefreshIdf() override { Rebuild(/*refresh_table=*/true); }
  void SetIdfRefreshFraction(double fraction) override;

  std::vector<Hit> Query(std::span<const uint32_t> words, size_t top_n,
                         const std::function<bool(uint64_t)>& filter) const override;
  absl::StatusOr<float> Distance(std::span<const uint32_t> words, uint64_t doc_id) const override;

  size_t NumDocuments() const override { return slot_of_.size(); }
  uint32_t NumWords() const override { return static_cast<uint32_t>(postings_.size()); }
  size_t NumPostings() const override { return num_postings_; }
  size_t MemoryBytes() const override;

 private:
  // The checks of Add, before anything changes.
  absl::Status Check(uint64_t doc_id, std::span<const uint32_t> words) const;
  // Add after Check, with the document's terms already counted.
  void Insert(uint64_t doc_id, std::vector<TermCount> terms);
  // Appends the postings of `slot` with the current table. A document whose weighted norm is 0
  // (all its words have idf 0) gets none: it can never be a candidate.
  void AppendPostings(uint32_t slot);
  // Compacts the slots (renumbering the postings) and, when `refresh_table`, computes a new IDF
  // table and rewrites every posting weight and document norm under it. Without it, every
  // score stays as it was.
  void Rebuild(bool refresh_table);
  // Rebuild's steps. The norms of every live slot under `before` (the old table) and the current
  // one, and its slot after compaction, into `info` (one entry per slot); returns the number of
  // live slots.
  uint32_t ComputeSlotInfo(const std::vector<float>& before, bool refresh_table,
                           std::vector<SlotInfo>* info) const;
  // Renumbers (and, when `refresh_table`, reweights) in place the lists of the words scored
  // under both tables and empties the others; the words scored only under the new one are
  // marked in `from_forward`, their lists reserved for FillFromForward. Adds the postings kept
  // to `task_postings` (one entry per words_per_task words). Returns whether any word is marked.
  bool RewriteLists(const std::vector<float>& before, bool refresh_table,
                    const std::vector<SlotInfo>& info, size_t words_per_task,
                    std::vector<uint8_t>* from_forward, std::vector<size_t>* task_postings);
  // Appends the postings of the words marked in `from_forward`, made from the forward index,
  // adding their count to `task_postings`.
  void FillFromForward(const std::vector<SlotInfo>& info, size_t words_per_task,
                       const std::vector<uint8_t>& from_forward,
                       std::vector<size_t>* task_postings);
  // Moves every live slot to info[slot].new_slot and drops the free ones (`live` remain).
  void CompactSlots(const std::vector<SlotInfo>& info, uint32_t live);
  void ComputeTable();
  // Refreshes when the document count has moved too far from the table's; true if it did.
  bool MaybeRefresh();

  Options options_;
  std::vector<uint64_t> slot_doc_id_;               // per slot
  std::vector<std::vector<TermCount>> forward_;     // per slot, by word; empty = free slot
  std::unordered_map<uint64_t, uint32_t> slot_of_;  // live documents only
  std::vector<std::vector<Posting>> postings_;      // per word, ascending slot
  std::vector<uint32_t> doc_freq_;                  // live n_i
  std::vector<float> idf_;                          // the table; 0 = word not scored
  size_t table_num_docs_ = 0;                       // N when the table was computed
  size_t num_postings_ = 0;
  size_t num_free_slots_ = 0;
  int threads_ = 1;
};

absl::Status InvertedIndexImpl::Check(uint64_t doc_id, std::span<const uint32_t> words) const {
  if (words.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("document ", doc_id, " has no words"));
  }
  if (words.size() > kMaxDocumentWords) {
    return absl::InvalidArgumentError(absl::StrCat("document ", doc_id, " has ", words.size(),
                                                   " words, limit ", kMaxDocumentWords));
  }
  const uint32_t num_words = NumWords();
  for (uint32_t w : words) {
    if (w >= num_words) {
      return absl::InvalidArgumentError(
          absl::StrCat("document ", doc_id, " has word ", w, "; the vocabulary has ", num_words));
    }
  }
  if (slot_of_.contains(doc_id)) {
    return absl::AlreadyExistsError(absl::StrCat("document ", doc_id, " is already indexed"));
  }
  return absl::OkStatus();
}

absl::Status InvertedIndexImpl::Add(uint64_t doc_id, std::span<const uint32_t> words) {
  if (absl::Status s = Check(doc_id, words); !s.ok()) return s;
  if (slot_doc_id_.size() >= std::numeric_limits<uint32_t>::max() && num_free_slots_ > 0) {
    Rebuild(/*refresh_table=*/false);
  }
  if (slot_doc_id_.size() >= std::numeric_limits<uint32_t>::max()) {
    return absl::ResourceExhaustedError(
        absl::StrCat("index holds ", slot_of_.size(), " documents, the most it can"));
  }
  std::vector<uint32_t> sorted, tmp;
  std::vector<TermCount> terms;
  CountTerms(words, NumWords(), &sorted, &tmp, &terms);
  Insert(doc_id, std::move(terms));
  return absl::OkStatus();
}

absl::Status InvertedIndexImpl::AddBatch(std::span<const Document> documents) {
  std::unordered_map<uint64_t, size_t> in_batch;
  in_batch.reserve(documents.size());
  for (size_t i = 0; i < documents.size(); ++i) {
    const Document& d = documents[i];
    if (absl::Status s = Check(d.doc_id, d.words); !s.ok()) return s;
    if (!in_batch.emplace(d.doc_id, i).second) {
      return absl::AlreadyExistsError(
          absl::StrCat("document ", d.doc_id, " is twice in the batch"));
    }
  }
  if (num_free_slots_ > 0 &&
      slot_doc_id_.size() + documents.size() >= std::numeric_limits<uint32_t>::max()) {
    Rebuild(/*refresh_table=*/false);
  }
  if (slot_doc_id_.size() + documents.size() >= std::numeric_limits<uint32_t>::max()) {
    return absl::ResourceExhaustedError(absl::StrCat("index holds ", slot_of_.size(),
                                                     " documents; ", documents.size(),
                                                     " more would pass the most it can"));
  }
  // Terms counted in parallel, in chunks of documents (each thread its own scratch).
  std::vector<std::vector<TermCount>> terms(documents.size());
  constexpr size_t kChunk = 64;
  const uint32_t num_words = NumWords();
  ParallelFor((documents.size() + kChunk - 1) / kChunk, threads_, [&](size_t chunk, int) {
    std::vector<uint32_t> sorted, tmp;
    const size_t end = std::min(documents.size(), (chunk + 1) * kChunk);
    for (size_t i = chunk * kChunk; i < end; ++i) {
      CountTerms(documents[i].words, num_words, &sorted, &tmp, &terms[i]);
    }
  });
  for (size_t i = 0; i < documents.size(); ++i) Insert(documents[i].doc_id, std::move(terms[i]));
  return absl::OkStatus();
}

void InvertedIndexImpl::Insert(uint64_t doc_id, std::vector<TermCount> terms) {
  for (const TermCount& t : terms) ++doc_freq_[t.word];
  const auto slot = static_cast<uint32_t>(slot_doc_id_.size());
  slot_doc_id_.push_back(doc_id);
  forward_.push_back(std::move(terms));
  slot_of_.emplace(doc_id, slot);
  AppendPostings(slot);
  MaybeRefresh();
}

absl::Status InvertedIndexImpl::Remove(uint64_t doc_id) {
  const auto it = slot_of_.find(doc_id);
  if (it == slot_of_.end()) {
    return absl::NotFoundError(absl::StrCat("document ", doc_id, " is not indexed"));
  }
  const uint32_t slot = it->second;
  slot_of_.erase(it);
  for (const TermCount& t : forward_[slot]) {
    --doc_freq_[t.word];
    std::vector<Posting>& list = postings_[t.word];
    // Order-preserving erase keeps the list sorted; the memmove costs about what a linear
    // search for a swap-remove would, and the search itself is logarithmic.
    const auto p = std::lower_bound(list.begin(), list.end(), slot,
                                    [](const Posting& a, uint32_t s) { return a.slot < s; });
    if (p != list.end() && p->slot == slot) {  // absent for words with idf 0
      list.erase(p);
      --num_postings_;
    }
  }
  std::vector<TermCount>().swap(forward_[slot]);
  ++num_free_slots_;
  if (!MaybeRefresh() && num_free_slots_ > std::max(slot_of_.size(), kMinFreeSlotsToCompact)) {
    Rebuild(/*refresh_table=*/false);
  }
  return absl::OkStatus();
}

void InvertedIndexImpl::AppendPostings(uint32_t slot) {
  const std::vector<TermCount>& terms = forward_[slot];
  const double norm = Norm(terms, idf_);
  if (norm <= 0.0) return;
  for (const TermCount& t : terms) {
    const float idf = idf_[t.word];
    if (idf <= 0.0f) continue;  // never read: queries skip words with idf 0
    std::vector<Posting>& list = postings_[t.word];
    // Grow by half rather than double: postings are most of the memory, and this bounds their
    // slack to a third of the capacity at the cost of ~2 copies per posting.
    if (list.size() == list.capacity()) list.reserve(list.size() + list.size() / 2 + 4);
    list.push_back({slot, Weight(t.tf, idf, norm)});
    ++num_postings_;
  }
}

void InvertedIndexImpl::ComputeTable() {
  const size_t n = slot_of_.size();
  table_num_docs_ = n;
  const double stop_above = options_.stop_word_fraction * static_cast<double>(n);
  for (size_t w = 0; w < idf_.size(); ++w) {
    const uint32_t df = doc_freq_[w];
    // With no documents every idf is ln(max(N,1)) = 0. Stop words get 0 as well, which drops
    // them from the query, from the documents' norms and from the postings alike.
    if (n == 0 || static_cast<double>(df) > stop_above) {
      idf_[w] = 0.0f;
    } else {
      idf_[w] = static_cast<float>(
          std::log(static_cast<double>(n) / static_cast<double>(std::max<uint32_t>(1, df))));
    }
  }
}

void InvertedIndexImpl::Rebuild(bool refresh_table) {
  // Posting lists are rewritten in place, word by word: each list is read and written
  // sequentially, and the per-document data it needs sits in one array swept in slot order.
  // (Rebuilding them document by document from the forward index misses the cache on every
  // posting: 89 s instead of 17 s at 1M documents in bench_index.) The term frequency a weight
  // was made from is recovered exactly from the weight itself, tf = w * |d|_old / idf_old
  // rounded, because w carries a relative error of at most 2^-24 and tf <= 2^22
  // (kMaxDocumentWords), so the rewritten weight is the one a fresh build would store.
  std::vector<float> old_idf;
  if (refresh_table) {
    old_idf = idf_;
    ComputeTable();
  }
  const std::vector<float>& before = refresh_table ? old_idf : idf_;
  const size_t num_words = postings_.size();
  // Work is split into tasks of slots or of words, run on threads_ threads; every task writes
  // only its own slots or words, so the result does not depend on the thread count.
  // 8192 words a task keeps the lists a task fills in L2; at most 256 tasks, because the fill
  // sweeps every slot once per task (huge vocabularies get wider tasks).
  const size_t words_per_task = std::max<size_t>(8192, (num_words + 255) / 256);
  std::vector<SlotInfo> info(forward_.size());
  const uint32_t live = ComputeSlotInfo(before, refresh_table, &info);
  // Words whose postings are made from the forward index, and postings kept per task.
  std::vector<uint8_t> from_forward(num_words, 0);
  std::vector<size_t> task_postings((num_words + words_per_task - 1) / words_per_task, 0);
  if (RewriteLists(before, refresh_table, info, words_per_task, &from_forward, &task_postings)) {
    FillFromForward(info, words_per_task, from_forward, &task_postings);
  }
  num_postings_ = 0;
  for (size_t n : task_postings) num_postings_ += n;
  CompactSlots(info, live);
}

uint32_t InvertedIndexImpl::ComputeSlotInfo(const std::vector<float>& before, bool refresh_table,
                                            std::vector<SlotInfo>* info) const {
  constexpr size_t kSlotsPerTask = 1024;
  const size_t num_slots = forward_.size();
  ParallelFor((num_slots + kSlotsPerTask - 1) / kSlotsPerTask, threads_, [&](size_t task, int) {
    const size_t end = std::min(num_slots, (task + 1) * kSlotsPerTask);
    for (size_t s = task * kSlotsPerTask; s < end; ++s) {
      if (forward_[s].empty()) continue;
      const double old_norm = Norm(forward_[s], before);
      (*info)[s] = {old_norm, refresh_table ? Norm(forward_[s], idf_) : old_norm, 0};
    }
  });
  uint32_t live = 0;
  for (size_t s = 0; s < num_slots; ++s) {
    if (!forward_[s].empty()) (*info)[s].new_slot = live++;
  }
  return live;
}

bool InvertedIndexImpl::RewriteLists(const std::vector<float>& before, bool refresh_table,
                                     const std::vector<SlotInfo>& info, size_t words_per_task,
                                     std::vector<uint8_t>* from_forward,
                                     std::vector<size_t>* task_postings) {
  const size_t num_words = postings_.size();
  const double growth = std::min(kMaxListGrowth, options_.idf_refresh_fraction);
  std::atomic<bool> any_from_forward{false};
  ParallelFor(task_postings->size(), threads_, [&](size_t task, int) {
    const size_t end = std::min(num_words, (task + 1) * words_per_task);
    for (size_t w = task * words_per_task; w < end; ++w) {
      std::vector<Posting>& list = postings_[w];
      const float was = before[w];
      const float now = idf_[w];
      if (now <= 0.0f || was <= 0.0f) {
        // Not scored any more: no postings. Scored from now on (no longer a stop word, or the
        // first refresh): the list had none; its documents come from the forward index.
        std::vector<Posting>().swap(list);
        if (now > 0.0f) {
          (*from_forward)[w] = 1;
          any_from_forward = true;
          list.reserve(doc_freq_[w] + static_cast<size_t>(growth * doc_freq_[w]));
        }
        continue;
      }
      if (refresh_table) {
        for (Posting& p : list) {
          const SlotInfo& si = info[p.slot];
          const double tf = std::nearbyint(static_cast<double>(p.weight) * si.old_norm / was);
          assert(tf >= 1.0);
          p = {si.new_slot, Weight(static_cast<uint32_t>(tf), now, si.new_norm)};
        }
      } else {
        for (Posting& p : list) p.slot = info[p.slot].new_slot;
      }
      (*task_postings)[task] += list.size();
      // Far more room than the adds until the next refresh need (after removals): shrink.
      const size_t target = list.size() + static_cast<size_t>(growth * list.size());
      if (list.capacity() > 2 * target + 8) {
        std::vector<Posting> shrunk;
        shrunk.reserve(target);
        shrunk.assign(list.begin(), list.end());
        list.swap(shrunk);
      }
    }
  });
  return any_from_forward;
}

void InvertedIndexImpl::FillFromForward(const std::vector<SlotInfo>& info, size_t words_per_task,
                                        const std::vector<uint8_t>& from_forward,
                                        std::vector<size_t>* task_postings) {
  // The lists are filled word range by word range (words_per_task words), each range in one
  // sweep of the slots in ascending order (sorted lists): the range's list tails stay in
  // cache. (One sweep filling all lists at once scatters every posting over the tails of all
  // lists, a cache miss each.) Each thread takes a contiguous run of ranges holding about
  // its share of the postings and keeps a cursor per slot into the slot's terms (sorted by
  // word), so a slot's terms are read once, in order, over the whole run.
  const size_t num_slots = forward_.size();
  const size_t num_words = postings_.size();
  const size_t num_word_tasks = task_postings->size();
  std::vector<size_t> range_postings(num_word_tasks, 0);
  for (size_t w = 0; w < num_words; ++w) {
    if (from_forward[w]) range_postings[w / words_per_task] += doc_freq_[w];
  }
  size_t total = 0;
  for (size_t n : range_postings) total += n;
  const size_t runs = static_cast<size_t>(std::max(1, threads_));
  std::vector<size_t> run_begin = {0};  // first range of each run, then num_word_tasks
  size_t sum = 0;
  for (size_t r = 0; r < num_word_tasks; ++r) {
    sum += range_postings[r];
    if (run_begin.size() < runs && sum * runs >= total * run_begin.size()) {
      run_begin.push_back(r + 1);
    }
  }
  run_begin.push_back(num_word_tasks);
  ParallelFor(run_begin.size() - 1, threads_, [&](size_t run, int) {
    const size_t first = run_begin[run], last = run_begin[run + 1];
    if (first >= last) return;
    std::vector<uint32_t> cursor(num_slots);
    const auto lo = static_cast<uint32_t>(first * words_per_task);
    for (size_t s = 0; s < num_slots; ++s) {
      const std::vector<TermCount>& terms = forward_[s];
      cursor[s] = static_cast<uint32_t>(
          std::lower_bound(terms.begin(), terms.end(), lo,
                           [](const TermCount& a, uint32_t w) { return a.word < w; }) -
          terms.begin());
    }
    for (size_t range = first; range < last; ++range) {
      const auto hi = static_cast<uint32_t>(std::min(num_words, (range + 1) * words_per_task));
      size_t added = 0;
      for (size_t s = 0; s < num_slots; ++s) {
        const std::vector<TermCount>& terms = forward_[s];
        const TermCount* t = terms.data() + cursor[s];
        const TermCount* const end = terms.data() + terms.size();
        if (t == end || t->word >= hi) continue;
        const SlotInfo& si = info[s];
        for (; t != end && t->word < hi; ++t) {
          if (!from_forward[t->word]) continue;
          postings_[t->word].push_back({si.new_slot, Weight(t->tf, idf_[t->word], si.new_norm)});
          ++added;
        }
        cursor[s] = static_cast<uint32_t>(t - terms.data());
      }
      (*task_postings)[range] += added;
    }
  });
}

void InvertedIndexImpl::CompactSlots(const std::vector<SlotInfo>& info, uint32_t live) {
  for (size_t s = 0; s < forward_.size(); ++s) {
    if (forward_[s].empty()) continue;
    const uint32_t to = info[s].new_slot;
    if (to != s) {
      forward_[to] = std::move(forward_[s]);
      slot_doc_id_[to] = slot_doc_id_[s];
      slot_of_[slot_doc_id_[to]] = to;
    }
  }
  forward_.resize(live);
  slot_doc_id_.resize(live);
  if (forward_.capacity() > 2 * static_cast<size_t>(live) + kMinFreeSlotsToCompact) {
    forward_.shrink_to_fit();
    slot_doc_id_.shrink_to_fit();
  }
  num_free_slots_ = 0;
}

void InvertedIndexImpl::SetIdfRefreshFraction(double fraction) {
  options_.idf_refresh_fraction = std::max(0.0, fraction);
}

bool InvertedIndexImpl::MaybeRefresh() {
  const size_t n = slot_of_.size();
  const size_t r = table_num_docs_;
  // From an empty table any document is an infinite relative change (and ln(max(N,1)) = 0
  // would leave it unscorable), also when idf_refresh_fraction is infinite.
  const bool due = r == 0 ? n > 0
                          : std::abs(static_cast<double>(n) - static_cast<double>(r)) >
                                options_.idf_refresh_fraction * static_cast<double>(r);
  if (due) RefreshIdf();
  return due;
}

std::vector<InvertedIndex::Hit> InvertedIndexImpl::Query(
    std::span<const uint32_t> words, size_t top_n,
    const std::function<bool(uint64_t)>& filter) const {
  std::vector<Hit> result;
  if (top_n == 0 || words.empty()) return result;
  ScratchLease lease;
  QueryScratch& s = lease.get();

  CountTerms(words, NumWords(), &s.sorted, &s.tmp, &s.terms);
  const double norm = Norm(s.terms, idf_);
  if (norm <= 0.0) {
    lease.MarkClean();
    return result;
  }

  const size_t num_slots = slot_doc_id_.size();
  if (s.acc.size() < num_slots) s.acc.resize(num_slots, 0.0f);
  // One spare entry: the branchless append below writes one past the last touched slot.
  if (s.touched.size() < num_slots + 1) s.touched.resize(num_slots + 1);
  s.lists.clear();
  for (const TermCount& t : s.terms) {
    const float idf = idf_[t.word];
    if (idf <= 0.0f) continue;
    const std::vector<Posting>& list = postings_[t.word];
    if (list.empty()) continue;
    s.lists.push_back({list.data(), list.data() + list.size(),
                       static_cast<float>(static_cast<double>(t.tf) * idf / norm)});
  }

  // The accumulator is swept in blocks of slots small enough to stay in L2, every list
  // advancing through the block before the next one starts (the lists are sorted by slot);
  // a list-at-a-time sweep streams the whole accumulator from L3 or RAM once per frequent
  // word, which dominated at 1M documents.
  float* const acc = s.acc.data();
  uint32_t* const touched = s.touched.data();
  size_t num_touched = 0;
  for (size_t block_end = kQueryBlockSlots;; block_end += kQueryBlockSlots) {
    const auto limit = static_cast<uint32_t>(std::min(block_end, num_slots));
    for (ListCursor& c : s.lists) {
      const Posting* p = c.next;
      const float q = c.q;
      // Nister's term |q_i - d_i| - q_i - d_i is -2 min(q_i, d_i) for non-negative weights;
      // that form costs less and loses no precision to cancellation. It is < 0 for every
      // posting (q_i, d_i > 0), so an accumulator still at 0 means "not touched yet". The
      // touched list is appended without a branch: a mispredicted one per new document
      // cost more than the store.
      for (; p != c.end && p->slot < limit; ++p) {
        const float a = acc[p->slot];
        touched[num_touched] = p->slot;
        num_touched += a == 0.0f;
        acc[p->slot] = a - 2.0f * std::min(q, p->weight);
      }
      c.next = p;
    }
    if (limit == num_slots) break;
  }

  // Bounded max-heap of the best top_n (worst on top). The filter is asked only about
  // documents that would enter it, at most once each.
  std::vector<Hit>& heap = s.heap;
  heap.clear();
  for (size_t i = 0; i < num_touched; ++i) {
    const uint32_t slot = touched[i];
    const float distance = std::clamp(2.0f + acc[slot], 0.0f, 2.0f);
    acc[slot] = 0.0f;
    // Most candidates lose on distance alone; only the others pay for the (cache-missing)
    // look-up of their id.
    const bool full = heap.size() == top_n;
    if (full && distance > heap.front().distance) continue;
    const Hit hit{slot_doc_id_[slot], distance};
    if (full && !Better(hit, heap.front())) continue;
    if (filter && !filter(hit.doc_id)) continue;
    if (heap.size() == top_n) {
      std::pop_heap(heap.begin(), heap.end(), Better);
      heap.back() = hit;
    } else {
      heap.push_back(hit);
    }
    std::push_heap(heap.begin(), heap.end(), Better);
  }
  std::sort_heap(heap.begin(), heap.end(), Better);
  result.assign(heap.begin(), heap.end());
  lease.MarkClean();
  return result;
}

absl::StatusOr<float> InvertedIndexImpl::Distance(std::span<const uint32_t> words,
                                                  uint64_t doc_id) const {
  const auto it = slot_of_.find(doc_id);
  if (it == slot_of_.end()) {
    return absl::NotFoundError(absl::StrCat("document ", doc_id, " is not indexed"));
  }
  const uint32_t num_words = NumWords();
  for (uint32_t w : words) {
    if (w >= num_words) {
      return absl::InvalidArgumentError(
          absl::StrCat("query has word ", w, "; the vocabulary has ", num_words));
    }
  }
  std::vector<uint32_t> sorted, tmp;
  std::vector<TermCount> q;
  CountTerms(words, num_words, &sorted, &tmp, &q);
  const std::vector<TermCount>& d = forward_[it->second];

  // Plain L1 between the two normalized vectors, in double, straight from the raw counts.
  const auto weight = [this](const TermCount& t) {
    return static_cast<double>(t.tf) * static_cast<double>(idf_[t.word]);
  };
  double q_norm = 0.0;
  double d_norm = 0.0;
  for (const TermCount& t : q) q_norm += weight(t);
  for (const TermCount& t : d) d_norm += weight(t);
  if (q_norm <= 0.0 || d_norm <= 0.0) return 2.0f;  // a zero vector is at 2 from everything

  double l1 = 0.0;
  size_t i = 0;
  size_t j = 0;
  while (i < q.size() || j < d.size()) {
    if (j == d.size() || (i < q.size() && q[i].word < d[j].word)) {
      l1 += weight(q[i++]) / q_norm;
    } else if (i == q.size() || d[j].word < q[i].word) {
      l1 += weight(d[j++]) / d_norm;
    } else {
      l1 += std::abs(weight(q[i++]) / q_norm - weight(d[j++]) / d_norm);
    }
  }
  return std::clamp(static_cast<float>(l1), 0.0f, 2.0f);
}

size_t InvertedIndexImpl::MemoryBytes() const {
  size_t bytes = sizeof(*this);
  bytes += VectorBytes(slot_doc_id_) + VectorBytes(forward_) + VectorBytes(postings_) +
           VectorBytes(doc_freq_) + VectorBytes(idf_);
  for (const auto& terms : forward_) bytes += VectorBytes(terms);
  for (const auto& list : postings_) bytes += VectorBytes(list);
  // libstdc++ hash table: a bucket array plus one node per element (next pointer and value;
  // the hash of an integer key is not cached).
  bytes += HeapBytes(slot_of_.bucket_count() * sizeof(void*)) +
           slot_of_.size() * HeapBytes(sizeof(void*) + sizeof(std::pair<const uint64_t, uint32_t>));
  return bytes;
}

}  // namespace

absl::StatusOr<std::unique_ptr<InvertedIndex>> InvertedIndex::Create(uint32_t num_words,
                                                                     const Options& options) {
  if (absl::Status status = options.Validate(); !status.ok()) return status;
  if (num_words == 0 || num_words > kMaxWords) {
    return absl::InvalidArgumentError(
        absl::StrCat("num_words is ", num_words, ", must be in [1, ", kMaxWords, "]"));
  }
  return std::make_unique<InvertedIndexImpl>(num_words, options);
}

}  // namespace odu::core
