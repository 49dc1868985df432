// A fault injector for the storage tests, loaded into odufinder-server with LD_PRELOAD: while
// the file named by $ODU_FAULT_FILE exists, every write to a file whose name ends in
// $ODU_FAULT_SUFFIX (default "-wal": SQLite's write-ahead log, where every commit goes) fails
// with the errno the file names ("ENOSPC", the default, or "EIO"). Lets a test fill the disk
// or break it under a running server, as root, without mounting anything.
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/types.h>
#include <unistd.h>

static int failing_errno(int fd) {
  const char* trigger = getenv("ODU_FAULT_FILE");
  if (trigger == NULL || access(trigger, F_OK) != 0) return 0;
  const char* suffix = getenv("ODU_FAULT_SUFFIX");
  if (suffix == NULL) suffix = "-wal";
  char link[64], path[4096];
  snprintf(link, sizeof link, "/proc/self/fd/%d", fd);
  const ssize_t n = readlink(link, path, sizeof path - 1);
  if (n <= 0) return 0;
  path[n] = '\0';
  const size_t len = strlen(path), slen = strlen(suffix);
  if (len < slen || strcmp(path + len - slen, suffix) != 0) return 0;
  char what[16] = {0};
  const int tfd = open(trigger, O_RDONLY | O_CLOEXEC);
  if (tfd >= 0) {
    if (read(tfd, what, sizeof what - 1) < 0) what[0] = '\0';
    close(tfd);
  }
  return strncmp(what, "EIO", 3) == 0 ? EIO : ENOSPC;
}

#define WRAP(ret, name, params, args)                                   \
  ret name params {                                                     \
    static ret(*real) params = NULL;                                    \
    if (real == NULL) real = (ret(*) params)dlsym(RTLD_NEXT, #name);    \
    const int e = failing_errno(fd);                                    \
    if (e != 0) {                                                       \
      errno = e;                                                        \
      return -1;                                                        \
    }                                                                   \
    return real args;                                                   \
  }

WRAP(ssize_t, write, (int fd, const void* buf, size_t count), (fd, buf, count))
WRAP(ssize_t, pwrite, (int fd, const void* buf, size_t count, off_t offset),
     (fd, buf, count, offset))
WRAP(ssize_t, pwrite64, (int fd, const void* buf, size_t count, off64_t offset),
     (fd, buf, count, offset))
