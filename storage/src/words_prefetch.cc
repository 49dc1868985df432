#include "words_prefetch.h"

#include <algorithm>
#include <utility>

#include "sqlite_store_testing.h"

namespace odu::storage::internal {
namespace {

constexpr absl::string_view kOp = "ForEachWords read-ahead";
constexpr absl::string_view kWordsRange =
    "SELECT min(view_id), max(view_id) FROM words WHERE model_id = ?1";
constexpr absl::string_view kNextWords =
    "SELECT min(view_id) FROM words WHERE model_id = ?1 AND view_id > ?2";

}  // namespace

absl::StatusOr<std::unique_ptr<WordsPrefetch>> WordsPrefetch::Start(
    Connection& scan, absl::string_view range_sql, int64_t model_id, int threads,
    int busy_timeout_ms, const ReadAheadGeometry& geometry) {
  int64_t first = 0, last = 0;
  {
    absl::StatusOr<Statement> range = scan.Prepare(kWordsRange, kOp);
    if (!range.ok()) return range.status();
    range->BindInt(1, model_id);
    absl::StatusOr<bool> row = range->Step();
    if (!row.ok()) return row.status();
    if (*row && !range->ColumnNull(0)) {
      first = range->ColumnInt(0);
      last = range->ColumnInt(1);
    }
  }  // the statement ends here, before the scan's own begins
  if (first < 1 || last > kMaxViewId || last - first < 4 * geometry.chunk_views) return nullptr;

  std::unique_ptr<WordsPrefetch> prefetch(
      new WordsPrefetch(range_sql, model_id, first, last, geometry));
  for (int t = 0; t < threads; ++t) {
    absl::StatusOr<std::unique_ptr<Connection>> c =
        Connection::Open(scan.path(), /*read_only=*/true, busy_timeout_ms);
    if (!c.ok()) {
      if (t == 0) return c.status();
      break;  // fewer helpers: slower, not wrong
    }
    prefetch->connections_.push_back(*std::move(c));
  }
  // One pool thread per helper: a task is a helper's whole loop, so none queues behind another
  // (and Submit never runs one on the scan's thread, which it would for a pool of none).
  absl::StatusOr<std::unique_ptr<core::ThreadPool>> pool =
      core::ThreadPool::Create(static_cast<int>(prefetch->connections_.size()));
  if (!pool.ok()) return pool.status();
  prefetch->pool_ = *std::move(pool);
  for (const std::unique_ptr<Connection>& c : prefetch->connections_) {
    prefetch->pool_->Submit([p = prefetch.get(), c = c.get()] { p->Run(*c); });
  }
  return prefetch;
}

WordsPrefetch::~WordsPrefetch() {
  {
    core::MutexLock lock(&mu_);
    stop_ = true;
  }
  cv_.SignalAll();
  pool_.reset();  // joins the helpers while mu_, cv_ and their connections still exist
}

void WordsPrefetch::Scanned(int64_t view_id) {
  view_id = std::min(view_id, last_);  // a view added after the range was read: no overflow
  if (view_id < next_notify_) return;
  {
    core::MutexLock lock(&mu_);
    scanned_ = view_id;
  }
  next_notify_ = view_id + geometry_.chunk_views;
  cv_.SignalAll();
}

void WordsPrefetch::Run(Connection& c) {
  while (true) {
    int64_t from = 0, to = 0;
    {
      core::MutexLock lock(&mu_);
      // The range is claimed before waiting, so that no two helpers read the same one.
      next_ = std::max(next_, scanned_ + 1);
      if (stop_ || next_ > last_) return;
      from = next_;
      to = last_ - from < geometry_.chunk_views ? last_ : from + geometry_.chunk_views - 1;
      next_ = to + 1;
      while (!stop_ && from - scanned_ > geometry_.window_views) cv_.Wait(&mu_);
      if (stop_) return;
      if (to <= scanned_) continue;  // the scan got there first
    }
    absl::StatusOr<Statement> s = c.Prepare(range_sql_, kOp);
    if (!s.ok()) return;
    s->BindInt(1, model_id_);
    s->BindInt(2, from);
    s->BindInt(3, to);
    int64_t rows = 0;
    while (true) {
      absl::StatusOr<bool> row = s->Step();
      if (!row.ok()) return;
      if (!*row) break;
      ++rows;
    }
    Count(rows);
    if (rows > 0) continue;
    // A gap in the view ids: go on at the next view that has words.
    absl::StatusOr<Statement> n = c.Prepare(kNextWords, kOp);
    if (!n.ok()) return;
    n->BindInt(1, model_id_);
    n->BindInt(2, to);
    absl::StatusOr<bool> row = n->Step();
    if (!row.ok()) return;
    Count(0);
    const int64_t found = *row && !n->ColumnNull(0) ? n->ColumnInt(0) : last_ + 1;
    core::MutexLock lock(&mu_);
    next_ = std::max(next_, found);
  }
}

void WordsPrefetch::Count(int64_t rows) const {
  if (geometry_.counters == nullptr) return;
  geometry_.counters->statements += 1;
  geometry_.counters->rows += rows;
}

}  // namespace odu::storage::internal
