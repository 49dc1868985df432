# The gRPC API: odufinder/v1/*.proto (ours) and grpc/health/v1/health.proto (the standard
# health protocol, for clients) -> target odu_proto, generated code only.
find_program(ODU_GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)

set(odu_protos odufinder/v1/odufinder.proto grpc/health/v1/health.proto)
set(odu_proto_srcs)
foreach(p ${odu_protos})
  string(REGEX REPLACE "\\.proto$" "" base ${p})
  set(out ${CMAKE_CURRENT_BINARY_DIR}/${base})
  list(APPEND odu_proto_srcs ${out}.pb.cc ${out}.grpc.pb.cc)
  add_custom_command(
    OUTPUT ${out}.pb.cc ${out}.pb.h ${out}.grpc.pb.cc ${out}.grpc.pb.h
    COMMAND ${Protobuf_PROTOC_EXECUTABLE} --proto_path=${CMAKE_CURRENT_SOURCE_DIR}
            --cpp_out=${CMAKE_CURRENT_BINARY_DIR} --grpc_out=${CMAKE_CURRENT_BINARY_DIR}
            --plugin=protoc-gen-grpc=${ODU_GRPC_CPP_PLUGIN} ${p}
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${p}
    COMMENT "protoc ${p}")
endforeach()

# The generated files alone (scripts/clang-checks.sh needs the headers, not the objects).
add_custom_target(odu_proto_generated DEPENDS ${odu_proto_srcs})
add_library(odu_proto STATIC ${odu_proto_srcs})
# Linked into the client's shared library (client/CMakeLists.txt) as well as the programs.
set_target_properties(odu_proto PROPERTIES POSITION_INDEPENDENT_CODE ON)
add_library(odu::proto ALIAS odu_proto)
# Generated code is not ours to warn about.
target_include_directories(odu_proto SYSTEM PUBLIC ${CMAKE_CURRENT_BINARY_DIR})
target_link_libraries(odu_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)
