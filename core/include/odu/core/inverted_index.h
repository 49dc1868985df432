// TF-IDF inverted file over visual words (Nister & Stewenius 2006, sec. 4; Sivic & Zisserman
// 2003). Documents are bags of words; vectors are TF-IDF weighted and L1-normalized, and the
// score of a document is the L1 distance to the query vector, in [0, 2] (0 best). It is
// computed through the inverted file with Nister's identity
//   |q - d|_1 = 2 + sum_{i in q and d} (|q_i - d_i| - |q_i| - |d_i|)
// so a query touches only the postings of its own words, never every document.
//
// IDF policy: idf_i = ln(N / max(1, n_i)) with N documents and n_i of them containing word i,
// taken from one snapshot of document frequencies (the "IDF table"). Raw term frequencies are
// kept, and every stored weight is derived from the current table, so old and new documents
// are always weighted alike. The table is recomputed (RefreshIdf, O(postings)) automatically
// when the live document count has moved by more than `idf_refresh_fraction` since the last
// refresh, and on demand; between refreshes added words use the current table (a word unseen
// at the last refresh gets idf = ln(N_refresh)). Removing a document drops its postings at once.
// After RefreshIdf, scores equal those of an index built from scratch with the same documents.
// An empty table (no documents at the last refresh) has every idf = ln(max(N,1)) = 0, so the
// first document added always triggers a refresh.
//
// Stop words: a word with n_i > stop_word_fraction * N in the table is given idf 0 by the
// table itself, so it drops out of the query vector, of every document vector and of both L1
// norms alike, and stays so until the next refresh.
//
// Zero vectors: a word with idf 0 (stop word, or in every document; with N = 1 every word)
// weighs nothing. A query or document whose weighted norm is 0 is at distance 2 from
// everything (the identity above gives 2 when either side is empty), and such a document is
// never returned by Query. A document is a candidate only if it shares a word of idf > 0.
//
// Costs: Add O(w log w) for w words plus one posting per distinct word; Remove O(sum of the
// lengths of its words' posting lists) (order-preserving erase); Query O(postings of its words
// + candidates * log top_n); RefreshIdf O(postings + num_words). Queries keep per-thread
// scratch of 8 bytes per document slot, not counted by MemoryBytes.
//
// Thread safety: const methods may run concurrently; mutations need exclusive access.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <span>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace odu::core {

class InvertedIndex {
 public:
  struct Options {
    // Words present in more than this fraction of the documents are ignored when scoring
    // (stop words). 1.0 = keep all.
    double stop_word_fraction = 1.0;
    // RefreshIdf runs by itself when the document count has changed by more than this
    // fraction of the count at the last refresh. >= 0; infinity = on demand only.
    double idf_refresh_fraction = 0.1;
    absl::Status Validate() const;
  };
  struct Hit {
    uint64_t doc_id = 0;
    float distance = 2.0f;  // L1 distance in [0, 2]; 0 = identical
  };

  virtual ~InvertedIndex() = default;
  // INVALID_ARGUMENT for bad options or num_words outside [1, 2^26].
  static absl::StatusOr<std::unique_ptr<InvertedIndex>> Create(uint32_t num_words,
                                                               const Options& options);

  // Adds a document with its words (any order, repeats = term frequency). ALREADY_EXISTS for a
  // known id, INVALID_ARGUMENT for a word >= num_words, no words or more than 2^22 words.
  virtual absl::Status Add(uint64_t doc_id, std::span<const uint32_t> words) = 0;
  struct Document {
    uint64_t doc_id = 0;
    std::span<const uint32_t> words;
  };
  // Add for each document in order, with the per-document work (sorting and counting its words)
  // spread over the SetThreads threads. All or nothing: every document is checked first (the
  // errors of Add, and a doc id twice in the batch: ALREADY_EXISTS), and on an error nothing
  // is added.
  virtual absl::Status AddBatch(std::span<const Document> documents) = 0;
  // NOT_FOUND for an unknown id.
  virtual absl::Status Remove(uint64_t doc_id) = 0;
  virtual void RefreshIdf() = 0;
  // Changes Options::idf_refresh_fraction (>= 0; infinity = on demand only). Bulk loads set
  // infinity, add every document, then RefreshIdf once: one pass over the postings instead of
  // one per 10 % of growth.
  virtual void SetIdfRefreshFraction(double fraction) = 0;
  // Threads for AddBatch and RefreshIdf (1 by default; values < 1 mean 1). Results do not
  // depend on it. Not for concurrent use with other mutations (as any mutation).
  virtual void SetThreads(int threads) = 0;

  // The `top_n` nearest documents, ascending distance (ties by doc id). `filter`, when set,
  // keeps only documents for which it returns true; it is called on the calling thread, at
  // most once per candidate and only for those that would enter the current top_n. Documents
  // sharing no word with the query are never returned. Words >= NumWords() are ignored.
  virtual std::vector<Hit> Query(std::span<const uint32_t> words, size_t top_n,
                                 const std::function<bool(uint64_t)>& filter = nullptr) const = 0;

  // L1 distance between the query and one document, computed directly from the vectors
  // (no inverted file); for tests and for explaining a result. NOT_FOUND for an unknown id,
  // INVALID_ARGUMENT for a word >= NumWords().
  virtual absl::StatusOr<float> Distance(std::span<const uint32_t> words,
                                         uint64_t doc_id) const = 0;

  virtual size_t NumDocuments() const = 0;
  virtual uint32_t NumWords() const = 0;
  // Stored postings: one per (document, distinct word) with idf > 0 in the current table.
  virtual size_t NumPostings() const = 0;
  // Allocated capacity of every container, with glibc's per-allocation overhead.
  virtual size_t MemoryBytes() const = 0;
};

}  // namespace odu::core
