#include "backup_dir.h"

#include <fcntl.h>
#include <stdio.h>
#include <sys/random.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <system_error>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "input_check.h"

namespace odu::server {
namespace {

// A name no request can ask for (requests may not start with '.'), 128 random bits.
std::string TemporaryName() {
  uint64_t r[2] = {0, 0};
  if (getrandom(r, sizeof(r), 0) != static_cast<ssize_t>(sizeof(r))) {
    r[0] = static_cast<uint64_t>(::getpid()) ^ static_cast<uint64_t>(::time(nullptr));
  }
  return absl::StrFormat(".odufinder-backup-%016x%016x", r[0], r[1]);
}

// Moves dir/from to dir/to unless dir/to exists; errno EEXIST when it does.
int RenameNoReplace(int dir_fd, const std::string& from, const std::string& to) {
  if (renameat2(dir_fd, from.c_str(), dir_fd, to.c_str(), RENAME_NOREPLACE) == 0) return 0;
  if (errno != EINVAL && errno != ENOSYS) return -1;
  // A file system without RENAME_NOREPLACE: link(2) never replaces either.
  if (linkat(dir_fd, from.c_str(), dir_fd, to.c_str(), 0) != 0) return -1;
  unlinkat(dir_fd, from.c_str(), 0);
  return 0;
}

}  // namespace

absl::Status CheckBackupName(std::string_view name) {
  auto bad = [&](const std::string& why) {
    return absl::InvalidArgumentError(
        absl::StrCat("backup name ", QuoteForLog(name), " ", why,
                     "; a backup is a file name inside the server's --backup-dir"));
  };
  if (name.empty()) return bad("is empty");
  if (name.size() > static_cast<size_t>(kMaxBackupNameBytes)) {
    return bad(absl::StrCat("is ", name.size(), " bytes, at most ", kMaxBackupNameBytes));
  }
  for (char c : name) {
    const bool ok = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') ||
                    c == '.' || c == '_' || c == '-';
    if (!ok) return bad("has a character other than [A-Za-z0-9._-] (no path: no '/')");
  }
  if (name.front() == '.') return bad("starts with '.'");
  if (name.find("..") != std::string_view::npos) return bad("contains \"..\"");
  if (name.size() >= 8 && name.substr(name.size() - 8) == ".partial") {
    return bad("ends in .partial (the server's own files)");
  }
  return absl::OkStatus();
}

absl::Status CheckBackupDir(const std::string& dir) {
  if (dir.empty()) return absl::InvalidArgumentError("--backup-dir is empty");
  struct stat st {};
  if (::stat(dir.c_str(), &st) != 0 && errno == ENOENT) {
    // Created (not its parents: a mistyped path is not silently made) for the server's user.
    if (::mkdir(dir.c_str(), 0700) != 0) {
      return absl::FailedPreconditionError(absl::StrCat(
          "--backup-dir ", dir, ": cannot create it: ", std::generic_category().message(errno)));
    }
    return absl::OkStatus();
  }
  if (::stat(dir.c_str(), &st) != 0 || !S_ISDIR(st.st_mode)) {
    return absl::FailedPreconditionError(absl::StrCat("--backup-dir ", dir, " is not a directory"));
  }
  return absl::OkStatus();
}

absl::StatusOr<uint64_t> BackupInto(storage::Store& store, const std::string& dir,
                                    std::string_view name) {
  if (absl::Status s = CheckBackupName(name); !s.ok()) return s;
  const int dir_fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dir_fd < 0) {
    // No path: this reaches the caller (the server logged its --backup-dir at start-up).
    return absl::FailedPreconditionError(absl::StrCat("cannot open the server's backup folder: ",
                                                      std::generic_category().message(errno)));
  }
  struct Closer {
    int fd;
    ~Closer() { ::close(fd); }
  } closer{dir_fd};
  const std::string target(name);
  struct stat st {};
  if (fstatat(dir_fd, target.c_str(), &st, AT_SYMLINK_NOFOLLOW) == 0) {
    return absl::AlreadyExistsError(
        absl::StrCat("backup ", target, " exists in the backup folder; a backup never replaces"));
  }
  const std::string temp = TemporaryName();
  if (absl::Status s = store.Backup(dir + "/" + temp); !s.ok()) {
    unlinkat(dir_fd, temp.c_str(), 0);
    return s;
  }
  // The library's copy is for the server's user only, whatever the umask.
  fchmodat(dir_fd, temp.c_str(), 0600, 0);
  if (fstatat(dir_fd, temp.c_str(), &st, AT_SYMLINK_NOFOLLOW) != 0 || !S_ISREG(st.st_mode)) {
    return absl::InternalError(
        absl::StrCat("backup ", target, ": the copy is not where it was made"));
  }
  if (RenameNoReplace(dir_fd, temp, target) != 0) {
    const int err = errno;
    unlinkat(dir_fd, temp.c_str(), 0);
    if (err == EEXIST) {
      return absl::AlreadyExistsError(absl::StrCat(
          "backup ", target, " appeared in the backup folder meanwhile; a backup never replaces"));
    }
    return absl::InternalError(absl::StrCat(
        "backup ", target, ": cannot name the copy: ", std::generic_category().message(err)));
  }
  fsync(dir_fd);
  return static_cast<uint64_t>(st.st_size);
}

}  // namespace odu::server
