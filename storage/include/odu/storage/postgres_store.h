// The PostgreSQL backend of Store (store.h), for fleets whose servers share one library.
//
// Schema (version in table schema_version, migrated forward on open under an advisory lock, so
// replicas starting together migrate once; a database newer than this build is refused): the
// tables of the SQLite store (sqlite_store.h) with the same columns and blob layouts (bytea,
// stored uncompressed: descriptors and JPEGs do not compress), ids from identity columns (never
// reused), 64-bit hashes bit for bit in bigint, plus changes(seq, kind, view_id, model_id, at):
// an append-only log of what other servers on the same database must apply (view added, view
// deleted, model activated), written in the same transaction as the change.
//
// Durability: every mutating call is one transaction, committed with synchronous_commit as the
// server is configured (on by default: the commit is on the server's disk when the call
// returns OK).
// Concurrency: every write transaction first takes one transaction-level advisory lock, so
// writes from all servers on the database are serialized (as SQLite's one writer is) and the
// change log's sequence numbers commit in order: a reader that has seen seq N never later finds
// a smaller one appear. A write that waits longer than `lock_timeout_ms` for it fails with
// UNAVAILABLE, having changed nothing. Reads run beside writes (MVCC); a ForEach walk runs in
// one REPEATABLE READ transaction and pages through its rows, so it sees the snapshot it started
// on while its callback reads and writes on other connections.
// Connections: a pool; a read or write takes an idle one or opens another (a ForEach callback
// must not wait for the walk's own connection); broken connections are dropped, so after the
// database comes back the next call reconnects. A call whose connection broke fails with
// UNAVAILABLE; for a commit whose answer was lost that means "may have been applied", which is
// why AddView takes a request_id.
// Passwords: never in the connection string (refused); libpq reads PGPASSWORD or the file
// PGPASSFILE (default ~/.pgpass).
#pragma once

#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "odu/storage/store.h"

namespace odu::storage {

struct PostgresOptions {
  int connections = 4;         // idle connections kept open; in [1, 64]
  int connect_timeout_s = 5;   // per connection attempt; in [1, 600]
  int lock_timeout_ms = 5000;  // how long a write waits for the write lock; in [1, 600000]
  // Where Backup finds pg_dump (Debian: postgresql-client-15); empty: PATH, then
  // /usr/lib/postgresql/15/bin.
  std::string pg_dump;
};

// True for the connection strings this backend takes: postgresql:// and postgres:// URIs.
bool IsPostgresUri(const std::string& db);

// Connects to `uri` (a libpq connection URI, postgresql://USER@HOST:PORT/DBNAME) and migrates
// its schema. INVALID_ARGUMENT for bad options or a URI that carries a password;
// UNAVAILABLE when the database cannot be reached; FAILED_PRECONDITION for a schema newer than
// this build or a database that holds other tables and no odufinder schema.
absl::StatusOr<std::unique_ptr<Store>> OpenPostgresStore(const std::string& uri,
                                                         const PostgresOptions& options = {});

// The schema version this build writes.
int PostgresSchemaVersion();

}  // namespace odu::storage
