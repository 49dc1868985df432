# Shared helpers for tests: where the datasets are, synthetic images made from opencv-doc
# samples. Integration and end-to-end tests live here; unit tests sit beside the code.
add_library(odu_test_support STATIC test_support.cc)
target_include_directories(odu_test_support PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(odu_test_support PUBLIC odu_core GTest::gtest PRIVATE odu_warnings)
target_compile_definitions(odu_test_support PRIVATE
  ODU_DATA_DIR_DEFAULT="${ODU_DATA_DIR}" ODU_OPENCV_SAMPLES="${ODU_OPENCV_SAMPLES}")

add_executable(eval_test eval_test.cc)
target_link_libraries(eval_test PRIVATE odu_core odu_cli_lib odu_test_support GTest::gtest_main
                                        odu_warnings)
# COST: without a previous run's times (a fresh clone, as in CI) ctest starts tests in this
# order, so the longest (about a minute each) are named to go first and none is left alone at
# the end of a parallel run.
gtest_discover_tests(eval_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 1500 COST 60)

add_test(NAME cli_end_to_end
         COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/cli_end_to_end.sh $<TARGET_FILE:odufinder>
                 ${ODU_OPENCV_SAMPLES})
set_tests_properties(cli_end_to_end PROPERTIES COST 25)

# The small-crop development set's maker (bench/make_small_crops.cc, docs/EVALUATION.md).
if(ODU_BUILD_BENCH)
  add_test(NAME make_small_crops
           COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/make_small_crops_test.sh
                   $<TARGET_FILE:make_small_crops> ${ODU_OPENCV_SAMPLES})
endif()

# ---------------------------------------------------------------------------------------------
# gRPC server integration tests: server_test starts the real odufinder-server binary as a child
# process (server_harness.h) and drives it through the generated stubs; it reads the database
# with SQLite directly after a SIGKILL.
find_package(SQLite3 REQUIRED)
# The reflection protocol's client side, for server_test only (see the .proto's header).
set(odu_refl_out ${CMAKE_CURRENT_BINARY_DIR}/proto/grpc/reflection/v1alpha/reflection)
add_custom_command(
  OUTPUT ${odu_refl_out}.pb.cc ${odu_refl_out}.pb.h ${odu_refl_out}.grpc.pb.cc
         ${odu_refl_out}.grpc.pb.h
  COMMAND ${CMAKE_COMMAND} -E make_directory ${CMAKE_CURRENT_BINARY_DIR}/proto
  COMMAND ${Protobuf_PROTOC_EXECUTABLE} --proto_path=${CMAKE_CURRENT_SOURCE_DIR}/proto
          --cpp_out=${CMAKE_CURRENT_BINARY_DIR}/proto --grpc_out=${CMAKE_CURRENT_BINARY_DIR}/proto
          --plugin=protoc-gen-grpc=${ODU_GRPC_CPP_PLUGIN} grpc/reflection/v1alpha/reflection.proto
  DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/proto/grpc/reflection/v1alpha/reflection.proto
  COMMENT "protoc reflection.proto (tests)")
add_custom_target(odu_test_reflection_proto_generated
                  DEPENDS ${odu_refl_out}.pb.cc ${odu_refl_out}.grpc.pb.cc)
add_library(odu_test_reflection_proto STATIC ${odu_refl_out}.pb.cc ${odu_refl_out}.grpc.pb.cc)
target_include_directories(odu_test_reflection_proto SYSTEM PUBLIC ${CMAKE_CURRENT_BINARY_DIR}/proto)
target_link_libraries(odu_test_reflection_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)

# Storage faults under a running server (fault_inject.c, LD_PRELOADed into it by server_test).
add_library(odu_fault_inject SHARED fault_inject.c)
target_link_libraries(odu_fault_inject PRIVATE ${CMAKE_DL_LIBS})
target_compile_options(odu_fault_inject PRIVATE -Wall -Wextra -Werror)

add_executable(server_test server_harness.cc server_test.cc)
target_link_libraries(server_test PRIVATE odu_proto odu_client odu_test_reflection_proto odu_test_support
                                          odu_core nlohmann_json::nlohmann_json GTest::gtest_main
                                          gRPC::grpc++ ${OpenCV_LIBS} SQLite::SQLite3
                                          Threads::Threads odu_warnings)
target_compile_definitions(server_test PRIVATE
  ODU_SERVER_BIN="$<TARGET_FILE:odufinder-server>"
  ODU_FAULT_INJECT="$<TARGET_FILE:odu_fault_inject>"
  ODU_TEMPLATE_CACHE_DIR="${CMAKE_CURRENT_BINARY_DIR}/template-cache")
add_dependencies(server_test odufinder-server odu_fault_inject)
gtest_discover_tests(server_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900 COST 10)

# Trust (issue 12): TLS, mTLS, tokens, roles, backups, audit against a real server.
add_executable(security_test server_harness.cc security_test.cc)
target_link_libraries(security_test PRIVATE odu_proto odu_client odu_test_support odu_core
                                            nlohmann_json::nlohmann_json GTest::gtest_main
                                            gRPC::grpc++ ${OpenCV_LIBS} Threads::Threads odu_warnings)
target_compile_definitions(security_test PRIVATE
  ODU_SERVER_BIN="$<TARGET_FILE:odufinder-server>" ODU_CLI_BIN="$<TARGET_FILE:odufinder>"
  ODU_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_dependencies(security_test odufinder-server odufinder)
gtest_discover_tests(security_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300 COST 5)

# Deployment files: YAML structure, probes, and that the server accepts the shipped configs.
find_package(Python3 REQUIRED COMPONENTS Interpreter)
add_test(NAME deploy_check
         COMMAND ${Python3_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/deploy_check.py
                 ${CMAKE_SOURCE_DIR} $<TARGET_FILE:odufinder-server>)

# The online commands of odufinder against a real server (smvs-dvd subset when the data is there).
add_test(NAME cli_online_end_to_end
         COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/cli_online_end_to_end.sh $<TARGET_FILE:odufinder>
                 $<TARGET_FILE:odufinder-server> ${ODU_OPENCV_SAMPLES} ${ODU_DATA_DIR})
set_tests_properties(cli_online_end_to_end PROPERTIES TIMEOUT 900 COST 25)

# The robot client library against a real server (and several robot processes at once).
add_executable(client_test server_harness.cc client_test.cc)
target_link_libraries(client_test PRIVATE odu_client odu_proto odu_test_support odu_core
                                          GTest::gtest_main gRPC::grpc++ odu_warnings)
target_compile_definitions(client_test PRIVATE ODU_SERVER_BIN="$<TARGET_FILE:odufinder-server>"
                                               ODU_CLI_BIN="$<TARGET_FILE:odufinder>")
add_dependencies(client_test odufinder-server odufinder)
gtest_discover_tests(client_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900)

# The robot's side end to end: RGB-D frame -> ROIs -> Recognize per ROI on a real server, and
# the same through `odufinder recognize-cloud`.
add_executable(robot_pipeline_test server_harness.cc robot_pipeline_test.cc)
target_link_libraries(robot_pipeline_test PRIVATE odu_client odu_client_roi odu_proto odu_test_support
                                                  odu_core nlohmann_json::nlohmann_json
                                                  GTest::gtest_main gRPC::grpc++ odu_warnings)
target_compile_definitions(robot_pipeline_test PRIVATE ODU_SERVER_BIN="$<TARGET_FILE:odufinder-server>"
                                                       ODU_CLI_BIN="$<TARGET_FILE:odufinder>")
add_dependencies(robot_pipeline_test odufinder-server odufinder)
gtest_discover_tests(robot_pipeline_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900)

# Replicas (issue 14): three real servers on one real PostgreSQL (odu_pg_testing).
add_executable(replica_test server_harness.cc replica_test.cc)
target_include_directories(replica_test PRIVATE ${CMAKE_SOURCE_DIR}/client/src)
target_link_libraries(replica_test PRIVATE odu_proto odu_client odu_pg_testing odu_test_support odu_core
                                           GTest::gtest_main gRPC::grpc++ ${OpenCV_LIBS}
                                           Threads::Threads odu_warnings)
target_compile_definitions(replica_test PRIVATE ODU_SERVER_BIN="$<TARGET_FILE:odufinder-server>")
add_dependencies(replica_test odufinder-server)
gtest_discover_tests(replica_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900 COST 20 LABELS replicas)

# The library module links no gRPC, protobuf or spdlog (its test, and bench_startup).
set(odu_library_only_bins $<TARGET_FILE:library_test>)
if(ODU_BUILD_BENCH)
  list(APPEND odu_library_only_bins $<TARGET_FILE:bench_startup>)
endif()
add_test(NAME no_grpc_in_library
         COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/no_grpc_in_library.sh ${CMAKE_SOURCE_DIR}
                 ${odu_library_only_bins})

# Every surface of the model options (proto, service, client, CLI flags, server flags, manifest,
# model file) agrees with core/model_options.h.
add_executable(options_surfaces_test options_surfaces_test.cc)
target_include_directories(options_surfaces_test PRIVATE ${CMAKE_SOURCE_DIR}/client/src
                                                         ${CMAKE_SOURCE_DIR}/cli)
target_link_libraries(options_surfaces_test PRIVATE odu_server odu_library odu_client odu_cli_lib
                                                    odu_proto odu_test_support GTest::gtest_main
                                                    odu_warnings)
target_compile_definitions(options_surfaces_test PRIVATE
  ODU_SERVER_BIN="$<TARGET_FILE:odufinder-server>" ODU_CLI_BIN="$<TARGET_FILE:odufinder>")
add_dependencies(options_surfaces_test odufinder-server odufinder)
gtest_discover_tests(options_surfaces_test DISCOVERY_TIMEOUT 60)

# What `cmake --install` and `cpack -G DEB` give a robot team, built against and run.
add_test(NAME install_client
         COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/install_test.sh ${CMAKE_BINARY_DIR} ${CMAKE_SOURCE_DIR}
                 $<TARGET_FILE:odufinder-server>)
set_tests_properties(install_client PROPERTIES TIMEOUT 600 COST 30)

# The HTTP/JSON API (server --http-listen, docs/HTTP.md) against real servers: open, and HTTPS
# with tokens. Debian's python (python3-opencv) and the standard library only.
find_program(ODU_DEBIAN_PYTHON NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
add_test(NAME http_api
         COMMAND ${ODU_DEBIAN_PYTHON} -m unittest -v http_api_test
         WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR})
set_tests_properties(http_api PROPERTIES
  TIMEOUT 600 COST 20 LABELS http
  ENVIRONMENT "ODU_SERVER_BIN=$<TARGET_FILE:odufinder-server>;ODU_CLI_BIN=$<TARGET_FILE:odufinder>;ODU_SOURCE_DIR=${CMAKE_SOURCE_DIR};ODU_OPENCV_SAMPLES=${ODU_OPENCV_SAMPLES};PYTHONDONTWRITEBYTECODE=1")

# The operators' page in headless Chromium (Debian's /usr/bin/chromium) driven by playwright-core
# (tests/web, installed by scripts/install-web-test.sh): skipped with a message when Chromium is
# absent (and only then). Screenshots go to web-artifacts/ in the build folder.
add_test(NAME web_page
         COMMAND node ${CMAKE_CURRENT_SOURCE_DIR}/web/page_test.mjs
         WORKING_DIRECTORY ${CMAKE_BINARY_DIR})
set_tests_properties(web_page PROPERTIES
  TIMEOUT 600 COST 20 LABELS http SKIP_RETURN_CODE 77
  ENVIRONMENT "ODU_SERVER_BIN=$<TARGET_FILE:odufinder-server>;ODU_OPENCV_SAMPLES=${ODU_OPENCV_SAMPLES};ODU_WEB_ARTIFACTS=${CMAKE_BINARY_DIR}/web-artifacts")
