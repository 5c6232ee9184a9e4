# server: the gRPC service (mps_server_lib, testable without a network) and mps-server.
add_library(mps_server_lib STATIC
  src/registry.cpp
  src/payload_cache.cpp
  src/logic.cpp
  src/service.cpp
  src/watchdog.cpp
  src/store.cpp
  src/store_records.cpp
  src/data_dir.cpp
  src/store_postgres.cpp
  src/auth.cpp
  src/tls.cpp
  src/sealed.cpp
  src/footprint.cpp
  src/fault_points.cpp
)
target_include_directories(mps_server_lib PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(mps_server_lib PUBLIC mps_wire mps_proto mps_core gRPC::grpc++
                                            SQLite::SQLite3 OpenSSL::Crypto
                                     PRIVATE PostgreSQL::PostgreSQL)

add_executable(mps-server src/main.cpp)
target_link_libraries(mps-server PRIVATE mps_server_lib mps_huge_pages gRPC::grpc++_reflection CLI11::CLI11
                                         Threads::Threads)
install(TARGETS mps-server RUNTIME DESTINATION bin)
