#pragma once
// Invariant checks, for what the code itself guarantees (an index in range, an ascending list, a
// finite value) at the places where a violation would otherwise travel on silently and surface
// far away, or be stored.
//
//   MPS_ASSERT(condition, message)  checked in Debug and sanitizer builds (CMake defines
//                                   MPS_CHECK_INVARIANTS there), compiled out of Release: for
//                                   checks inside per-point loops.
//   MPS_CHECK(condition, message)   always checked: where a bad state would be stored and outlive
//                                   the process; its cost is small beside the work around it.
//
// A failure throws mps::InvariantViolation ("file:line: condition: message"), so a server answers
// INTERNAL for that call, stores nothing, and keeps serving; a test sees the exception. `message`
// is evaluated only on failure.

#include <string>

#include "mps/error.h"

namespace mps::detail {
[[noreturn]] void invariant_violated(const char* file, int line, const char* condition,
                                     const std::string& message);
}  // namespace mps::detail

#define MPS_CHECK(condition, message)                                                  \
  do {                                                                                 \
    if (!(condition)) [[unlikely]] {                                                   \
      ::mps::detail::invariant_violated(__FILE__, __LINE__, #condition, (message));    \
    }                                                                                  \
  } while (false)

#ifdef MPS_CHECK_INVARIANTS
#define MPS_ASSERT(condition, message) MPS_CHECK(condition, message)
#else
#define MPS_ASSERT(condition, message) \
  do {                                 \
    if (false) {                       \
      (void)(condition);               \
    }                                  \
  } while (false)
#endif
