# mps-bench: reproduces the paper's Tables 1 and 2 beside our implementation of the multiscale
# representation it compares against (Pauly, Kobbelt, Gross 2006), plus scaling, threads and a
# per-stage breakdown. See bench/RESULTS.md.

# What names the machine, the build and the commit of a figure (sysinfo.h): mps-bench,
# mps-service-bench and mps-load (tools/) share it, so bench/ is added whenever the service is.
add_library(mps_sysinfo STATIC sysinfo.cpp)
target_include_directories(mps_sysinfo PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(mps_sysinfo PRIVATE Threads::Threads)

# The results file names the compiler and the flags it was built with, and the commit configured
# (the program prefers `git rev-parse HEAD` at run time, which cannot go stale).
string(TOUPPER "${CMAKE_BUILD_TYPE}" _mps_bench_build_type)
set(_mps_bench_flags "${CMAKE_CXX_FLAGS} ${CMAKE_CXX_FLAGS_${_mps_bench_build_type}}")
string(STRIP "${_mps_bench_flags}" _mps_bench_flags)
execute_process(COMMAND git rev-parse HEAD
                WORKING_DIRECTORY ${CMAKE_SOURCE_DIR}
                OUTPUT_VARIABLE _mps_bench_commit OUTPUT_STRIP_TRAILING_WHITESPACE
                ERROR_QUIET)
target_compile_definitions(mps_sysinfo PRIVATE
  MPS_BENCH_COMPILER="${CMAKE_CXX_COMPILER_ID} ${CMAKE_CXX_COMPILER_VERSION}"
  MPS_BENCH_CXX_FLAGS="${_mps_bench_flags}"
  MPS_BENCH_BUILD_TYPE="${CMAKE_BUILD_TYPE}"
  MPS_BENCH_CONFIGURED_COMMIT="${_mps_bench_commit}"
  MPS_BENCH_SOURCE_DIR="${CMAKE_SOURCE_DIR}")

if(NOT MPS_BUILD_BENCH)
  return()
endif()

add_executable(mps-bench
  main.cpp
  multiscale.cpp
  pcl_peer.cpp
  report.cpp
)
# The PCL peer (issue 15): one pcl::MovingLeastSquares pass beside our analysis and synthesis,
# where libpcl-dev is installed. Optional: without it pcl_peer.cpp reports that it is absent, and
# nothing else (build, tests) needs PCL. PCL's own package (find_package(PCL COMPONENTS common
# search kdtree surface)) is not used: on Debian 12 it loads VTK's, whose VTK::mpi names an
# MPI::MPI_C target that nothing defines, an error at generate time that would break every build
# on a machine with libpcl-dev. The peer needs the headers and four libraries (the MLS and kd-tree
# templates it uses are instantiated in them).
find_path(MPS_PCL_INCLUDE_DIR pcl/surface/mls.h
          PATH_SUFFIXES pcl-1.15 pcl-1.14 pcl-1.13 pcl-1.12 pcl-1.11 pcl-1.10)
set(_mps_pcl_libraries)
foreach(_component surface search kdtree common)
  find_library(MPS_PCL_${_component}_LIBRARY pcl_${_component})
  list(APPEND _mps_pcl_libraries ${MPS_PCL_${_component}_LIBRARY})
endforeach()
if(MPS_PCL_INCLUDE_DIR AND NOT _mps_pcl_libraries MATCHES "NOTFOUND")
  message(STATUS "mps-bench: PCL found (${MPS_PCL_INCLUDE_DIR}), the PCL MLS peer is built")
  set_source_files_properties(pcl_peer.cpp PROPERTIES COMPILE_DEFINITIONS MPS_HAVE_PCL=1)
  # SYSTEM: PCL's headers are not held to our warnings.
  target_include_directories(mps-bench SYSTEM PRIVATE ${MPS_PCL_INCLUDE_DIR})
  target_link_libraries(mps-bench PRIVATE ${_mps_pcl_libraries})
else()
  message(STATUS "mps-bench: no PCL (libpcl-dev), the PCL MLS peer is left out")
endif()
# core/src for parallel.h (ScopedThreads): the baseline runs its loops like the core's.
target_include_directories(mps-bench PRIVATE ${CMAKE_CURRENT_SOURCE_DIR} ${PROJECT_SOURCE_DIR}/core/src)
target_link_libraries(mps-bench PRIVATE mps_core mps_huge_pages mps_sysinfo OpenMP::OpenMP_CXX
                                        Threads::Threads)

target_compile_definitions(mps-bench PRIVATE
  MPS_BENCH_SOURCE_DIR="${CMAKE_SOURCE_DIR}"
  MPS_BENCH_DEFAULT_DATA_DIR="${CMAKE_SOURCE_DIR}/../shared/data")

# Smoke run of the program (not of the timings): one small model, or a generated shape when
# ../shared/data is absent; checks that the JSON parses and carries the expected keys.
if(MPS_BUILD_TESTS)
  add_test(NAME bench_smoke
           COMMAND ${CMAKE_SOURCE_DIR}/scripts/bench-smoke.sh $<TARGET_FILE:mps-bench>)
  set_tests_properties(bench_smoke PROPERTIES LABELS bench TIMEOUT 300)
endif()

# mps-service-bench: streaming figures of the service (time to first level, full stream, bytes
# against Draco, edits to view); a benchmark, not a test. It runs the service in process
# (mps_server_lib), beside igea_stand_in.h, which mps-bench shares.
if(MPS_BUILD_SERVICE)
  add_executable(mps-service-bench service_bench.cpp)
  target_link_libraries(mps-service-bench PRIVATE mps_server_lib mps_sysinfo draco::draco
                                                  CLI11::CLI11 Threads::Threads)
  target_include_directories(mps-service-bench PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_compile_definitions(mps-service-bench PRIVATE
    MPS_SHARED_DATA_DIR="${CMAKE_SOURCE_DIR}/../shared/data")
endif()

# mps-region-bench (issue 25): a region stream of one object of a generated scene against the
# whole stream and the object analysed alone. See bench/RESULTS.md.
if(MPS_BUILD_SERVICE)
  add_executable(mps-region-bench region_bench.cpp)
  target_link_libraries(mps-region-bench PRIVATE mps_server_lib mps_sysinfo Threads::Threads)
endif()

# mps-tiling-bench: tiled analysis at 1M, 4M and 16M points beside untiled (issue 29), each run in
# a child process so that its peak RSS is its own. See bench/RESULTS.md.
add_executable(mps-tiling-bench tiling_bench.cpp sysinfo.cpp)
target_include_directories(mps-tiling-bench PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(mps-tiling-bench PRIVATE mps_core Threads::Threads)
target_compile_definitions(mps-tiling-bench PRIVATE
  MPS_SHARED_DATA_DIR="${CMAKE_SOURCE_DIR}/../shared/data"
  MPS_BENCH_COMPILER="${CMAKE_CXX_COMPILER_ID} ${CMAKE_CXX_COMPILER_VERSION}"
  MPS_BENCH_CXX_FLAGS="${_mps_bench_flags}"
  MPS_BENCH_BUILD_TYPE="${CMAKE_BUILD_TYPE}"
  MPS_BENCH_CONFIGURED_COMMIT="${_mps_bench_commit}"
  MPS_BENCH_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
# mps-attribute-bench (issue 26): bytes per point of colour beside draco_encoder's single shot.
add_executable(mps-attribute-bench attribute_bench.cpp)
target_link_libraries(mps-attribute-bench PRIVATE mps_core)
