# client/: the robot-side library.
#
# odu_client: the gRPC client library (src/client.cc, src/learn.cc), static, for the CLI and
# the tests; odufinder_client: the same objects as the installable shared library
# libodufinder-client.so (odufinder::client to find_package(odufinder) users, with the generated
# protobuf code inside it: a program links it alone, never odu_proto beside it).
include(GNUInstallDirs)
# odu_client_libraries(NAME EXPORT_NAME OUTPUT_NAME DEPS...): from the OBJECT library
# NAME_objects (position independent, compiled once), the static NAME (odu::NAME, for the CLI
# and the tests) and the shared odufinder_EXPORT_NAME (installed as libOUTPUT_NAME.so,
# odufinder::EXPORT_NAME), both linking DEPS privately and Abseil's status types publicly.
function(odu_client_libraries name export_name output_name)
  set(objects ${name}_objects)
  set(shared odufinder_${export_name})
  set_target_properties(${objects} PROPERTIES POSITION_INDEPENDENT_CODE ON)
  target_include_directories(${objects} PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  target_link_libraries(${objects} PUBLIC absl::status absl::statusor
                                   PRIVATE ${ARGN} odu_warnings)
  add_library(${name} STATIC $<TARGET_OBJECTS:${objects}>)
  add_library(odu::${export_name} ALIAS ${name})
  target_include_directories(${name} PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  add_library(${shared} SHARED $<TARGET_OBJECTS:${objects}>)
  set_target_properties(${shared} PROPERTIES
    OUTPUT_NAME ${output_name} EXPORT_NAME ${export_name}
    VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR})
  target_include_directories(${shared} PUBLIC
    $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
    $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
  foreach(t ${name} ${shared})
    target_link_libraries(${t} PUBLIC absl::status absl::statusor PRIVATE ${ARGN})
  endforeach()
endfunction()

if(TARGET odu_proto)
  add_library(odu_client_objects OBJECT src/client.cc src/learn.cc)
  odu_client_libraries(odu_client client odufinder-client
                       odu_proto odu_concurrency gRPC::grpc++ absl::strings absl::str_format)
  # odu_client_json: the JSON of the client's types, one schema for the CLI (online and offline)
  # and the server's HTTP API (docs/CLI.md); and src/in_process.h, a Client over the server's
  # own in-process channel (the HTTP gateway). Internal: not installed.
  add_library(odu_client_json STATIC src/client_json.cc)
  target_include_directories(odu_client_json PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
  target_link_libraries(odu_client_json PUBLIC odu_client nlohmann_json::nlohmann_json gRPC::grpc++
                                        PRIVATE odu_warnings)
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

# Like odu_client: one set of objects, a static library for the CLI and tests and the
# installable shared libodufinder-client-roi.so (odufinder::client_roi).
add_library(odu_client_roi_objects OBJECT
            src/roi.cc src/roi_geometry.cc src/roi_clusters.cc src/pcd_io.cc)
target_include_directories(odu_client_roi_objects SYSTEM PRIVATE ${PCL_INCLUDE_DIRS}
                                                                 ${OpenCV_INCLUDE_DIRS})
# Debian's PCL was built with Eigen's plain-malloc allocator; under ASan Eigen switches to its own
# (__SANITIZE_ADDRESS__), and a PointCloud resized in libpcl and freed here crashes. Pin it.
set(ODU_PCL_DEFINITIONS ${PCL_DEFINITIONS} EIGEN_MALLOC_ALREADY_ALIGNED=1)
target_compile_definitions(odu_client_roi_objects PRIVATE ${ODU_PCL_DEFINITIONS})
odu_client_libraries(odu_client_roi client_roi odufinder-client-roi
                     ${ODU_PCL_LIBS} ${OpenCV_LIBS} absl::strings absl::flat_hash_map)

# ---------------------------------------------------------------------------------------------
# Install (component client_dev): the two shared libraries, the headers, a CMake package
# (find_package(odufinder CONFIG) -> odufinder::client, odufinder::client_roi) and pkg-config
# files (odufinder-client, odufinder-client-roi). tests/install_test.sh builds against it.
if(TARGET odufinder_client)
  include(CMakePackageConfigHelpers)
  set(ODU_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/odufinder)
  install(TARGETS odufinder_client odufinder_client_roi EXPORT odufinderTargets
          LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT client_dev)
  install(FILES include/odu/client/client.h include/odu/client/learn.h include/odu/client/roi.h
          DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/odu/client COMPONENT client_dev)
  install(EXPORT odufinderTargets NAMESPACE odufinder:: DESTINATION ${ODU_CMAKE_DIR}
          COMPONENT client_dev)
  configure_package_config_file(odufinderConfig.cmake.in
                                ${CMAKE_CURRENT_BINARY_DIR}/odufinderConfig.cmake
                                INSTALL_DESTINATION ${ODU_CMAKE_DIR})
  write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/odufinderConfigVersion.cmake
                                   COMPATIBILITY SameMinorVersion)
  install(FILES ${CMAKE_CURRENT_BINARY_DIR}/odufinderConfig.cmake
                ${CMAKE_CURRENT_BINARY_DIR}/odufinderConfigVersion.cmake
          DESTINATION ${ODU_CMAKE_DIR} COMPONENT client_dev)
  # The prefix relative to the .pc file, so that an install anywhere (cmake --install --prefix,
  # a Debian package under /usr) is found where it is.
  file(RELATIVE_PATH odu_pc_up "/${CMAKE_INSTALL_LIBDIR}/pkgconfig" "/")
  string(REGEX REPLACE "/$" "" odu_pc_up "${odu_pc_up}")
  set(ODU_PC_PREFIX "\${pcfiledir}/${odu_pc_up}")
  foreach(pc odufinder-client odufinder-client-roi)
    configure_file(${pc}.pc.in ${CMAKE_CURRENT_BINARY_DIR}/${pc}.pc @ONLY)
    install(FILES ${CMAKE_CURRENT_BINARY_DIR}/${pc}.pc
            DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig COMPONENT client_dev)
  endforeach()
endif()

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
