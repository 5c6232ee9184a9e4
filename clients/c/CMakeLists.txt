# clients/c: libmps_client.so, the C API of mps_client.h (details mode for clients without
# mps_core: the library links it and hands out arrays). The static libraries it links are built
# position-independent for it.
set_target_properties(mps_core mps_proto mps_wire PROPERTIES POSITION_INDEPENDENT_CODE ON)
add_library(mps_client_c SHARED src/mps_client.cpp)
set_target_properties(mps_client_c PROPERTIES
  OUTPUT_NAME mps_client
  VERSION 2.0.0
  SOVERSION 2
  C_VISIBILITY_PRESET hidden
  CXX_VISIBILITY_PRESET hidden
  VISIBILITY_INLINES_HIDDEN ON)
target_include_directories(mps_client_c PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_compile_definitions(mps_client_c PRIVATE MPS_CLIENT_BUILDING)
target_link_libraries(mps_client_c PRIVATE mps_wire)
# Only the mps_* functions are exported (the rest is hidden above, and the static libraries'
# symbols stay internal).
target_link_options(mps_client_c PRIVATE "-Wl,--exclude-libs,ALL")

# A C99 example (and the proof that the header is plain C).
enable_language(C)
add_executable(mps-levels-c examples/levels.c)
set_target_properties(mps-levels-c PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(mps-levels-c PRIVATE -Wall -Wextra -pedantic)
target_link_libraries(mps-levels-c PRIVATE mps_client_c)

if(MPS_BUILD_TESTS)
  # The example against a port nobody serves: the C API reports UNAVAILABLE with a message.
  if(TARGET service_tests)  # the test below is labelled service, so it is built with them
    add_dependencies(service_tests mps-levels-c)
  endif()
  add_test(NAME capi_example_unreachable COMMAND mps-levels-c 127.0.0.1:1 h1 details)
  set_tests_properties(capi_example_unreachable PROPERTIES
    LABELS service TIMEOUT 60 PASS_REGULAR_EXPRESSION "UNAVAILABLE")
endif()
