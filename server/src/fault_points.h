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
//                         gone, shutdown) or the process is killed
//           pause(MS)     wait MS milliseconds (cut short when `cancelled` answers true)
//           error         throw a ServiceError INTERNAL naming the point
//
// An unarmed point costs one relaxed load. The names in use are listed in fault_points.cpp.
#pragma once

#include <functional>
#include <string>
#include <string_view>

namespace mps::server::fault {

/// True when MPS_FAULT_POINTS arms any point (call sites that build a name check this first).
bool any_armed();

/// Runs the action armed at `name`, if any. `cancelled` ends a hold or pause early; without one
/// a hold waits for the process to end.
void hit(std::string_view name, const std::function<bool()>& cancelled = {});

/// Parses a MPS_FAULT_POINTS value and arms its points (replacing any armed before); throws
/// std::invalid_argument naming a malformed entry. For tests that run the service in process.
void arm(const std::string& spec);

}  // namespace mps::server::fault
