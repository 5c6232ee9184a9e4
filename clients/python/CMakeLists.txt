# clients/python: the Python client package mps_client (python3-grpcio and python3-numpy only).
# Its stubs are generated here at build time, never committed: protoc with grpc_python_plugin
# writes them into the build tree's copy of the package, under mps_client/_pb, so that no
# generated top-level package (grpc/health/v1 ...) shadows an installed one. The package to put
# on PYTHONPATH is ${CMAKE_CURRENT_BINARY_DIR}.

find_program(MPS_GRPC_PYTHON_PLUGIN grpc_python_plugin)
# Debian's interpreter first: the one that sees python3-grpcio and python3-numpy.
find_program(MPS_PYTHON3 python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(NOT MPS_PYTHON3)
  find_program(MPS_PYTHON3 python3)
endif()
if(NOT MPS_GRPC_PYTHON_PLUGIN OR NOT MPS_PYTHON3)
  message(STATUS "mps_client (Python): grpc_python_plugin or python3 missing; not built")
  return()
endif()

set(package_out ${CMAKE_CURRENT_BINARY_DIR}/mps_client)
set(stage ${CMAKE_CURRENT_BINARY_DIR}/proto-stage)
set(sources __init__.py client.py reflection.py native.py)
set(generated)
foreach(source ${sources})
  add_custom_command(
    OUTPUT ${package_out}/${source}
    COMMAND ${CMAKE_COMMAND} -E copy ${CMAKE_CURRENT_SOURCE_DIR}/mps_client/${source}
            ${package_out}/${source}
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/mps_client/${source}
    VERBATIM)
  list(APPEND generated ${package_out}/${source})
endforeach()

# name in the package -> source proto
set(protos
  "mps=${PROJECT_SOURCE_DIR}/proto/mps/v1/mps.proto"
  "health=${PROJECT_SOURCE_DIR}/proto/grpc/health/v1/health.proto"
  "reflection=${CMAKE_CURRENT_SOURCE_DIR}/proto/reflection.proto")
foreach(entry ${protos})
  string(REPLACE "=" ";" parts ${entry})
  list(GET parts 0 name)
  list(GET parts 1 source)
  set(staged ${stage}/mps_client/_pb/${name}.proto)
  set(outputs ${package_out}/_pb/${name}_pb2.py ${package_out}/_pb/${name}_pb2_grpc.py)
  add_custom_command(
    OUTPUT ${outputs}
    COMMAND ${CMAKE_COMMAND} -E copy ${source} ${staged}
    COMMAND protobuf::protoc --proto_path=${stage} --proto_path=${Protobuf_INCLUDE_DIRS}
            --python_out=${CMAKE_CURRENT_BINARY_DIR} --grpc_python_out=${CMAKE_CURRENT_BINARY_DIR}
            --plugin=protoc-gen-grpc_python=${MPS_GRPC_PYTHON_PLUGIN} ${staged}
    DEPENDS ${source}
    COMMENT "protoc (Python) ${name}.proto"
    VERBATIM)
  list(APPEND generated ${outputs})
endforeach()
add_custom_command(
  OUTPUT ${package_out}/_pb/__init__.py
  COMMAND ${CMAKE_COMMAND} -E touch ${package_out}/_pb/__init__.py
  VERBATIM)
list(APPEND generated ${package_out}/_pb/__init__.py)
add_custom_target(mps_python ALL DEPENDS ${generated})
# mps_client.native loads the C library (clients/c) that this build makes: the package records
# its path, and building the package builds the library, so that the README's one step suffices.
file(GENERATE OUTPUT ${package_out}/_build_info.py CONTENT
  "\"\"\"Written by clients/python/CMakeLists.txt at build time: where this build put things.\"\"\"\n\nCLIENT_LIBRARY = \"$<TARGET_FILE:mps_client_c>\"\n")
add_dependencies(mps_python mps_client_c)
if(TARGET service_tests)  # the python_* tests below are labelled service
  add_dependencies(service_tests mps_python)
endif()

if(MPS_BUILD_TESTS)
  execute_process(COMMAND ${MPS_PYTHON3} -c "import grpc, numpy, google.protobuf"
                  RESULT_VARIABLE python_modules OUTPUT_QUIET ERROR_QUIET)
  if(NOT python_modules EQUAL 0)
    message(STATUS "mps_client (Python): ${MPS_PYTHON3} lacks grpc or numpy; tests not added "
                   "(apt-get install python3-grpcio python3-numpy)")
    return()
  endif()
  # Under -DMPS_SANITIZE=ON the C library is ASan-built, and python3 is not: the ASan runtime
  # has to come first in the process, so the tests preload it (and leave leak checking to the
  # C/C++ tests, since the interpreter itself never frees some of its memory).
  set(python_sanitizer_env "")
  if(MPS_SANITIZE)
    execute_process(COMMAND ${CMAKE_CXX_COMPILER} -print-file-name=libasan.so
                    OUTPUT_VARIABLE asan_runtime OUTPUT_STRIP_TRAILING_WHITESPACE)
    execute_process(COMMAND ${CMAKE_CXX_COMPILER} -print-file-name=libubsan.so
                    OUTPUT_VARIABLE ubsan_runtime OUTPUT_STRIP_TRAILING_WHITESPACE)
    set(python_sanitizer_env ";LD_PRELOAD=${asan_runtime}:${ubsan_runtime};ASAN_OPTIONS=detect_leaks=0")
  endif()
  # No MPS_CLIENT_LIBRARY: test_native finds the C library from the path the package records,
  # as a user's script does after the README's one build step.
  foreach(test client reflection native details)
    add_test(NAME python_${test}
             COMMAND ${MPS_PYTHON3} -m unittest -v test_${test}
             WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR}/tests)
    set_tests_properties(python_${test} PROPERTIES
      LABELS service
      TIMEOUT 180
      ENVIRONMENT "PYTHONPATH=${CMAKE_CURRENT_BINARY_DIR};MPS_SERVER_BIN=$<TARGET_FILE:mps-server>;PYTHONDONTWRITEBYTECODE=1${python_sanitizer_env}")
  endforeach()

  # The README's Python, C API and browser examples, read from README.md and run as written
  # against a real mps-server (tests/readme_examples.py says what it substitutes). They run the
  # README's `cmake --build build` lines on this build tree, hence the lock; the browser one
  # shares clients/web/node_modules with the web tests. Not under MPS_SANITIZE: they check the
  # README's words, for the plain build that users follow (and python3 would need the ASan
  # runtime preloaded into every command of the README).
  if(NOT MPS_SANITIZE)
    foreach(example python c browser)
      add_test(NAME readme_${example}
               COMMAND ${MPS_PYTHON3} ${PROJECT_SOURCE_DIR}/tests/readme_examples.py
                       --source ${PROJECT_SOURCE_DIR} --build ${PROJECT_BINARY_DIR}
                       --server-bin $<TARGET_FILE:mps-server> --keep ${CMAKE_CURRENT_BINARY_DIR}
                       ${example})
      set_tests_properties(readme_${example} PROPERTIES
        TIMEOUT 600 SKIP_RETURN_CODE 77 RESOURCE_LOCK mps_build_tree
        ENVIRONMENT "PYTHONDONTWRITEBYTECODE=1")
    endforeach()
    set_tests_properties(readme_python readme_c PROPERTIES LABELS service)
    set_tests_properties(readme_browser PROPERTIES LABELS web
                         RESOURCE_LOCK "mps_build_tree;mps_web_node_modules")
    if(TARGET service_tests)
      add_dependencies(service_tests mps-levels-c)
    endif()
  endif()
endif()
