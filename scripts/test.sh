#!/usr/bin/env bash
# Installs what is missing, builds, and runs every check CI runs, each timed (a table at the end):
#   format  clang-format --dry-run --Werror over every C++ file (scripts/check-format.sh)
#   dev     the dev preset (gcc, RelWithDebInfo, warnings as errors): built, every test (ctest)
#   asan    the asan preset (AddressSanitizer + UndefinedBehaviorSanitizer): the unit tests
#           (ctest label "unit": core, storage, library, server input checks, ROI) built and run
#   clang   the clang preset, each translation unit parsed once (scripts/clang-checks.sh):
#           clang-14 with -Wthread-safety -Werror over every source and every test that takes
#           locks itself, so the lock annotations (ABSL_GUARDED_BY, ...) are checked, and
#           clang-tidy with the checks of .clang-tidy, warnings as errors, over the non-test
#           sources
#   fuzz    the libFuzzer targets (tests/fuzz, the fuzz preset) built and each run briefly
#           ($ODU_FUZZ_SECONDS, default 5) from its seed corpus; scripts/fuzz.sh runs them long
# The 3-minute idle-connection test (Server.IdleClientConnectionIsKeptAndReused) runs in the
# background from the end of the dev tests and is waited for last ("idle-test").
# Tests that read the real datasets use ../shared/data (or $ODU_DATA) and skip with a message
# when it is absent. ODU_CHECKS="dev asan" runs some of them; ODU_PRESET (default dev) names
# the preset of the "dev" step.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/install-web-test.sh  # Chromium and playwright-core for the web page's test
checks="${ODU_CHECKS:-format dev asan clang fuzz}"
preset="${ODU_PRESET:-dev}"
timings=()
report() {
  echo "=== timings (s)"
  for t in "${timings[@]}"; do echo "  $t"; done
}
trap report EXIT
step() {
  local name=$1 t0=$SECONDS
  shift
  echo "=== $name"
  "$@"
  timings+=("$(printf '%-6s %5d' "$name" $((SECONDS - t0)))")
}
unit_tests=(features_test sift_test vocabulary_tree_test inverted_index_test segmentation_test
            verification_test calibration_test recognizer_test model_io_test training_sample_test
            thread_pool_test mutex_test model_options_test store_test sha256_test library_test
            input_check_test auth_test roi_test)
idle_test='^Server\.IdleClientConnectionIsKeptAndReused$'
idle_pid=""
for check in $checks; do
  case "$check" in
    format) step format bash scripts/check-format.sh ;;
    dev)
      step build env ODU_PRESET="$preset" bash scripts/build.sh
      step test ctest --preset "$preset" -j 2 --timeout 1200 -E "$idle_test"
      # The idle-connection test sleeps 3 minutes: it runs beside the next steps instead of
      # holding one of the two test slots; its result is collected at the end.
      ctest --preset "$preset" -R "$idle_test" --timeout 600 >"build/idle-test.log" 2>&1 &
      idle_pid=$! ;;
    asan)
      step asan-build bash -c "cmake --preset asan >/dev/null &&
                               cmake --build --preset asan --target ${unit_tests[*]}"
      # Debian's libgrpc/libprotobuf are not built with ASan; none of these tests links them
      # (input_check_test links odu_input_check, not the service).
      step asan-test env ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 \
        UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
        ctest --preset asan -L unit -j 2 --timeout 1200 ;;
    clang) step clang bash scripts/clang-checks.sh ;;
    fuzz) step fuzz bash scripts/fuzz.sh "${ODU_FUZZ_SECONDS:-5}" ;;
    *) echo "unknown check $check (format dev asan clang fuzz)"; exit 2 ;;
  esac
done
if [ -n "$idle_pid" ]; then
  idle_wait() {
    if ! wait "$idle_pid"; then
      cat build/idle-test.log
      return 1
    fi
    tail -n 3 build/idle-test.log
  }
  step idle-test idle_wait
fi
