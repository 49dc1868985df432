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
if(ODU_BUILD_BENCH)
  add_subdirectory(bench)
endif()
