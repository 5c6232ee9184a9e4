# server: the gRPC service (mps_server_lib, testable without a network) and mps-server.
add_library(mps_server_lib STATIC
  src/registry.cpp
  src/payload_cache.cpp
  src/logic.cpp
  src/service.cpp
  src/watchdog.cpp
  src/store.cpp
  src/data_dir.cpp
  src/store_postgres.cpp
  src/auth.cpp
  src/tls.cpp
  src/sealed.cpp
  src/footprint.cpp
)
target_include_directories(mps_server_lib PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(mps_server_lib PUBLIC mps_wire mps_proto mps_core gRPC::grpc++
                                            SQLite::SQLite3 OpenSSL::Crypto
                                     PRIVATE PostgreSQL::PostgreSQL)

add_executable(mps-server src/main.cpp)
target_link_libraries(mps-server PRIVATE mps_server_lib gRPC::grpc++_reflection CLI11::CLI11
                                         Threads::Threads)
install(TARGETS mps-server RUNTIME DESTINATION bin)

# mps-service-bench: streaming figures (time to first level, full stream, bytes against Draco);
# a benchmark, not a test.
add_executable(mps-service-bench bench/service_bench.cpp)
target_link_libraries(mps-service-bench PRIVATE mps_server_lib draco::draco CLI11::CLI11
                                                Threads::Threads)
# bench/igea_stand_in.h: the same Igea stand-in as mps-bench.
target_include_directories(mps-service-bench PRIVATE ${PROJECT_SOURCE_DIR}/bench)
target_compile_definitions(mps-service-bench PRIVATE
  MPS_SHARED_DATA_DIR="${CMAKE_SOURCE_DIR}/../shared/data")

# mps-load: concurrent clients mixing every call against one mps-server (issue 17 §3); it starts
# the mps-server beside it unless given --server.
add_executable(mps-load bench/load.cpp)
target_link_libraries(mps-load PRIVATE mps_client_lib mps_wire mps_proto CLI11::CLI11
                                       Threads::Threads)
# The calls it makes are the fault tests' (header-only).
target_include_directories(mps-load PRIVATE ${CMAKE_SOURCE_DIR}/tests/support)
add_dependencies(mps-load mps-server)
