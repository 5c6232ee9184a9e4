# Fuzzing of every decoder of outside bytes. With clang and MPS_BUILD_FUZZERS=ON, `mps-fuzz` is a
# libFuzzer binary:  build-fuzz/fuzz/mps-fuzz fuzz/corpus -max_total_time=60
# and `mps-fuzz-stages` one for each stage of the detail decoder on its own (the first byte picks
# the stage):  build-fuzz/fuzz/mps-fuzz-stages fuzz/corpus_stages -max_total_time=60
# and `mps-fuzz-attributes` one for the attribute residual block (MPA1, issue 26):
#   build-fuzz/fuzz/mps-fuzz-attributes fuzz/corpus_attributes -max_total_time=60
# Always: `mps-fuzz-replay` and `mps-fuzz-stages-replay` run the committed corpora through the same
# entry points (ctests), the stages' with a bounded count of mutants of each seed.
add_executable(mps-fuzz-replay fuzz_inputs.cpp replay_main.cpp)
target_link_libraries(mps-fuzz-replay PRIVATE mps_core mps_wire)
# proto/src: detail_stages.h, the decoder's stages (internal to mps_wire).
add_executable(mps-fuzz-stages-replay fuzz_detail_stages.cpp replay_main.cpp)
target_include_directories(mps-fuzz-stages-replay PRIVATE ${PROJECT_SOURCE_DIR}/proto/src)
target_link_libraries(mps-fuzz-stages-replay PRIVATE mps_core mps_wire draco::draco)
# Writes fuzz/corpus_stages (deterministic):  mps-fuzz-stage-seeds fuzz/corpus_stages
add_executable(mps-fuzz-stage-seeds make_stage_seeds.cpp)
target_include_directories(mps-fuzz-stage-seeds PRIVATE ${PROJECT_SOURCE_DIR}/proto/src)
target_link_libraries(mps-fuzz-stage-seeds PRIVATE mps_core mps_wire draco::draco)
# Issue 26: the attribute residual block (MPA1) and the synthesis over what it decodes.
add_executable(mps-fuzz-attributes-replay fuzz_attribute_residuals.cpp replay_main.cpp)
target_link_libraries(mps-fuzz-attributes-replay PRIVATE mps_core mps_wire)
# Writes fuzz/corpus_attributes (deterministic):  mps-fuzz-attribute-seeds fuzz/corpus_attributes
add_executable(mps-fuzz-attribute-seeds make_attribute_seeds.cpp)
target_link_libraries(mps-fuzz-attribute-seeds PRIVATE mps_core mps_wire)
if(MPS_BUILD_TESTS)
  add_test(NAME fuzz_attributes_replay
           COMMAND mps-fuzz-attributes-replay --mutations 5000
                   ${CMAKE_CURRENT_SOURCE_DIR}/corpus_attributes)
  set_tests_properties(fuzz_attributes_replay PROPERTIES LABELS fuzz TIMEOUT 300)
  add_test(NAME fuzz_corpus_replay
           COMMAND mps-fuzz-replay ${CMAKE_CURRENT_SOURCE_DIR}/corpus)
  set_tests_properties(fuzz_corpus_replay PROPERTIES LABELS fuzz TIMEOUT 300)
  add_test(NAME fuzz_stages_replay
           COMMAND mps-fuzz-stages-replay --mutations 500 ${CMAKE_CURRENT_SOURCE_DIR}/corpus_stages)
  set_tests_properties(fuzz_stages_replay PROPERTIES LABELS fuzz TIMEOUT 300)
endif()

if(MPS_BUILD_FUZZERS)
  if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
    message(FATAL_ERROR "MPS_BUILD_FUZZERS needs clang (libFuzzer)")
  endif()
  add_executable(mps-fuzz fuzz_inputs.cpp)
  add_executable(mps-fuzz-stages fuzz_detail_stages.cpp)
  add_executable(mps-fuzz-attributes fuzz_attribute_residuals.cpp)
  target_include_directories(mps-fuzz-stages PRIVATE ${PROJECT_SOURCE_DIR}/proto/src)
  foreach(_fuzzer mps-fuzz mps-fuzz-stages mps-fuzz-attributes)
    target_compile_options(${_fuzzer} PRIVATE -fsanitize=fuzzer,address,undefined)
    target_link_options(${_fuzzer} PRIVATE -fsanitize=fuzzer,address,undefined)
    target_link_libraries(${_fuzzer} PRIVATE mps_core mps_wire draco::draco)
  endforeach()
endif()
