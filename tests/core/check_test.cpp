// MPS_CHECK and MPS_ASSERT (mps/check.h): a broken invariant throws InvariantViolation naming the
// file, the line and the condition; MPS_ASSERT is checked exactly where MPS_CHECK_INVARIANTS is
// defined (Debug and sanitizer builds).
#include <gtest/gtest.h>

#include <string>

#include "mps/check.h"
#include "mps/error.h"

namespace mps {
namespace {

TEST(Check, AFailedCheckNamesFileLineAndCondition) {
  int evaluated = 0;
  const auto message = [&] {
    ++evaluated;
    return std::string("two is not three");
  };
  EXPECT_NO_THROW(MPS_CHECK(2 + 2 == 4, message()));
  EXPECT_EQ(evaluated, 0) << "the message is built only on failure";
  try {
    MPS_CHECK(2 == 3, message());
    FAIL() << "MPS_CHECK(2 == 3) did not throw";
  } catch (const InvariantViolation& e) {
    const std::string what = e.what();
    EXPECT_NE(what.find("check_test.cpp:"), std::string::npos) << what;
    EXPECT_NE(what.find("2 == 3"), std::string::npos) << what;
    EXPECT_NE(what.find("two is not three"), std::string::npos) << what;
  }
  EXPECT_EQ(evaluated, 1);
}

TEST(Check, AssertIsCheckedExactlyWhereInvariantsAre) {
  int evaluated = 0;
  const auto broken = [&] {
    ++evaluated;
    return false;
  };
#ifdef MPS_CHECK_INVARIANTS
  EXPECT_THROW(MPS_ASSERT(broken(), "checked in this build"), InvariantViolation);
  EXPECT_EQ(evaluated, 1);
#else
  EXPECT_NO_THROW(MPS_ASSERT(broken(), "compiled out of this build"));
  EXPECT_EQ(evaluated, 0) << "a Release MPS_ASSERT must not evaluate its condition";
#endif
}

}  // namespace
}  // namespace mps
