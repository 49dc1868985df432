# odu_library: the model library (store + in-memory model: AddView, Recognize, the retrain's
# phases, the snapshot swap, start-up) without gRPC, protobuf or spdlog, in its headers or on
# its link line (tests/no_grpc_in_library.sh checks the binaries that link it).
add_library(odu_library src/library.cc src/retrain.cc src/manifest.cc src/follow.cc)
add_library(odu::library ALIAS odu_library)
target_include_directories(odu_library PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                       PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(odu_library
  PUBLIC odu_core odu_storage odu_concurrency absl::status absl::statusor
  PRIVATE nlohmann_json::nlohmann_json absl::strings absl::str_format absl::flat_hash_map
          odu_warnings)

# Over the in-memory FakeStore: no files, no server process.
find_package(SQLite3 REQUIRED)  # the retention test reads the database file directly
add_executable(library_test src/library_test.cc)
target_link_libraries(library_test PRIVATE odu_library odu_storage odu_storage_fake
                                           odu_test_support SQLite::SQLite3 GTest::gtest_main
                                           odu_warnings)
gtest_discover_tests(library_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900 LABELS unit COST 10)
