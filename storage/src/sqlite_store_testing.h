// Test-only access to the SQLite store's internals. Private to odu_storage and its tests.
#pragma once

#include <atomic>
#include <cstdint>
#include <string>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "odu/storage/store.h"

namespace odu::storage::internal {

// The value of `PRAGMA <name>` on the write connection of a store made by OpenSqliteStore
// (synchronous and foreign_keys are per connection, so a second connection cannot see them).
// INVALID_ARGUMENT for another Store or a name that is not [a-z_]+.
absl::StatusOr<std::string> WriterPragmaForTesting(Store& store, absl::string_view name);

// What ForEachWords's read-ahead helpers did.
struct ReadAheadCounters {
  std::atomic<int64_t> rows{0};        // rows they read
  std::atomic<int64_t> statements{0};  // range reads and gap look-ups they ran
};

// ForEachWords's read-ahead in smaller steps than the shipped 256-view chunks and 32 k-view
// window, so that a test library of a few hundred views exercises it; `counters` (may be null,
// must outlive the store's scans) counts what the helpers do. INVALID_ARGUMENT for another
// Store, or chunk_views outside [1, 2^40], window_views outside [0, 2^40].
absl::Status SetReadAheadForTesting(Store& store, int64_t chunk_views, int64_t window_views,
                                    ReadAheadCounters* counters = nullptr);

}  // namespace odu::storage::internal
