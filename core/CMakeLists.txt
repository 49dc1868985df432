# odu_core: the pure recognition engine (no files, sockets, SQL, clocks, env or logging).
set(ODU_CORE_SOURCES
  src/features.cc
  src/vocabulary_tree.cc
  src/inverted_index.cc
  src/segmentation.cc
  src/verification.cc
  src/calibration.cc
  src/recognizer.cc
  src/training_sample.cc
  src/model_io.cc
  src/byte_io.cc
)
add_library(odu_core ${ODU_CORE_SOURCES})
add_library(odu::core ALIAS odu_core)
target_include_directories(odu_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                    PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_include_directories(odu_core SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(odu_core
  PUBLIC ${OpenCV_LIBS} absl::status absl::statusor absl::strings absl::span
  PRIVATE Eigen3::Eigen Threads::Threads odu_warnings)
target_compile_options(odu_core PRIVATE -O3)

function(odu_core_test name)
  add_executable(${name} src/${name}.cc)
  target_link_libraries(${name} PRIVATE odu_core odu_test_support GTest::gtest_main odu_warnings)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900)
endfunction()

odu_core_test(features_test)
odu_core_test(vocabulary_tree_test)
odu_core_test(inverted_index_test)
odu_core_test(segmentation_test)
odu_core_test(verification_test)
odu_core_test(calibration_test)
odu_core_test(recognizer_test)
odu_core_test(model_io_test)
odu_core_test(training_sample_test)
