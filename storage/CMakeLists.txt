# odu_storage: persistence behind odu::storage::Store; SQLite is the default backend,
# PostgreSQL (libpq) the one for fleets of servers on one library.
# SQLite, libpq and OpenSSL stay PRIVATE: their types never reach the public headers.
find_package(SQLite3 REQUIRED)
find_package(OpenSSL REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(LIBPQ REQUIRED IMPORTED_TARGET libpq)

add_library(odu_storage
  src/blob_codec.cc
  src/pg_connection.cc
  src/pg_schema.cc
  src/pg_store.cc
  src/read_pool.cc
  src/sha256.cc
  src/sqlite_connection.cc
  src/sqlite_maintenance.cc
  src/sqlite_schema.cc
  src/sqlite_sql.cc
  src/sqlite_store.cc
  src/watched_store.cc
  src/words_prefetch.cc
)
add_library(odu::storage ALIAS odu_storage)
target_include_directories(odu_storage PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                       PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(odu_storage
  PUBLIC odu_core absl::status absl::statusor
  PRIVATE SQLite::SQLite3 PkgConfig::LIBPQ OpenSSL::Crypto odu_concurrency absl::strings absl::synchronization
          absl::function_ref absl::time odu_warnings)

# odu_storage_fake: the in-memory Store for tests of the modules above storage (fake_store.h).
add_library(odu_storage_fake STATIC src/fake_store.cc)
add_library(odu::storage_fake ALIAS odu_storage_fake)
target_link_libraries(odu_storage_fake PUBLIC odu_storage odu_concurrency
                                       PRIVATE absl::strings odu_warnings)

# odu_pg_testing: a real PostgreSQL server for tests (pg_test_server.h).
add_library(odu_pg_testing STATIC src/pg_test_server.cc)
target_include_directories(odu_pg_testing PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(odu_pg_testing PUBLIC absl::status absl::statusor
                                     PRIVATE PkgConfig::LIBPQ absl::strings odu_warnings)

function(odu_storage_test name)
  add_executable(${name} src/${name}.cc)
  # SQLite directly too: the tests inspect and forge database files by hand.
  target_link_libraries(${name} PRIVATE odu_storage odu_pg_testing SQLite::SQLite3
                                        PkgConfig::LIBPQ absl::strings GTest::gtest_main
                                        odu_warnings)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES LABELS unit)
endfunction()

odu_storage_test(store_test)
odu_storage_test(sha256_test)
