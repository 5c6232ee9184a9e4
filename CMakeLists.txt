cmake_minimum_required(VERSION 3.25)
project(mps VERSION 0.1.0 LANGUAGES CXX)

# Multiresolution point-set surfaces (Duranleau, Beaudoin, Poulin, GI 2008), served over gRPC.
# One library target per folder: core (algorithms), proto (contract + wire codec), server, client,
# clients/python (the Python package, its stubs generated at build time), clients/web (the browser
# viewer and its Node bridge, tested by ctest -L web).

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(MPS_BUILD_SERVICE "Build proto, server and client (needs gRPC and Draco)" ON)
option(MPS_BUILD_TESTS "Build the GoogleTest suites" ON)
option(MPS_BUILD_BENCH "Build the benchmark program" ON)
option(MPS_SANITIZE "Build with AddressSanitizer and UBSan" OFF)
option(MPS_BUILD_FUZZERS "Build the libFuzzer target mps-fuzz (clang only)" OFF)
option(MPS_THREAD_SAFETY
       "Check the server's lock annotations (clang -Wthread-safety -Werror on mps_server_lib)" OFF)
if(MPS_THREAD_SAFETY AND NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "MPS_THREAD_SAFETY needs clang (-DCMAKE_CXX_COMPILER=clang++)")
endif()

find_program(CCACHE_PROGRAM ccache)
if(CCACHE_PROGRAM)
  set(CMAKE_CXX_COMPILER_LAUNCHER "${CCACHE_PROGRAM}")
endif()

add_compile_options(-Wall -Wextra -Wpedantic)
# MPS_ASSERT (core/include/mps/check.h) is checked in Debug and sanitizer builds.
add_compile_definitions($<$<CONFIG:Debug>:MPS_CHECK_INVARIANTS>)
if(MPS_SANITIZE)
  add_compile_definitions(MPS_CHECK_INVARIANTS)
  # No recovery: a UBSan finding ends the process, so a test that hits one fails.
  add_compile_options(-fsanitize=address,undefined -fno-sanitize-recover=undefined
                      -fno-omit-frame-pointer)
  add_link_options(-fsanitize=address,undefined -fno-sanitize-recover=undefined)
endif()

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(nanoflann REQUIRED)
find_package(draco REQUIRED)
find_package(OpenMP REQUIRED)
find_package(Threads REQUIRED)

add_subdirectory(core)

if(MPS_BUILD_SERVICE)
  find_package(Protobuf REQUIRED)
  find_package(gRPC REQUIRED)
  find_package(CLI11 REQUIRED)
  find_package(SQLite3 REQUIRED)
  find_package(PostgreSQL REQUIRED)  # libpq (libpq-dev), for --store postgresql://
  # The server's token digests (SHA-256) and its check of the TLS files; gRPC links it anyway.
  find_package(OpenSSL REQUIRED)
  add_subdirectory(proto)
  add_subdirectory(server)
  add_subdirectory(client)
  add_subdirectory(tools)
endif()

if(MPS_BUILD_TESTS)
  find_package(GTest REQUIRED)
  enable_testing()
  add_subdirectory(tests)
endif()

if(MPS_BUILD_SERVICE)
  add_subdirectory(fuzz)
  add_subdirectory(clients/c)
  add_subdirectory(clients/python)  # after enable_testing(): it adds tests
  add_subdirectory(clients/web)
endif()

# bench/ holds mps_sysinfo (the machine a figure was taken on), which mps-load links too.
if(MPS_BUILD_BENCH OR MPS_BUILD_SERVICE)
  add_subdirectory(bench)
endif()
