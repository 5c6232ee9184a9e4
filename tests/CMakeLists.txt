include(GoogleTest)

# Shared test helpers: generated analytic shapes (spheres, tori, height fields, facing sheets).
add_library(mps_test_support STATIC support/shapes.cpp)
target_include_directories(mps_test_support PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/support)
target_link_libraries(mps_test_support PUBLIC mps_core)
# Where the real scans live; tests that use them skip when the folder is absent.
target_compile_definitions(mps_test_support PUBLIC
  MPS_SHARED_DATA_DIR="${CMAKE_SOURCE_DIR}/../shared/data")

# `core_tests` builds every test labelled core (and `service_tests`, in service/, those labelled
# service): scripts/test.sh builds a label's executables, not the whole tree, in its sanitizer build.
add_custom_target(core_tests)

function(mps_core_test name)
  add_executable(${name} core/${name}.cpp)
  target_link_libraries(${name} PRIVATE mps_test_support mps_core GTest::gtest_main)
  # core/src: the internal headers some tests read (knn_internal.h's counters).
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/core/src)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES LABELS core)
  add_dependencies(core_tests ${name})
endfunction()

mps_core_test(point_set_io_test)
mps_core_test(attributes_test)
mps_core_test(attribute_levels_test)
mps_core_test(attribute_edit_test)
mps_core_test(knn_test)
mps_core_test(mls_test)
mps_core_test(normals_test)
mps_core_test(clustering_test)
mps_core_test(levels_test)
mps_core_test(details_test)
mps_core_test(synthesis_test)
mps_core_test(reconstruction_test)
mps_core_test(editing_test)
mps_core_test(incremental_test)
mps_core_test(lazy_normals_test)
mps_core_test(edit_dependants_test)
mps_core_test(check_test)
mps_core_test(tiling_test)
# Its own main: run with --probe, the binary is the process that use_malloc_huge_pages re-executes.
add_executable(huge_pages_test core/huge_pages_test.cpp)
target_link_libraries(huge_pages_test PRIVATE mps_huge_pages GTest::gtest)
gtest_discover_tests(huge_pages_test DISCOVERY_TIMEOUT 60 PROPERTIES LABELS core)
add_dependencies(core_tests huge_pages_test)

if(MPS_BUILD_SERVICE)
  add_subdirectory(service)
endif()

# The include graph's rule (docs/ARCHITECTURE.md): server/src and proto/src include nothing from
# client/, tests/, tools/ or bench/, core includes neither server nor proto.
add_test(NAME include_graph COMMAND python3 ${CMAKE_CURRENT_SOURCE_DIR}/tools/include_graph.py
                                    ${PROJECT_SOURCE_DIR})
set_tests_properties(include_graph PROPERTIES LABELS core)
