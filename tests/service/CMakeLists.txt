# Service tests (issue 3): the wire codec and the service logic without a network, and end-to-end
# tests that drive the `mps` client binary against a real `mps-server` process on loopback.

add_custom_target(service_tests)  # every test labelled service (see core_tests)

function(mps_service_test name)
  add_executable(${name} ${name}.cpp)
  target_link_libraries(${name} PRIVATE ${ARGN} mps_test_support GTest::gtest_main)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES LABELS service TIMEOUT 120)
  add_dependencies(service_tests ${name})
endfunction()

mps_service_test(wire_codec_test mps_wire)
mps_service_test(service_logic_test mps_server_lib mps_wire)

find_program(MPS_DRACO_ENCODER draco_encoder)
find_program(MPS_DRACO_DECODER draco_decoder)
mps_service_test(e2e_test mps_wire)
add_dependencies(e2e_test mps mps-server)
add_dependencies(service_tests mps mps-server)
target_compile_definitions(e2e_test PRIVATE
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>"
  MPS_DRACO_ENCODER="${MPS_DRACO_ENCODER}"
  MPS_DRACO_DECODER="${MPS_DRACO_DECODER}")

# The client's splat renderer (no network).
mps_service_test(render_test mps_render)

# Issue 17: hostile edits, configuration, resource holders and the memory budget.
mps_service_test(hardening_test mps_server_lib mps_wire)
add_dependencies(hardening_test mps mps-server)
target_compile_definitions(hardening_test PRIVATE
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>")

# Issue 17 §3: the SQLite store under kill -9 at random moments, corrupt and truncated files.
mps_service_test(durability_test mps_server_lib mps_wire)
add_dependencies(durability_test mps-server)
target_compile_definitions(durability_test PRIVATE
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>")

# Issue 17 §3: clients killed mid-upload, mid-analysis and mid-stream release what they held.
add_executable(vanishing_client vanishing_client.cpp)
target_link_libraries(vanishing_client PRIVATE mps_proto)
mps_service_test(vanished_client_test mps_server_lib mps_wire)
add_dependencies(vanished_client_test vanishing_client)
add_dependencies(service_tests vanishing_client)
target_compile_definitions(vanished_client_test PRIVATE
  MPS_VANISHING_CLIENT_BIN="$<TARGET_FILE:vanishing_client>"
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>")

# Issue 17 §3: mps-load for 3 s with 4 clients; only RESOURCE_EXHAUSTED, RSS within the budget.
mps_service_test(load_smoke_test)
add_dependencies(load_smoke_test mps-load mps-server)
add_dependencies(service_tests mps-load)
target_compile_definitions(load_smoke_test PRIVATE
  MPS_LOAD_BIN="$<TARGET_FILE:mps-load>"
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>")
