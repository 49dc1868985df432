#!/usr/bin/env bash
# clang-format (the repository's .clang-format) over every C++ file git tracks: fails, listing
# the files and lines, when one is not formatted. `clang-format -i FILE` fixes one.
set -euo pipefail
cd "$(dirname "$0")/.."
mapfile -t files < <(git ls-files '*.cc' '*.h')
clang-format --dry-run --Werror "${files[@]}"
echo "clang-format: ${#files[@]} files formatted"
