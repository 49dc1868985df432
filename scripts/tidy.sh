#!/usr/bin/env bash
# clang-tidy with the curated checks of .clang-tidy (warnings are errors) over every C++ source
# file of ours git tracks, with the compile commands of a configured build (default build/dev;
# the generated protobuf code is not ours). The thread-safety analysis is checked by the clang
# build (scripts/thread-safety.sh), not here.
set -euo pipefail
cd "$(dirname "$0")/.."
build="${1:-build/dev}"
[ -f "$build/compile_commands.json" ] || { echo "tidy: no $build/compile_commands.json"; exit 2; }
mapfile -t files < <(git ls-files '*.cc')
run-clang-tidy-14 -quiet -p "$build" -j "${ODU_JOBS:-2}" "${files[@]/#/$PWD/}" > /tmp/odu-tidy.$$ 2>&1 \
  || { grep -E "warning:|error:" -A3 /tmp/odu-tidy.$$ | head -200; rm -f /tmp/odu-tidy.$$; echo "tidy: FAILED"; exit 1; }
rm -f /tmp/odu-tidy.$$
echo "clang-tidy: ${#files[@]} files clean"
