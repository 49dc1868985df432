#!/usr/bin/env bash
# Builds the libFuzzer targets (the fuzz preset: clang-14, ASan + UBSan) and runs each for
# SECONDS (default 600) on a copy of its seed corpus (tests/fuzz/corpus/<target>), which grows
# in build/fuzz/corpus/<target>. A crash stops that target: libFuzzer writes the input to
# build/fuzz/artifacts/<target>/; keep it in tests/fuzz/corpus/<target>/ once fixed, as a
# regression input. At the end, one line per target: executions, and whether it crashed.
#   scripts/fuzz.sh [SECONDS] [TARGET...]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-600}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(fuzz_image fuzz_mask fuzz_text fuzz_manifest fuzz_model_file fuzz_pcd)
cmake --preset fuzz >/dev/null
cmake --build --preset fuzz --target "${targets[@]}"
summary=()
status=0
for t in "${targets[@]}"; do
  corpus="build/fuzz/corpus/$t" artifacts="build/fuzz/artifacts/$t"
  mkdir -p "$corpus" "$artifacts"
  cp -n tests/fuzz/corpus/"$t"/* "$corpus"/ 2>/dev/null || true
  log="build/fuzz/$t.log"
  # -rss_limit_mb: a valid header may ask for an image of the fuzz limits (4 MP) and more.
  if "build/fuzz/tests/fuzz/$t" -max_total_time="$seconds" -rss_limit_mb=4096 -timeout=30 \
       -print_final_stats=1 -artifact_prefix="$artifacts/" "$corpus" >"$log" 2>&1; then
    result="ok"
  else
    result="CRASH (see $log and $artifacts)"
    status=1
  fi
  runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo "?")
  summary+=("$(printf '%-16s %12s executions  %s' "$t" "$runs" "$result")")
done
echo "=== fuzz ($seconds s each)"
for line in "${summary[@]}"; do echo "  $line"; done
exit $status
