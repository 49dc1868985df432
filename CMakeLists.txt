cmake_minimum_required(VERSION 3.25)
project(odufinder VERSION 0.1.0 LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()

option(ODU_WERROR "Treat compiler warnings as errors (on in CI)" OFF)
option(ODU_BUILD_BENCH "Build the benchmarks in bench/" ON)
option(ODU_THREAD_SAFETY "clang's -Wthread-safety: the ABSL_GUARDED_BY / lock annotations" OFF)
option(ODU_FUZZ "The libFuzzer targets in tests/fuzz (clang; the fuzz preset)" OFF)

# Warnings for our own targets only; third-party headers come in as SYSTEM.
add_library(odu_warnings INTERFACE)
target_compile_options(odu_warnings INTERFACE -Wall -Wextra -Wpedantic -Wnon-virtual-dtor
                                              -Wno-missing-field-initializers)
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
  target_compile_options(odu_warnings INTERFACE -Wshadow=local)
endif()
if(ODU_THREAD_SAFETY)
  if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
    message(FATAL_ERROR "ODU_THREAD_SAFETY needs clang (the clang preset); gcc ignores the annotations")
  endif()
  target_compile_options(odu_warnings INTERFACE -Wthread-safety -Wthread-safety-beta)
endif()
if(ODU_WERROR)
  target_compile_options(odu_warnings INTERFACE -Werror)
endif()

find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc imgcodecs features2d calib3d flann)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(absl REQUIRED)
find_package(Threads REQUIRED)
find_package(GTest REQUIRED)
find_package(CLI11 REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)

enable_testing()
include(GoogleTest)
# Test code (every target that links GoogleTest) is compiled at -O1 in optimized builds: the
# code under test keeps the build type's -O2, and -O1 takes ~25 % less compile time over the
# test sources (332 -> 254 CPU-s on the dev preset), which is most of CI's dev build.
set(ODU_TEST_OPT_FLAG "-O1" CACHE STRING
    "Optimization flag of test code in optimized builds (empty = the build type's)")
if(ODU_TEST_OPT_FLAG AND CMAKE_BUILD_TYPE MATCHES "^(RelWithDebInfo|Release)$")
  foreach(t GTest::gtest GTest::gtest_main)
    if(TARGET ${t})
      set_property(TARGET ${t} APPEND PROPERTY INTERFACE_COMPILE_OPTIONS ${ODU_TEST_OPT_FLAG})
    endif()
  endforeach()
endif()

# Where the real datasets live for tests that read them (they skip when it is absent).
set(ODU_DATA_DIR "${CMAKE_SOURCE_DIR}/../shared/data" CACHE PATH "Real datasets (shared/data)")
# Debian's opencv-doc ships the sample images the self-contained tests warp.
set(ODU_OPENCV_SAMPLES "/usr/share/doc/opencv-doc/examples/data" CACHE PATH
    "OpenCV sample images (Debian package opencv-doc)")

add_subdirectory(core)
add_subdirectory(proto)
add_subdirectory(storage)
add_subdirectory(server)
add_subdirectory(client)
add_subdirectory(cli)
add_subdirectory(tests)
add_subdirectory(client/python)

# ---------------------------------------------------------------------------------------------
# Install and Debian packages (`cpack -G DEB` in the build directory; tests/install_test.sh):
#   server      odufinder-server and the odufinder CLI          -> odufinder-server
#   client_dev  the client libraries, headers, CMake package, pkg-config (client/CMakeLists.txt)
#                                                                 -> odufinder-client-dev
#   python      the Python package odufinder (client/python)    -> python3-odufinder
include(GNUInstallDirs)
install(TARGETS odufinder-server odufinder RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR}
        COMPONENT server)
# `cmake --install` / cpack install what the last build made; they do not build first.
set(CMAKE_SKIP_INSTALL_ALL_DEPENDENCY ON)
set(CPACK_GENERATOR DEB)
set(CPACK_PACKAGE_NAME odufinder)
set(CPACK_PACKAGE_VENDOR "odufinder")
set(CPACK_PACKAGE_CONTACT "odufinder maintainers <odufinder@localhost>")
set(CPACK_PACKAGE_DESCRIPTION_SUMMARY "textured object recognition service (ODUfinder)")
set(CPACK_PACKAGING_INSTALL_PREFIX /usr)
set(CPACK_DEB_COMPONENT_INSTALL ON)
set(CPACK_COMPONENTS_ALL server client_dev python)
set(CPACK_DEBIAN_FILE_NAME DEB-DEFAULT)
set(CPACK_DEBIAN_PACKAGE_SECTION science)
set(CPACK_DEBIAN_PACKAGE_SHLIBDEPS ON)
set(CPACK_DEBIAN_SERVER_PACKAGE_NAME odufinder-server)
set(CPACK_DEBIAN_SERVER_DESCRIPTION "odufinder gRPC recognition server and CLI")
set(CPACK_DEBIAN_CLIENT_DEV_PACKAGE_NAME odufinder-client-dev)
set(CPACK_DEBIAN_CLIENT_DEV_PACKAGE_DEPENDS "libabsl-dev")
set(CPACK_DEBIAN_CLIENT_DEV_DESCRIPTION
    "odufinder client libraries (gRPC client, RGB-D regions of interest) for C++")
set(CPACK_DEBIAN_PYTHON_PACKAGE_NAME python3-odufinder)
set(CPACK_DEBIAN_PYTHON_PACKAGE_ARCHITECTURE all)
set(CPACK_DEBIAN_PYTHON_PACKAGE_SHLIBDEPS OFF)
set(CPACK_DEBIAN_PYTHON_PACKAGE_DEPENDS "python3 (>= 3.9), python3-grpcio, python3-protobuf")
set(CPACK_DEBIAN_PYTHON_PACKAGE_SUGGESTS "python3-numpy, python3-opencv")
set(CPACK_DEBIAN_PYTHON_DESCRIPTION "odufinder Python client")
include(CPack)
if(ODU_FUZZ)
  add_subdirectory(tests/fuzz)
endif()
if(ODU_BUILD_BENCH)
  add_subdirectory(bench)
endif()
