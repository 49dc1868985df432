#!/usr/bin/env bash
# The clang checks, one pass over every translation unit of ours in the clang preset's compile
# commands (clang-14 with -Wthread-safety -Werror, CMakePresets.json), each file parsed once:
#   - the non-test sources git tracks: clang-tidy with the curated checks of .clang-tidy,
#     warnings as errors. clang-tidy also reports the compiler's own diagnostics, so the lock
#     annotations (core/include/odu/core/mutex.h: ABSL_GUARDED_BY, ...) are checked there too:
#     a violation is an error named clang-diagnostic-thread-safety-analysis;
#   - the tests that take locks themselves (their text names core::Mutex, a MutexLock or an
#     ABSL_ lock annotation): the compiler's front end only (-fsyntax-only, where the analysis
#     runs; tidy's checks walk the whole AST, OpenCV's and gRPC's headers included, and are left
#     out there for CI's time). The other tests hold no lock of their own: the annotations of
#     the headers they include are checked in the sources above, and gcc's -Werror build covers
#     their warnings; they are skipped (ODU_CLANG_ALL_TESTS=1 parses them too).
# gcc ignores the annotations; code generation is left out: it finds nothing more here.
# Usage: scripts/clang-checks.sh [PATH_REGEX]  (only the files whose path matches; default all)
# ODU_JOBS (default 2) files at a time.
set -euo pipefail
cd "$(dirname "$0")/.."
cmake --preset clang >/dev/null
# The generated protobuf headers the service and client include.
cmake --build --preset clang --target odu_proto_generated odu_test_reflection_proto_generated >/dev/null
/usr/bin/python3 - "${ODU_JOBS:-2}" "${1:-}" <<'PY'
import json, os, re, shlex, subprocess, sys
from concurrent.futures import ThreadPoolExecutor
jobs, only = int(sys.argv[1]), re.compile(sys.argv[2])
root = os.getcwd()
build = os.path.join(root, "build") + os.sep
tracked = subprocess.run(["git", "ls-files", "*.cc"], capture_output=True, text=True,
                         check=True).stdout.split()
tidy = {os.path.join(root, f) for f in tracked
        if not f.endswith("_test.cc") and not f.startswith("tests/")}
locks = re.compile(r"core::Mutex|MutexLock|ABSL_[A-Z_]*(GUARDED_BY|LOCKS|REQUIRES|ACQUIRE|RELEASE)")
all_tests = os.environ.get("ODU_CLANG_ALL_TESTS") == "1"
def wanted(path):
    if path in tidy or all_tests:
        return True
    with open(path, errors="replace") as f:
        return locks.search(f.read()) is not None
ours = [e for e in json.load(open("build/clang/compile_commands.json"))
        if not os.path.abspath(e["file"]).startswith(build)  # generated code is not ours
        and only.search(os.path.relpath(e["file"], root))]
entries = [e for e in ours if wanted(os.path.abspath(e["file"]))]
skipped = len(ours) - len(entries)
def check(e):
    path = os.path.abspath(e["file"])
    if path in tidy:
        args = ["clang-tidy-14", "--quiet", "-p", "build/clang", path]
        cwd = root
    else:
        args = shlex.split(e["command"]) + ["-fsyntax-only"]
        cwd = e["directory"]
    p = subprocess.run(args, cwd=cwd, capture_output=True, text=True)
    return path in tidy, p.returncode, p.stdout + p.stderr
failed, tidied = 0, 0
with ThreadPoolExecutor(jobs) as pool:
    for was_tidied, rc, out in pool.map(check, entries):
        tidied += was_tidied
        if rc != 0:
            failed += 1
            print("\n".join(l for l in out.splitlines()
                            if not re.match(r"^\d+ warnings?( and \d+ errors?)? generated\.$", l))[-20000:])
print(f"clang checks: {len(entries) - failed} of {len(entries)} translation units clean "
      f"({tidied} through clang-tidy, {len(entries) - tidied} front end only; "
      f"{skipped} tests without locks of their own skipped)")
sys.exit(1 if failed else 0)
PY
