# client/: the robot-side library.
#
# odu_client: the gRPC client library (src/client.cc, src/learn.cc).
if(TARGET odu_proto)
  add_library(odu_client STATIC src/client.cc src/learn.cc)
  add_library(odu::client ALIAS odu_client)
  target_include_directories(odu_client PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  target_link_libraries(odu_client
    PUBLIC absl::status absl::statusor
    PRIVATE odu_proto gRPC::grpc++ absl::strings absl::str_format odu_warnings)
endif()

