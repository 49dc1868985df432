// The SQLite backend of Store (store.h), the embedded default.
//
// Schema (version in table schema_version, migrated forward on open; a database newer than
// this build is refused): objects(id, label UNIQUE, created_at); views(id, object_id -> objects
// ON DELETE CASCADE, request_id UNIQUE, source, robot_id, created_at, width, height,
// num_keypoints, image BLOB); features(view_id -> views CASCADE, feature_hash, keypoints BLOB,
// descriptors BLOB, width, height, PK(view_id, feature_hash)); models(id, tree BLOB,
// calibration BLOB, parameters_json, feature_hash, sha256, created_at, active);
// words(model_id -> models CASCADE, view_id -> views CASCADE, words BLOB, PK(model_id, view_id)).
// Blobs are little-endian: keypoints 5 float32 each (x, y, scale, angle, response), descriptors
// N x 128 bytes, words uint32 each.
// Also: ids are AUTOINCREMENT (never reused); big blobs are the last columns of their rows;
// indexes views(object_id), features(feature_hash, view_id), words(view_id) (the cascades),
// and a unique partial index that allows one active model. 64-bit hashes are stored bit for bit
// in SQLite's signed integers. Created_at columns are Unix epoch milliseconds.
//
// Connection settings: journal_mode=WAL, synchronous=FULL (an acknowledged write survives power
// loss), foreign_keys=ON, busy_timeout; writes use BEGIN IMMEDIATE; every statement is prepared.
// One write connection behind a mutex and a pool of read connections.
// New files get 16 KiB pages (a view's words fit in one page; see sqlite_store.cc); the WAL is
// cut back to 64 MiB after checkpoints (journal_size_limit).
//
// Concurrency: writes wait for each other on the mutex, then for other processes' write locks
// up to busy_timeout; past that a call fails with UNAVAILABLE (SQLITE_BUSY), having changed
// nothing, and may be retried. Reads never wait for writes (WAL). A read takes an idle pooled
// connection or opens one more when all are busy (no waiting, so a ForEach callback may read).
// A long ForEach keeps its snapshot, and with it the WAL, from being checkpointed until it ends.
#pragma once

#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "odu/storage/store.h"

namespace odu::storage {

struct SqliteOptions {
  int busy_timeout_ms = 5000;  // how long a connection waits for a lock before SQLITE_BUSY; >= 0
  int read_connections = 4;    // pooled read-only connections kept open; in [1, 64]
  // ForEachWords (start-up): helper threads, each on a connection of its own, read the rows
  // ahead of the scan so that several disk reads are in flight when the file is not in the page
  // cache; 0 = none; in [0, 16]. They only warm the page cache: their results are discarded,
  // and an error of theirs costs speed, never a row.
  int prefetch_threads = 4;
};

// Opens (creating when absent) the database at `path` and migrates its schema. `path` must be a
// file name (not ":memory:" or a URI: the pool's connections must reach the same file).
// INVALID_ARGUMENT for bad options; FAILED_PRECONDITION for a schema newer than this build;
// DATA_LOSS for a file that is not a database; UNAVAILABLE / INTERNAL for other SQLite errors,
// with SQLite's message and the path.
absl::StatusOr<std::unique_ptr<Store>> OpenSqliteStore(const std::string& path,
                                                       const SqliteOptions& options = {});

// The schema version this build writes.
int SqliteSchemaVersion();

}  // namespace odu::storage
