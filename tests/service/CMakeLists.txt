# Service tests (issue 3): the wire codec and the service logic without a network, and end-to-end
# tests that drive the `mps` client binary against a real `mps-server` process on loopback.

add_custom_target(service_tests)  # every test labelled service (see core_tests)
# calls.h: the calls the fault tests make, as mps-load does (tools/mps-load).
include_directories(${PROJECT_SOURCE_DIR}/tools/mps-load)

function(mps_service_test name)
  add_executable(${name} ${name}.cpp)
  target_link_libraries(${name} PRIVATE ${ARGN} mps_test_support GTest::gtest_main)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES LABELS service TIMEOUT 120)
  add_dependencies(service_tests ${name})
endfunction()

mps_service_test(wire_codec_test mps_wire)
mps_service_test(service_logic_test mps_server_lib mps_wire)
# Issue 16: followers that accept deltas, under concurrent edits (an in-process server).
mps_service_test(delta_stream_test mps_server_lib mps_wire)
# Issue 23: the upload rule, the bounds on slow uploads, what an upload holds of the budget.
mps_service_test(upload_test mps_server_lib mps_wire PostgreSQL::PostgreSQL)
# Issue 29: attribute and ascii PLY uploads stored as they arrive, against the whole reading
# (in-process servers), and a server process's peak RSS over them.
mps_service_test(streamed_upload_test mps_server_lib mps_wire)
add_dependencies(streamed_upload_test mps-server)
target_compile_definitions(streamed_upload_test PRIVATE
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>")
# Issue 26: attributes through the upload, GetInfo and the store's records.
mps_service_test(attribute_store_test mps_server_lib mps_wire)
# Issue 26: attribute edits (versions, followers, revert, a restart on SQLite, refusals).
mps_service_test(attribute_edit_service_test mps_server_lib mps_wire)
# Issue 27: AddPoints and ErasePoints (in-process server, no store and SQLite).
mps_service_test(points_change_test mps_server_lib mps_wire)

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

# Issue 17 §1: version history, revert, and eviction to the store.
mps_service_test(versions_test mps_server_lib mps_wire)
add_dependencies(versions_test mps mps-server)
target_compile_definitions(versions_test PRIVATE
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>")

# Issue 17 §2: TLS (certificates made with openssl at setup), tokens, roles and tenants. Labelled
# service like the others; the prefix picks them alone: ctest -R '^security\.'.
add_executable(security_test security_test.cpp)
target_link_libraries(security_test PRIVATE mps_server_lib mps_wire mps_test_support
                                            GTest::gtest_main)
gtest_discover_tests(security_test TEST_PREFIX "security." DISCOVERY_TIMEOUT 60
                     PROPERTIES LABELS service TIMEOUT 120)
add_dependencies(service_tests security_test)
add_dependencies(security_test mps mps-server)
target_compile_definitions(security_test PRIVATE
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>")

# Issue 16 §1: a progressive points stream against one download of the finest level.
# Not mps_service_test: a grouped details stream of happy/8 encodes in closed loop (the server
# replays the client's synthesis of every level, several times), 30-60 s a stream on the loaded
# 2-core VM.
add_executable(byte_budget_test byte_budget_test.cpp)
target_link_libraries(byte_budget_test PRIVATE mps_server_lib mps_wire mps_test_support
                      GTest::gtest_main)
gtest_discover_tests(byte_budget_test DISCOVERY_TIMEOUT 60 PROPERTIES LABELS service TIMEOUT 480)
add_dependencies(service_tests byte_budget_test)

# Issue 18: replicas on a shared PostgreSQL store behind nginx, on loopback (scripts/cluster.sh).
# One cluster serves the whole suite (initdb alone takes seconds), so the binary is one ctest,
# labelled cluster; it reports skipped without postgresql or nginx, unless MPS_REQUIRE_CLUSTER=1.
find_program(MPS_CLUSTER_PYTHON3 python3 PATHS /usr/bin NO_DEFAULT_PATH)
add_executable(cluster_test cluster_test.cpp)
target_link_libraries(cluster_test PRIVATE mps_server_lib mps_wire mps_test_support GTest::gtest
                                           PostgreSQL::PostgreSQL)
add_dependencies(cluster_test mps mps-server)
target_compile_definitions(cluster_test PRIVATE
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>"
  MPS_CLUSTER_SCRIPT="${CMAKE_SOURCE_DIR}/scripts/cluster.sh"
  # The Python client's routing header is checked through nginx when its package is built
  # (target mps_python, clients/python).
  MPS_PYTHON3="${MPS_CLUSTER_PYTHON3}"
  MPS_PYTHON_PACKAGE="${CMAKE_BINARY_DIR}/clients/python")
add_test(NAME cluster_test COMMAND cluster_test)
set_tests_properties(cluster_test PROPERTIES LABELS cluster TIMEOUT 600
                     SKIP_REGULAR_EXPRESSION "\\[  SKIPPED \\] [0-9]+ test")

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

# Issue 23: limits that did not hold (quantization bits, band factors, stream reservations and
# chunks under --max-message-mb, the listen port, echoed inputs, messages, names).
mps_service_test(limits_test mps_server_lib mps_wire mps_client_lib)
add_dependencies(limits_test mps mps-server)
target_compile_definitions(limits_test PRIVATE
  MPS_SERVER_BIN="$<TARGET_FILE:mps-server>"
  MPS_CLIENT_BIN="$<TARGET_FILE:mps>")

# Issue 24: golden digests of every stream mode through the logic layer (the stream's
# refactoring keeps every byte).
mps_service_test(stream_golden_test mps_server_lib mps_wire)

# Issue 25: region streams (StreamLevelsRequest.region), in process and with followers.
mps_service_test(region_stream_test mps_server_lib mps_wire)

# Issue 25: details mode over a region (the region's closure, StreamRegion in mps.proto).
mps_service_test(region_details_test mps_server_lib mps_wire)

# Issue 25: region followers that accept deltas (the region's part of each level).
mps_service_test(region_delta_test mps_server_lib mps_wire)
