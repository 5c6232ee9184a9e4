# client: the `mps` command-line client (commands testable as a library) and its built-in models.

# mps_render: point sets drawn as shaded splats into PNG files (no gRPC).
find_package(PNG REQUIRED)
add_library(mps_render STATIC src/render.cpp)
target_include_directories(mps_render PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(mps_render PUBLIC mps_core PRIVATE PNG::PNG)

add_library(mps_client_lib STATIC
  src/commands.cpp
  src/generate.cpp
)
target_include_directories(mps_client_lib PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(mps_client_lib PUBLIC mps_render mps_wire mps_proto mps_core gRPC::grpc++)

add_executable(mps src/main.cpp)
target_link_libraries(mps PRIVATE mps_client_lib CLI11::CLI11)
install(TARGETS mps RUNTIME DESTINATION bin)
