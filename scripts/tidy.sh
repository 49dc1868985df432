#!/usr/bin/env bash
# clang-tidy with the curated checks of .clang-tidy (warnings are errors) over every non-test C++
# source file git tracks (tests are left out for CI's time: tidy walks each file's whole AST,
# OpenCV's and gRPC's headers included), with the compile commands of a configured clang build
# (default build/clang, which scripts/thread-safety.sh configures). The lock annotations are
# checked by scripts/thread-safety.sh, not here.
set -euo pipefail
cd "$(dirname "$0")/.."
build="${1:-build/clang}"
[ -f "$build/compile_commands.json" ] || { echo "tidy: no $build/compile_commands.json"; exit 2; }
mapfile -t files < <(git ls-files '*.cc' | grep -v -e '_test\.cc$' -e '^tests/')
log=$(mktemp)
if ! run-clang-tidy-14 -quiet -p "$build" -j "${ODU_JOBS:-2}" "${files[@]/#/^$PWD/}" >"$log" 2>&1; then
  grep -E "(warning|error):" -A3 "$log" | head -300
  rm -f "$log"
  echo "clang-tidy: FAILED"
  exit 1
fi
rm -f "$log"
echo "clang-tidy: ${#files[@]} files clean"
