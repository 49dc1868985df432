#!/usr/bin/env bash
# ThreadSanitizer run of the concurrent parts (not in CI: the instrumented build and the runs
# take ~10 min of build and ~13 min of tests on 2 cores, most of CI's budget). Builds the tsan
# preset (test and server both instrumented) and runs the tests that exercise concurrency: the
# fair shared mutex and the thread pool, the library (retrains with writes and cancels in every
# phase, over the in-memory store), the index's threaded batch load and refresh, SQLite's writer and readers,
# Recognize + AddView during a retrain's swap, idempotent AddView, a second retrain while one
# runs, SIGKILL durability (its restarts load the library on --load-threads threads), and
# recognitions across model swaps with the old models' words retired behind them (that one
# alone takes ~4 min instrumented), the shutdown's drain and the health service's watches, and
# the client library's concurrent calls (RecognizeAll, several robot processes). Suppressions (tests/tsan.supp) cover only Debian's
# uninstrumented gRPC, absl, protobuf, OpenCV/TBB and GDAL. Exit status: the first failure's.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
cmake --preset tsan
cmake --build --preset tsan --target mutex_test thread_pool_test inverted_index_test store_test library_test \
  server_test odufinder-server client_test odufinder
export TSAN_OPTIONS="suppressions=$PWD/tests/tsan.supp halt_on_error=1 second_deadlock_stack=1"
build/tsan/core/mutex_test
build/tsan/core/thread_pool_test
build/tsan/server/library/library_test
build/tsan/core/inverted_index_test --gtest_filter='*AddBatch*:*Concurrent*'
build/tsan/storage/store_test
build/tsan/tests/server_test --gtest_filter='Server.RecognizeAndAddViewDuringRetrainSwap:Server.AddViewIsIdempotentPerRequestId:Server.SecondRetrainWhileRunningThenCancel:Server.AcknowledgedViewsSurviveSigkill:Server.RecognizeAcrossSwapsWithoutFeatureCache:Server.ShutdownDrainsAndExitsZero:Server.HealthKnowsTheServerAndItsService'
build/tsan/tests/client_test --gtest_filter='ClientTest.RecognizeCancelledByAServerShuttingDownIsRetried:ClientTest.RecognizeAllOverlapsUpToMaxInFlight:ClientTest.RecognizeAllAnswersEveryImageInOrder:ClientTest.SeveralRobotProcessesShareOneLibrary'
echo "tsan: all passed"
