#pragma once
// Errors raised at the API edge of mps_core. Per-point numerical outcomes are never exceptions:
// they are values counted in statistics (see stats.h).

#include <stdexcept>
#include <string>

namespace mps {

/// Input that cannot be processed: a malformed file, NaN/Inf coordinates, too few points,
/// inconsistent array sizes, an out-of-range level or index. The message is meant for users.
class InvalidInput : public std::runtime_error {
 public:
  explicit InvalidInput(const std::string& what) : std::runtime_error(what) {}
};

/// A broken invariant of the code itself (MPS_ASSERT, MPS_CHECK in mps/check.h): a bug, never
/// the user's input. The message names the file, the line and the condition.
class InvariantViolation : public std::logic_error {
 public:
  explicit InvariantViolation(const std::string& what) : std::logic_error(what) {}
};

/// A file that could not be opened or written.
class IoError : public std::runtime_error {
 public:
  explicit IoError(const std::string& what) : std::runtime_error(what) {}
};

}  // namespace mps

namespace mps {

/// Thrown out of a long computation when its progress callback asked it to stop.
class Cancelled : public std::runtime_error {
 public:
  Cancelled() : std::runtime_error("cancelled") {}
};

}  // namespace mps
