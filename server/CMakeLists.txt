# odu_server: the gRPC service over core and storage; odufinder-server: the program.
add_subdirectory(library)

find_package(spdlog REQUIRED)
add_library(odu_server STATIC src/health.cc src/input_check.cc src/model_options_proto.cc
                              src/service.cc)
add_library(odu::server ALIAS odu_server)
target_include_directories(odu_server PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(odu_server
  PUBLIC odu_library odu_core odu_storage odu_proto absl::flat_hash_map
         spdlog::spdlog nlohmann_json::nlohmann_json
  PRIVATE absl::str_format
  PRIVATE odu_warnings)

add_executable(odufinder-server src/main.cc)
target_link_libraries(odufinder-server PRIVATE odu_server CLI11::CLI11 gRPC::grpc++_reflection absl::str_format
                                               odu_warnings)

add_executable(input_check_test src/input_check_test.cc)
target_link_libraries(input_check_test PRIVATE odu_server GTest::gtest_main odu_warnings)
gtest_discover_tests(input_check_test DISCOVERY_TIMEOUT 60 PROPERTIES LABELS unit)
