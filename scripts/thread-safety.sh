#!/usr/bin/env bash
# clang-14 with -Wthread-safety -Werror over every translation unit of ours (the clang preset's
# compile commands, front end only: -fsyntax-only, which is where the analysis runs), so that
# the lock annotations (core/include/odu/core/mutex.h: ABSL_GUARDED_BY,
# ABSL_EXCLUSIVE_LOCKS_REQUIRED, ...) are checked; gcc ignores them. Code generation is left
# out: it finds nothing more here and would double the time. Also leaves
# build/clang/compile_commands.json for scripts/tidy.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
cmake --preset clang >/dev/null
# The generated protobuf headers the service and client include.
cmake --build --preset clang --target odu_proto_generated odu_test_reflection_proto_generated >/dev/null
/usr/bin/python3 - "${ODU_JOBS:-2}" <<'PY'
import json, os, shlex, subprocess, sys
from concurrent.futures import ThreadPoolExecutor
jobs = int(sys.argv[1])
build = os.path.abspath("build") + os.sep
entries = [e for e in json.load(open("build/clang/compile_commands.json"))
           if not os.path.abspath(e["file"]).startswith(build)]  # generated code is not ours
def check(e):
    args = shlex.split(e["command"]) + ["-fsyntax-only"]
    p = subprocess.run(args, cwd=e["directory"], capture_output=True, text=True)
    return e["file"], p.returncode, p.stdout + p.stderr
failed = 0
with ThreadPoolExecutor(jobs) as pool:
    for path, rc, out in pool.map(check, entries):
        if rc != 0:
            failed += 1
            print(out[-20000:], end="")
print(f"clang -Wthread-safety -Werror: {len(entries) - failed} of {len(entries)} translation units clean")
sys.exit(1 if failed else 0)
PY
