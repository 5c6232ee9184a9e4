# Fuzzing of every decoder of outside bytes. With clang and MPS_BUILD_FUZZERS=ON, `mps-fuzz` is a
# libFuzzer binary:  build-fuzz/fuzz/mps-fuzz fuzz/corpus -max_total_time=60
# Always: `mps-fuzz-replay` runs the committed corpus through the same entry point (a ctest).
add_executable(mps-fuzz-replay fuzz_inputs.cpp replay_main.cpp)
target_link_libraries(mps-fuzz-replay PRIVATE mps_core mps_wire)
if(MPS_BUILD_TESTS)
  add_test(NAME fuzz_corpus_replay
           COMMAND mps-fuzz-replay ${CMAKE_CURRENT_SOURCE_DIR}/corpus)
  set_tests_properties(fuzz_corpus_replay PROPERTIES LABELS fuzz TIMEOUT 300)
endif()

if(MPS_BUILD_FUZZERS)
  if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
    message(FATAL_ERROR "MPS_BUILD_FUZZERS needs clang (libFuzzer)")
  endif()
  add_executable(mps-fuzz fuzz_inputs.cpp)
  target_compile_options(mps-fuzz PRIVATE -fsanitize=fuzzer,address,undefined)
  target_link_options(mps-fuzz PRIVATE -fsanitize=fuzzer,address,undefined)
  target_link_libraries(mps-fuzz PRIVATE mps_core mps_wire)
endif()
