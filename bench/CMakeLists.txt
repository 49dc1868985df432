# Benchmarks: each prints ratios measured side by side in one run (ours / baseline), with the
# median of several repetitions. Figures and the commands that reproduce them: docs/BENCHMARKS.md.
# Every benchmark parses its flags with CLI11 (bench_flags.h).
function(odu_bench name)
  add_executable(${name} ${name}.cc)
  target_link_libraries(${name} PRIVATE odu_core CLI11::CLI11 ${ARGN} odu_warnings)
  target_include_directories(${name} PRIVATE ${CMAKE_SOURCE_DIR}/core/src ${CMAKE_SOURCE_DIR}/tests)
endfunction()

odu_bench(bench_quantize odu_test_support)
odu_bench(bench_tree_build odu_test_support)
odu_bench(bench_index)
odu_bench(bench_recognition odu_test_support)
odu_bench(bruteforce_baseline nlohmann_json::nlohmann_json)
odu_bench(make_small_crops)
# Our SIFT against cv::SIFT (docs/SIFT.md): speed ratios, repeatability, matching score.
odu_bench(bench_sift odu_test_support nlohmann_json::nlohmann_json)

# Service benchmarks (docs/BENCHMARKS.md, "Service"): the gRPC server against the library it
# serves, in one process; start-up time and memory of a large library.
find_package(spdlog REQUIRED)
odu_bench(bench_server odu_server odu_client odu_test_support spdlog::spdlog)
odu_bench(bench_startup odu_library odu_test_support)
# Trust (docs/SECURITY.md): TLS and the token check per call, and the handshake.
odu_bench(bench_tls odu_server odu_test_support spdlog::spdlog)
target_compile_definitions(bench_tls PRIVATE ODU_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
odu_bench(bench_bounds odu_library odu_test_support)
# Decoding (docs/BENCHMARKS.md): TurboJPEG in DecodeChecked against cv::imdecode.
odu_bench(bench_decode odu_input_check odu_test_support)
# Replicas (docs/BENCHMARKS.md): PostgreSQL against SQLite, convergence, start-up.
odu_bench(bench_replicas odu_library odu_pg_testing odu_test_support)
# Overload (docs/BENCHMARKS.md): odufinder-load, a load generator any operator can run.
add_executable(odufinder-load odufinder_load.cc)
target_link_libraries(odufinder-load PRIVATE odu_proto gRPC::grpc++ CLI11::CLI11
                                             nlohmann_json::nlohmann_json Threads::Threads
                                             odu_warnings)
target_include_directories(odufinder-load PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
