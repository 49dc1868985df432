// SqliteStore's maintenance: Backup, Checkpoint, IntegrityCheck and the test hook WriterPragma
// (sqlite_store_impl.h).
#include <fcntl.h>
#include <sqlite3.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <memory>
#include <string>
#include <system_error>
#include <utility>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "sqlite_connection.h"
#include "sqlite_sql.h"
#include "sqlite_store_impl.h"

namespace odu::storage::internal {
namespace {

// Makes a rename in `dir` durable.
absl::Status SyncDirectory(const std::filesystem::path& dir) {
  const int fd = ::open(dir.empty() ? "." : dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd < 0) {
    return absl::UnavailableError(absl::StrCat("Backup: open directory ", dir.string(), ": ",
                                               std::generic_category().message(errno)));
  }
  const int rc = ::fsync(fd);
  const int fsync_errno = errno;
  ::close(fd);
  if (rc != 0) {
    return absl::UnavailableError(absl::StrCat("Backup: fsync directory ", dir.string(), ": ",
                                               std::generic_category().message(fsync_errno)));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status SqliteStore::Backup(const std::string& path) {
  if (path.empty()) return absl::InvalidArgumentError("Backup: empty path");
  std::error_code ec;
  if (std::filesystem::equivalent(path, path_, ec)) {
    return absl::InvalidArgumentError(absl::StrCat("Backup: ", path, " is the database itself"));
  }
  // Written beside the target and renamed over it at the end: `path` is either the previous
  // backup or a complete new one, never half of one.
  const std::string partial = path + ".partial";
  for (const char* suffix : {"", "-journal", "-wal", "-shm"}) {
    std::filesystem::remove(partial + suffix, ec);  // leftovers of a crashed backup
  }
  absl::Status status = [&]() -> absl::Status {
    // A connection of its own: the copy holds one read transaction from start to end, which in
    // WAL mode pins a snapshot while writers carry on.
    absl::StatusOr<std::unique_ptr<Connection>> source =
        Connection::Open(path_, /*read_only=*/true, options_.busy_timeout_ms);
    if (!source.ok()) return source.status();
    absl::StatusOr<std::unique_ptr<Connection>> dest =
        Connection::Open(partial, /*read_only=*/false, options_.busy_timeout_ms);
    if (!dest.ok()) return dest.status();
    if (absl::Status set = (*dest)->Exec("PRAGMA synchronous = FULL", "Backup: set synchronous");
        !set.ok()) {
      return set;
    }
    sqlite3_backup* backup = sqlite3_backup_init((*dest)->db(), "main", (*source)->db(), "main");
    if (backup == nullptr) {
      return (*dest)->Error(sqlite3_extended_errcode((*dest)->db()), "Backup: start");
    }
    // -1: every page in one step, hence one snapshot; stepping in chunks would restart
    // whenever another connection writes in between.
    const int step_rc = sqlite3_backup_step(backup, -1);
    const int finish_rc = sqlite3_backup_finish(backup);
    if (step_rc != SQLITE_DONE) return (*dest)->Error(step_rc, "Backup: copy");
    if (finish_rc != SQLITE_OK) return (*dest)->Error(finish_rc, "Backup: finish");
    return absl::OkStatus();
  }();
  if (!status.ok()) {
    std::filesystem::remove(partial, ec);
    return status;
  }
  std::filesystem::rename(partial, path, ec);
  if (ec) {
    std::filesystem::remove(partial, ec);
    return absl::UnavailableError(
        absl::StrCat("Backup: rename ", partial, " to ", path, ": ", ec.message()));
  }
  return SyncDirectory(std::filesystem::path(path).parent_path());
}

absl::Status SqliteStore::ProbeWrite() {
  static constexpr absl::string_view kOp = "ProbeWrite";
  return Write(kOp, [&](Connection& c) -> absl::Status {
    // Rewrites the header's user_version with its own value (nothing reads it): one page
    // through the WAL and an fsync, as every commit.
    absl::StatusOr<int64_t> v = QueryInt(c, "PRAGMA user_version", kOp, std::nullopt, 0);
    if (!v.ok()) return v.status();
    return c.Exec(absl::StrCat("PRAGMA user_version = ", *v), kOp);
  });
}

absl::Status SqliteStore::Checkpoint() {
  core::MutexLock lock(&write_mu_);
  absl::StatusOr<Statement> s = writer_->Prepare(kCheckpoint, "Checkpoint");
  if (!s.ok()) return s.status();
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  // Columns: busy, WAL frames, frames checkpointed. Busy means a reader still needed older
  // frames when busy_timeout ran out.
  if (*row && s->ColumnInt(0) != 0) {
    return absl::UnavailableError(absl::StrCat("Checkpoint: readers of ", path_,
                                               " kept the WAL busy; ", s->ColumnInt(2), " of ",
                                               s->ColumnInt(1), " frames moved"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::string> SqliteStore::IntegrityCheck() {
  static constexpr absl::string_view kOp = "IntegrityCheck";
  absl::StatusOr<ReadPool::Lease> c = readers_.Acquire();
  if (!c.ok()) return c.status();
  std::vector<std::string> problems;
  {
    absl::StatusOr<Statement> s = (*c)->Prepare(kIntegrityCheck, kOp);
    if (!s.ok()) return s.status();
    while (true) {
      absl::StatusOr<bool> row = s->Step();
      if (!row.ok()) return row.status();
      if (!*row) break;
      std::string line = s->ColumnText(0);
      if (line != "ok") problems.push_back(std::move(line));
    }
  }
  // integrity_check leaves foreign keys out; the cascades rely on them.
  {
    absl::StatusOr<Statement> s = (*c)->Prepare(kForeignKeyCheck, kOp);
    if (!s.ok()) return s.status();
    while (true) {
      absl::StatusOr<bool> row = s->Step();
      if (!row.ok()) return row.status();
      if (!*row) break;
      problems.push_back(absl::StrCat("foreign key: row ", s->ColumnInt(1), " of ",
                                      s->ColumnText(0), " refers to a missing row of ",
                                      s->ColumnText(2)));
    }
  }
  if (problems.empty()) return std::string("ok");
  return absl::StrJoin(problems, "\n");
}

absl::StatusOr<std::string> SqliteStore::WriterPragma(absl::string_view name) {
  core::MutexLock lock(&write_mu_);
  return writer_->QueryText(absl::StrCat("PRAGMA ", name), "WriterPragma");
}

}  // namespace odu::storage::internal
