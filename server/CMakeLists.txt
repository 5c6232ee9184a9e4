# server: the gRPC service (mps_server_lib, testable without a network) and mps-server.
add_library(mps_server_lib STATIC
  src/registry.cpp
  src/registry_residency.cpp
  src/memory_budget.cpp
  src/server_limits.cpp
  src/stream_admission.cpp
  src/tenant_quota.cpp
  src/hierarchy_names.cpp
  src/payload_cache.cpp
  src/tile_outputs.cpp
  src/shared_tile_jobs.cpp
  src/logic.cpp
  src/attribute_edit.cpp
  # StreamLevels (issue 24): the plan, the pipeline, and one payload source per way a level travels.
  src/stream_plan.cpp
  src/stream_attributes.cpp
  src/stream.cpp
  src/stream_sender.cpp
  src/stream_preparer.cpp
  src/stream_payloads.cpp
  src/stream_level_encoding.cpp
  src/stream_points.cpp
  src/stream_deltas.cpp
  src/stream_details.cpp
  src/stream_grouped.cpp
  # Region streams (issue 25): the region, its margins, its payload source.
  src/stream_region.cpp
  src/stream_region_source.cpp
  src/stream_region_details.cpp
  src/service.cpp
  src/points_change.cpp
  src/points_change_service.cpp
  src/upload_receiver.cpp
  src/upload_stream.cpp
  src/ply_stream.cpp
  src/ply_stream_layout.cpp
  src/upload_stream_checks.cpp
  src/analysis_job.cpp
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
if(MPS_THREAD_SAFETY)
  # The MPS_GUARDED_BY / MPS_REQUIRES annotations (src/thread_annotations.h), checked: an access
  # without its mutex fails the build. Any other warning there fails it too.
  target_compile_options(mps_server_lib PRIVATE -Wthread-safety -Werror)
endif()
target_link_libraries(mps_server_lib PUBLIC mps_wire mps_proto mps_core gRPC::grpc++
                                            SQLite::SQLite3 OpenSSL::Crypto
                                     PRIVATE PostgreSQL::PostgreSQL)

# The executable's own units: its flags (CLI11), the server assembled from them, the signals.
add_executable(mps-server src/main.cpp src/server_options.cpp src/server.cpp
                          src/shutdown_signals.cpp)
target_link_libraries(mps-server PRIVATE mps_server_lib mps_huge_pages gRPC::grpc++_reflection CLI11::CLI11
                                         Threads::Threads)
install(TARGETS mps-server RUNTIME DESTINATION bin)
