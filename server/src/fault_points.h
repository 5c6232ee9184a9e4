// Named points where a test makes a rare case happen on purpose: a pause at a chosen moment, a
// hold until the call is cancelled (or the process is killed), a failure. Tests must not rely on
// the machine being slow or fast to reach such a moment; they arm the point instead, as
// FoundationDB's buggify and TiKV's fail points do.
//
// Points are armed only through the environment of mps-server (or of a test that calls the
// service in process), read once:
//
//   MPS_FAULT_POINTS="NAME=ACTION[;NAME=ACTION...]"
//   ACTION: hold          wait until the caller's `cancelled` answers true (a stream's client
//                         gone, shutdown), the points are armed again (in process) or the
//                         process is killed
//           stall         a hold that ignores `cancelled`: work that never looks at its
//                         cancellation (the server's grace must bound the exit)
//           pause(MS)     wait MS milliseconds (cut short as a hold is); pause(0) only counts
//           error         throw a ServiceError INTERNAL naming the point
//
// A test in process learns that the server has reached a point from hits(), and releases a hold
// by arming again (arm("") disarms every point).
//
// An unarmed point costs one relaxed load. The names in use are listed in fault_points.cpp.
#pragma once

#include <chrono>
#include <cstddef>
#include <functional>
#include <string>
#include <string_view>

namespace mps::server::fault {

/// True when MPS_FAULT_POINTS arms any point (call sites that build a name check this first).
bool any_armed();

/// Runs the action armed at `name`, if any. `cancelled` ends a hold or pause early; without one
/// a hold waits for the process to end.
void hit(std::string_view name, const std::function<bool()>& cancelled = {});

/// Parses a MPS_FAULT_POINTS value and arms its points (replacing any armed before, ending the
/// holds and pauses under way and setting every count of hits to 0); throws
/// std::invalid_argument naming a malformed entry. For tests that run the service in process.
void arm(const std::string& spec);

/// How many times `name` was reached while armed, since the last arm().
std::size_t hits(std::string_view name);

/// Waits until `name` was reached `count` times since the last arm(), or `timeout` passed;
/// answers whether it was.
bool wait_for_hits(std::string_view name, std::size_t count, std::chrono::milliseconds timeout);

/// Arms `spec` for a scope of a test, and disarms every point at its end (releasing holds).
class Armed {
 public:
  explicit Armed(const std::string& spec) { arm(spec); }
  ~Armed() { arm(""); }
  Armed(const Armed&) = delete;
  Armed& operator=(const Armed&) = delete;
};

}  // namespace mps::server::fault
