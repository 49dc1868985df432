// Read-ahead for the SQLite store's ForEachWords (start-up). Private to odu_storage.
//
// A library whose views were added one by one since its last retrain has each view's words
// beside its features, spread over the whole file; a scan that reads them one page at a time
// then waits on the disk for every page (100 k views: 34.7 s cold against 8-10 s warm,
// docs/BENCHMARKS.md). Helpers on connections of their own read the scan's rows (words, view and
// object) a range of view ids at a time, several ranges at once, so that the scan finds the
// pages in the page cache. Each range is read by one helper; they keep about window_views ahead
// of the scan (the cache must still hold a page when the scan gets there), skip what the scan
// has passed and jump over gaps in the view ids. A helper stops at its first error: it never
// changes what the scan returns, only how long it waits.
//
// Thread safety: Scanned is called by the scan's thread only; the helpers run on a thread pool
// of the read-ahead's own, which its destructor stops and joins.
#pragma once

#include <cstdint>
#include <memory>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "odu/core/mutex.h"
#include "odu/core/thread_pool.h"
#include "sqlite_connection.h"

namespace odu::storage::internal {

struct ReadAheadCounters;  // sqlite_store_testing.h

struct ReadAheadGeometry {
  int64_t chunk_views = 256;              // view ids a helper reads in one statement
  int64_t window_views = 32 * 1024;       // how far ahead of the scan: ~200 MB of 1500-word views
  ReadAheadCounters* counters = nullptr;  // tests only
};

class WordsPrefetch {
 public:
  // Starts up to `threads` (>= 1) helpers for a scan of the words of `model_id`, about to run on
  // `scan`, which reads the rows' view ids in increasing order. `range_sql` reads the scan's rows
  // for view ids in [?2, ?3] under model ?1; a literal (Connection::Prepare), kept beside the
  // scan's own statement so that both read the same pages. Each helper opens a read-only
  // connection to scan.path() with `busy_timeout_ms`.
  // nullptr when the words span fewer than 4 chunks (read in a moment without help). Fewer
  // helpers when some connections fail to open. The error when the words' range cannot be read,
  // no connection opens, or the system refuses a thread (RESOURCE_EXHAUSTED); the scan then
  // goes on without read-ahead.
  static absl::StatusOr<std::unique_ptr<WordsPrefetch>> Start(Connection& scan,
                                                              absl::string_view range_sql,
                                                              int64_t model_id, int threads,
                                                              int busy_timeout_ms,
                                                              const ReadAheadGeometry& geometry);
  ~WordsPrefetch();  // stops the helpers and waits for them (at most one range read each)
  WordsPrefetch(const WordsPrefetch&) = delete;
  WordsPrefetch& operator=(const WordsPrefetch&) = delete;

  // The scan has read the rows up to `view_id`.
  void Scanned(int64_t view_id) ABSL_LOCKS_EXCLUDED(mu_);

 private:
  // View ids in [first, last], 1 <= first <= last <= kMaxViewId.
  static constexpr int64_t kMaxViewId = int64_t{1} << 62;

  WordsPrefetch(absl::string_view range_sql, int64_t model_id, int64_t first, int64_t last,
                const ReadAheadGeometry& geometry)
      : range_sql_(range_sql),
        model_id_(model_id),
        last_(last),
        geometry_(geometry),
        scanned_(first - 1),
        next_(first) {}

  // One helper's loop on its connection `c`, until stop_ or every range is claimed.
  void Run(Connection& c) ABSL_LOCKS_EXCLUDED(mu_);
  void Count(int64_t rows) const;

  const absl::string_view range_sql_;
  const int64_t model_id_, last_;
  const ReadAheadGeometry geometry_;
  int64_t next_notify_ = 0;  // the scan's thread only
  core::Mutex mu_;
  core::CondVar cv_;
  int64_t scanned_ ABSL_GUARDED_BY(mu_);  // the scan has read every row up to this view id
  int64_t next_ ABSL_GUARDED_BY(mu_);     // the first view id no helper has claimed
  bool stop_ ABSL_GUARDED_BY(mu_) = false;
  // One per helper, each used by its helper only; declared before pool_, which must join the
  // helpers before their connections close.
  std::vector<std::unique_ptr<Connection>> connections_;
  std::unique_ptr<core::ThreadPool> pool_;
};

}  // namespace odu::storage::internal
