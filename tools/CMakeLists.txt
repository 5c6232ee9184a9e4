# Tools that drive a running mps-server from outside, as any client would (gRPC stubs only):
# nothing under server/ includes them.

# mps-load: concurrent clients mixing every call against one mps-server (issue 17 §3); it starts
# the mps-server beside it unless given --server. The service tests run it (LoadSmoke), so it is
# built whenever the service is, benchmarks or not.
add_executable(mps-load mps-load/load.cpp)
target_link_libraries(mps-load PRIVATE mps_client_lib mps_wire mps_proto mps_sysinfo
                                       CLI11::CLI11 Threads::Threads)
# calls.h, beside it: the calls it makes, which the fault tests make too (header-only).
target_include_directories(mps-load PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/mps-load)
add_dependencies(mps-load mps-server)
