# proto: the service contract (mps.v1) and the wire codec shared by server and client.

# --- mps_proto: generated messages and gRPC stubs -----------------------------------------------
set(MPS_PROTO_FILES
  mps/v1/mps.proto
  grpc/health/v1/health.proto
)
find_program(MPS_GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)

set(MPS_PROTO_OUT ${CMAKE_CURRENT_BINARY_DIR}/gen)
file(MAKE_DIRECTORY ${MPS_PROTO_OUT})
set(MPS_PROTO_SOURCES)
foreach(proto ${MPS_PROTO_FILES})
  string(REGEX REPLACE "\\.proto$" "" stem ${proto})
  set(generated
    ${MPS_PROTO_OUT}/${stem}.pb.cc ${MPS_PROTO_OUT}/${stem}.pb.h
    ${MPS_PROTO_OUT}/${stem}.grpc.pb.cc ${MPS_PROTO_OUT}/${stem}.grpc.pb.h)
  add_custom_command(
    OUTPUT ${generated}
    COMMAND protobuf::protoc
      --proto_path=${CMAKE_CURRENT_SOURCE_DIR}
      --proto_path=${Protobuf_INCLUDE_DIRS}
      --cpp_out=${MPS_PROTO_OUT}
      --grpc_out=${MPS_PROTO_OUT}
      --plugin=protoc-gen-grpc=${MPS_GRPC_CPP_PLUGIN}
      ${CMAKE_CURRENT_SOURCE_DIR}/${proto}
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${proto}
    COMMENT "protoc ${proto}"
    VERBATIM)
  list(APPEND MPS_PROTO_SOURCES ${MPS_PROTO_OUT}/${stem}.pb.cc ${MPS_PROTO_OUT}/${stem}.grpc.pb.cc)
endforeach()

add_library(mps_proto STATIC ${MPS_PROTO_SOURCES})
target_include_directories(mps_proto SYSTEM PUBLIC ${MPS_PROTO_OUT})
target_link_libraries(mps_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)
# Generated code is not ours to warn about.
target_compile_options(mps_proto PRIVATE -w)

# --- mps_wire: Draco and raw codecs of levels and details, proto <-> core conversions ---------------------
add_library(mps_wire STATIC
  src/codec.cpp
  src/codec_attributes.cpp
  src/detail_codec.cpp
  src/detail_attributes.cpp
  src/convert.cpp
  src/assembler.cpp
  src/raw.cpp
  src/delta.cpp
  src/detail_order.cpp
)
target_include_directories(mps_wire PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(mps_wire PUBLIC mps_core mps_proto PRIVATE draco::draco)
