# odu_concurrency: annotated locks (header only) and the thread pool, for every module; the
# client library links it without the engine.
add_library(odu_concurrency src/thread_pool.cc)
add_library(odu::concurrency ALIAS odu_concurrency)
# Linked into the client's shared library (client/CMakeLists.txt) as well as the programs.
set_target_properties(odu_concurrency PROPERTIES POSITION_INDEPENDENT_CODE ON)
target_include_directories(odu_concurrency PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(odu_concurrency
  PUBLIC absl::status absl::statusor absl::core_headers Threads::Threads
  PRIVATE absl::strings odu_warnings)

# odu_core: the pure recognition engine (no files, sockets, SQL, clocks, env or logging).
set(ODU_CORE_SOURCES
  src/features.cc
  src/sift.cc
  src/vocabulary_tree.cc
  src/tree_kmeans.cc
  src/inverted_index.cc
  src/segmentation.cc
  src/verification.cc
  src/calibration.cc
  src/calibration_queries.cc
  src/model_options.cc
  src/recognizer.cc
  src/training_sample.cc
  src/model_io.cc
  src/byte_io.cc
)
add_library(odu_core ${ODU_CORE_SOURCES})
# Our SIFT's loops are written for the vectorizer (sift.cc): -O3 whatever the build type's level;
# no errno from sqrt and no floating-point traps (which nothing here enables), so that selects
# and sqrt vectorize. Neither changes a result: no reassociation, no fast-math; and no fused
# multiply-add either, so that the SSE2, AVX2 and AVX-512 versions give the same bits.
set_source_files_properties(src/sift.cc PROPERTIES COMPILE_OPTIONS
                            "-O3;-fno-math-errno;-fno-trapping-math;-ffp-contract=off")
add_library(odu::core ALIAS odu_core)
target_include_directories(odu_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                    PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_include_directories(odu_core SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(odu_core
  PUBLIC ${OpenCV_LIBS} odu_concurrency absl::status absl::statusor absl::strings absl::span
  PRIVATE Eigen3::Eigen Threads::Threads odu_warnings)

function(odu_core_test name)
  add_executable(${name} src/${name}.cc)
  target_link_libraries(${name} PRIVATE odu_core odu_test_support GTest::gtest_main odu_warnings)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900 LABELS unit)
endfunction()

odu_core_test(features_test)
odu_core_test(sift_test)
odu_core_test(vocabulary_tree_test)
odu_core_test(inverted_index_test)
odu_core_test(segmentation_test)
odu_core_test(verification_test)
odu_core_test(calibration_test)
odu_core_test(recognizer_test)
odu_core_test(model_io_test)
odu_core_test(training_sample_test)
odu_core_test(thread_pool_test)
odu_core_test(mutex_test)
odu_core_test(model_options_test)
