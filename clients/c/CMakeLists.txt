# clients/c: libmps_client.so, the C API of mps_client.h (details mode for clients without
# mps_core: the library links it and hands out arrays). The static libraries it links are built
# position-independent for it.
set_target_properties(mps_core mps_proto mps_wire PROPERTIES POSITION_INDEPENDENT_CODE ON)
add_library(mps_client_c SHARED src/mps_client.cpp)
set(mps_client_version 2.0.0)  # its major is MPS_CLIENT_API_VERSION and the soname's
set_target_properties(mps_client_c PROPERTIES
  OUTPUT_NAME mps_client
  VERSION ${mps_client_version}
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

# Runs where it was built and where it is installed, with no LD_LIBRARY_PATH: it looks in ../lib
# relative to itself (installed: bin/ and lib/ under one prefix, so cmake --install --prefix DIR
# works anywhere), then in its own folder (the build tree, where the library lies beside it; the
# capi tests below run it there without LD_LIBRARY_PATH). One rpath for both, so that CMake does
# not rewrite it at install: the build rpath it pads for that rewrite ends in an empty entry,
# which the loader reads as the current directory.
include(GNUInstallDirs)
file(RELATIVE_PATH bin_to_lib ${CMAKE_INSTALL_FULL_BINDIR} ${CMAKE_INSTALL_FULL_LIBDIR})
set_target_properties(mps-levels-c PROPERTIES
  INSTALL_RPATH "$ORIGIN/${bin_to_lib}:$ORIGIN"
  BUILD_WITH_INSTALL_RPATH ON)
set_target_properties(mps_client_c PROPERTIES PUBLIC_HEADER include/mps_client.h)

# cmake --install build [--prefix DIR] --component mps_client: the library (with its soname
# link and the development link), the header, the example (its binary and its source) and
# mps_client.pc for pkg-config.
install(TARGETS mps_client_c
        LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT mps_client
        PUBLIC_HEADER DESTINATION ${CMAKE_INSTALL_INCLUDEDIR} COMPONENT mps_client)
install(TARGETS mps-levels-c RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR} COMPONENT mps_client)
install(FILES examples/levels.c
        DESTINATION ${CMAKE_INSTALL_DOCDIR}/examples COMPONENT mps_client)
# The prefix is the install's (${pcfiledir}/../..), not the configure-time one, so that
# cmake --install --prefix DIR gives a .pc that points into DIR.
file(RELATIVE_PATH pc_to_prefix ${CMAKE_INSTALL_FULL_LIBDIR}/pkgconfig ${CMAKE_INSTALL_PREFIX})
string(REGEX REPLACE "/$" "" pc_to_prefix "${pc_to_prefix}")
configure_file(mps_client.pc.in ${CMAKE_CURRENT_BINARY_DIR}/mps_client.pc @ONLY)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/mps_client.pc
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig COMPONENT mps_client)

if(MPS_BUILD_TESTS)
  # The example against a port nobody serves: the C API reports UNAVAILABLE with a message.
  if(TARGET service_tests)  # the test below is labelled service, so it is built with them
    add_dependencies(service_tests mps-levels-c)
  endif()
  add_test(NAME capi_example_unreachable COMMAND mps-levels-c 127.0.0.1:1 h1 details)
  set_tests_properties(capi_example_unreachable PROPERTIES
    LABELS service TIMEOUT 60 PASS_REGULAR_EXPRESSION "UNAVAILABLE")
endif()
