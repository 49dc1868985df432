# client/python: the Python client (package `odufinder`), assembled in the build tree as
# ${CMAKE_CURRENT_BINARY_DIR}/odufinder: the sources of odufinder/ copied, _version.py, and the
# gRPC stubs (odufinder/v1/*_pb2*.py) generated from proto/ by Debian's protoc and its
# grpc_python_plugin (protobuf-compiler-grpc). It runs on Debian's python3-grpcio and
# python3-protobuf under /usr/bin/python3 (a pyenv python3 on PATH cannot see them).
find_program(ODU_GRPC_PYTHON_PLUGIN grpc_python_plugin)
find_program(ODU_SYSTEM_PYTHON NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(NOT ODU_GRPC_PYTHON_PLUGIN OR NOT ODU_SYSTEM_PYTHON)
  message(STATUS "python client: grpc_python_plugin or /usr/bin/python3 missing, not built")
  return()
endif()

include(GNUInstallDirs)
set(ODU_PYTHON_DIR ${CMAKE_CURRENT_BINARY_DIR} CACHE INTERNAL "the built python package's root")
set(pkg ${CMAKE_CURRENT_BINARY_DIR}/odufinder)
set(py_sources __init__.py _client.py _image.py py.typed)
set(py_outputs)
foreach(f ${py_sources})
  add_custom_command(OUTPUT ${pkg}/${f}
                     COMMAND ${CMAKE_COMMAND} -E copy_if_different
                             ${CMAKE_CURRENT_SOURCE_DIR}/odufinder/${f} ${pkg}/${f}
                     DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/odufinder/${f})
  list(APPEND py_outputs ${pkg}/${f})
endforeach()
file(CONFIGURE OUTPUT ${pkg}/_version.py
     CONTENT "__version__ = \"${PROJECT_VERSION}\"\n")
file(CONFIGURE OUTPUT ${pkg}/v1/__init__.py
     CONTENT "\"\"\"Generated gRPC stubs of proto/odufinder/v1 (protoc at build time).\"\"\"\n")
set(stubs ${pkg}/v1/odufinder_pb2.py ${pkg}/v1/odufinder_pb2_grpc.py)
set(proto ${PROJECT_SOURCE_DIR}/proto/odufinder/v1/odufinder.proto)
add_custom_command(
  OUTPUT ${stubs}
  COMMAND ${Protobuf_PROTOC_EXECUTABLE} --proto_path=${PROJECT_SOURCE_DIR}/proto
          --python_out=${CMAKE_CURRENT_BINARY_DIR} --grpc_python_out=${CMAKE_CURRENT_BINARY_DIR}
          --plugin=protoc-gen-grpc_python=${ODU_GRPC_PYTHON_PLUGIN} odufinder/v1/odufinder.proto
  DEPENDS ${proto}
  COMMENT "protoc --python_out odufinder/v1/odufinder.proto")
add_custom_target(odu_python ALL DEPENDS ${py_outputs} ${stubs})

# Installed (component python) where Debian's python3 looks: PREFIX/lib/python3/dist-packages.
set(ODU_PYTHON_INSTALL_DIR "lib/python3/dist-packages" CACHE STRING
    "where the Python package is installed, relative to the prefix")
install(DIRECTORY ${pkg} DESTINATION ${ODU_PYTHON_INSTALL_DIR} COMPONENT python
        PATTERN __pycache__ EXCLUDE)
install(PROGRAMS examples/recognize_rois.py
        DESTINATION ${CMAKE_INSTALL_DATADIR}/odufinder/examples COMPONENT python)

# Against a real odufinder-server on a free loopback port (started and stopped by the test).
add_test(NAME python_client
         COMMAND ${ODU_SYSTEM_PYTHON} -m unittest -v test_client
         WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR}/tests)
set_tests_properties(python_client PROPERTIES
  TIMEOUT 600 COST 20 LABELS python
  ENVIRONMENT "PYTHONPATH=${CMAKE_CURRENT_BINARY_DIR};ODU_SERVER_BIN=$<TARGET_FILE:odufinder-server>;ODU_OPENCV_SAMPLES=${ODU_OPENCV_SAMPLES};PYTHONDONTWRITEBYTECODE=1")
