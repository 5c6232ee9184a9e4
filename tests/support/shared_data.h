#pragma once
// Scan tests: the files of ../shared/data, skipped when absent unless CI requires them.

#include <gtest/gtest.h>

#include <string>

#include "shapes.h"

/// Declares `const std::string path_var`, the path of ../shared/data/`name`. When the file is
/// absent the test is skipped, or fails if test::shared_data_required() (MPS_REQUIRE_SHARED_DATA
/// set and the folder present). For use in a function returning void, like GTEST_SKIP.
#define MPS_SHARED_DATA_FILE_OR_SKIP(path_var, name)                                            \
  const std::string path_var = ::mps::test::shared_data_file(name);                             \
  if (path_var.empty()) {                                                                       \
    if (::mps::test::shared_data_required()) {                                                  \
      FAIL() << (name) << " is absent from " << MPS_SHARED_DATA_DIR                              \
             << ", and MPS_REQUIRE_SHARED_DATA makes that a failure";                           \
    }                                                                                           \
    GTEST_SKIP() << (name) << " not present in " << MPS_SHARED_DATA_DIR;                         \
  }
