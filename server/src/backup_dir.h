// Backups confined to one folder (--backup-dir): the request names a file, never a path; the
// file is created there exclusively, and nothing the server did not create is replaced or
// deleted (docs/SECURITY.md). No gRPC here (its unit test runs under asan).
#pragma once

#include <cstdint>
#include <string>
#include <string_view>

#include "absl/status/statusor.h"
#include "odu/storage/store.h"

namespace odu::server {

inline constexpr int kMaxBackupNameBytes = 64;

// A backup name: 1..kMaxBackupNameBytes bytes of [A-Za-z0-9._-], not starting with '.' (the
// server's own temporary files start with one), without "..", not ending in ".partial".
// INVALID_ARGUMENT naming it (escaped) and the rule it breaks.
absl::Status CheckBackupName(std::string_view name);

// A directory fit to hold backups: a directory, created (mode 0700, not its parents) when
// absent. FAILED_PRECONDITION when it is something else or cannot be made.
absl::Status CheckBackupDir(const std::string& dir);

// Writes a consistent copy of `store` to dir/name, which must not exist (ALREADY_EXISTS: a
// file, a folder or a symlink of that name is left alone). The copy is made under a random
// hidden name in `dir` (the store writes NAME.partial and renames it to NAME), then moved to
// `name` with renameat2(RENAME_NOREPLACE), which refuses an existing name atomically (a
// link(2) where the file system lacks it). Returns the bytes written.
absl::StatusOr<uint64_t> BackupInto(storage::Store& store, const std::string& dir,
                                    std::string_view name);

}  // namespace odu::server
