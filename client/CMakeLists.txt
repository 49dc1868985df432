# client/: the robot-side library.
#
# odu_client: the gRPC client library (src/client.cc, src/learn.cc).
if(TARGET odu_proto)
  add_library(odu_client STATIC src/client.cc src/learn.cc)
  add_library(odu::client ALIAS odu_client)
  target_include_directories(odu_client PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  target_link_libraries(odu_client
    PUBLIC absl::status absl::statusor
    PRIVATE odu_proto odu_concurrency gRPC::grpc++ absl::strings absl::str_format odu_warnings)
endif()

# ---------------------------------------------------------------------------------------------
# odu_client_roi: ROI extraction from organized point clouds (ODUfinder paper, sec. IV-A).
# PCL is a PRIVATE dependency: its types never reach include/odu/client/roi.h, and its headers
# (slow, noisy) are compiled only in the library's sources (src/roi.cc, the extraction's stages;
# src/roi_geometry.cc, src/roi_clusters.cc and their private headers; src/pcd_io.cc, LoadPcd) and
# in roi_eval_test.cc, as SYSTEM includes.
# Expects from the top level: the odu_warnings INTERFACE target, find_package(GTest),
# include(GoogleTest), enable_testing(); optionally ODU_DATA_DIR (the real datasets).
# Debian's VTK 9.1 config, which PCLConfig loads for pcl_io, looks for MPI's C bindings.
get_property(odu_languages GLOBAL PROPERTY ENABLED_LANGUAGES)
if(NOT "C" IN_LIST odu_languages)
  message(FATAL_ERROR "client/ needs the C language enabled (project(... LANGUAGES C CXX)): "
                      "PCL loads Debian's VTK config, which needs MPI::MPI_C")
endif()
find_package(PCL 1.13 REQUIRED
             COMPONENTS common io filters segmentation search kdtree sample_consensus features)
find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc imgcodecs)
find_package(absl REQUIRED)
# The PCL libraries themselves, not ${PCL_LIBRARIES}: that list also holds VTK, Qt, OpenNI and
# Boost (for pcl_visualization's users), none of which the library needs.
set(ODU_PCL_LIBS pcl_common pcl_io pcl_segmentation pcl_search pcl_kdtree pcl_sample_consensus
                 FLANN::FLANN)

add_library(odu_client_roi src/roi.cc src/roi_geometry.cc src/roi_clusters.cc src/pcd_io.cc)
add_library(odu::client_roi ALIAS odu_client_roi)
target_include_directories(odu_client_roi PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_include_directories(odu_client_roi SYSTEM PRIVATE ${PCL_INCLUDE_DIRS} ${OpenCV_INCLUDE_DIRS})
# Debian's PCL was built with Eigen's plain-malloc allocator; under ASan Eigen switches to its own
# (__SANITIZE_ADDRESS__), and a PointCloud resized in libpcl and freed here crashes. Pin it.
set(ODU_PCL_DEFINITIONS ${PCL_DEFINITIONS} EIGEN_MALLOC_ALREADY_ALIGNED=1)
target_compile_definitions(odu_client_roi PRIVATE ${ODU_PCL_DEFINITIONS})
target_link_libraries(odu_client_roi
  PUBLIC absl::status absl::statusor
  PRIVATE ${ODU_PCL_LIBS} ${OpenCV_LIBS} absl::strings absl::flat_hash_map odu_warnings)

if(NOT DEFINED ODU_DATA_DIR)
  set(ODU_DATA_DIR "${CMAKE_SOURCE_DIR}/../shared/data")
endif()

# Unit tests: synthetic scenes made in the test, no files.
add_executable(roi_test src/roi_test.cc)
target_include_directories(roi_test SYSTEM PRIVATE ${OpenCV_INCLUDE_DIRS})
target_link_libraries(roi_test PRIVATE odu_client_roi ${OpenCV_LIBS} GTest::gtest_main odu_warnings)
gtest_discover_tests(roi_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300 LABELS unit)

# Evaluation on the 18 mOSD clouds ($ODU_DATA or ODU_DATA_DIR); skips when they are absent.
add_executable(roi_eval_test src/roi_eval_test.cc)
target_include_directories(roi_eval_test SYSTEM PRIVATE ${PCL_INCLUDE_DIRS} ${OpenCV_INCLUDE_DIRS})
target_compile_definitions(roi_eval_test PRIVATE ${ODU_PCL_DEFINITIONS}
                                                 ODU_DATA_DIR_DEFAULT="${ODU_DATA_DIR}")
target_link_libraries(roi_eval_test PRIVATE odu_client_roi ${ODU_PCL_LIBS} ${OpenCV_LIBS}
                                            absl::strings absl::str_format GTest::gtest_main
                                            odu_warnings)
gtest_discover_tests(roi_eval_test DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 900)
