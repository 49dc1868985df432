# odu_server: the gRPC service over core and storage; odufinder-server: the program.
add_subdirectory(library)

find_package(spdlog REQUIRED)
# The checks on untrusted image bytes, apart from the service so that their unit test (run
# under the asan preset too) links neither gRPC nor protobuf.
# JPEG through libjpeg-turbo's TurboJPEG API (jpeg_decode.h: it reports the corrupt data that
# cv::imdecode hides).
find_package(PkgConfig REQUIRED)
pkg_check_modules(TURBOJPEG REQUIRED IMPORTED_TARGET libturbojpeg)
add_library(odu_input_check STATIC src/input_check.cc src/jpeg_decode.cc)
target_include_directories(odu_input_check PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_include_directories(odu_input_check SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(odu_input_check
  PUBLIC ${OpenCV_LIBS} absl::status absl::statusor
  PRIVATE PkgConfig::TURBOJPEG absl::strings absl::str_format odu_warnings)

# Identities, roles and the tokens file (auth.h), and backups confined to --backup-dir: gRPC-free
# too, so that their test runs under asan; the CLI links it for `odufinder token new`.
find_package(OpenSSL REQUIRED)
add_library(odu_auth STATIC src/auth.cc src/backup_dir.cc)
target_include_directories(odu_auth PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(odu_auth
  PUBLIC odu_core odu_storage odu_input_check absl::status absl::statusor
  PRIVATE OpenSSL::Crypto absl::strings absl::str_format absl::flat_hash_map odu_warnings)

# Metrics (metrics.h): prometheus-cpp (Debian prometheus-cpp-dev) serves the text format over
# HTTP; histograms and label handling are not ours to write.
find_package(prometheus-cpp REQUIRED)
add_library(odu_server STATIC src/health.cc src/metrics.cc src/model_options_proto.cc
                       src/service.cc src/tls.cc src/transport.cc)
add_library(odu::server ALIAS odu_server)
target_include_directories(odu_server PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(odu_server
  PUBLIC odu_library odu_auth odu_input_check odu_core odu_storage odu_proto absl::flat_hash_map
         spdlog::spdlog nlohmann_json::nlohmann_json prometheus-cpp::core prometheus-cpp::pull
  PRIVATE absl::str_format
  PRIVATE odu_warnings)

# The HTTP/JSON API and the operators' page (http_api.h): Debian's cpp-httplib (a compiled
# library there, with OpenSSL), over the client library on the server's in-process channel. The
# page's files (web/) are compiled in, so the server is one file to deploy.
pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
file(READ ${CMAKE_CURRENT_SOURCE_DIR}/web/index.html ODU_WEB_INDEX_HTML)
file(READ ${CMAKE_CURRENT_SOURCE_DIR}/web/app.js ODU_WEB_APP_JS)
foreach(text ODU_WEB_INDEX_HTML ODU_WEB_APP_JS)
  if("${${text}}" MATCHES "\\)odu_web\"")
    message(FATAL_ERROR "server/web: a file holds the raw-string end )odu_web\"")
  endif()
endforeach()
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS
             ${CMAKE_CURRENT_SOURCE_DIR}/web/index.html ${CMAKE_CURRENT_SOURCE_DIR}/web/app.js)
configure_file(web/web_assets.h.in ${CMAKE_CURRENT_BINARY_DIR}/generated/web_assets.h @ONLY)
add_library(odu_http STATIC src/http_api.cc)
target_include_directories(odu_http PRIVATE ${CMAKE_CURRENT_BINARY_DIR}/generated)
target_link_libraries(odu_http
  PUBLIC odu_auth odu_input_check odu_client_json gRPC::grpc++ absl::statusor
  PRIVATE PkgConfig::HTTPLIB OpenSSL::SSL spdlog::spdlog absl::strings odu_warnings)

add_executable(odufinder-server src/main.cc)
target_compile_definitions(odufinder-server PRIVATE ODU_VERSION="${PROJECT_VERSION}")
target_link_libraries(odufinder-server PRIVATE odu_server odu_http CLI11::CLI11 gRPC::grpc++_reflection absl::str_format OpenSSL::Crypto
                                               odu_warnings)

add_executable(input_check_test src/input_check_test.cc)
target_link_libraries(input_check_test PRIVATE odu_input_check GTest::gtest_main GTest::gmock
                                               odu_warnings)
gtest_discover_tests(input_check_test DISCOVERY_TIMEOUT 60 PROPERTIES LABELS unit)

add_executable(auth_test src/auth_test.cc)
target_link_libraries(auth_test PRIVATE odu_auth odu_storage GTest::gtest_main GTest::gmock
                                        odu_warnings)
gtest_discover_tests(auth_test DISCOVERY_TIMEOUT 60 PROPERTIES LABELS unit)
