#include "fault_points.h"

#include <atomic>
#include <chrono>
#include <cstdlib>
#include <map>
#include <mutex>
#include <stdexcept>
#include <thread>

#include "registry.h"

// The names in use, and the test that arms each:
//   stream.sent-level-L   after a stream wrote level L of a version (cluster_test: a replica
//                         killed mid-stream)
//   edit.scaled-level-L   after a band scaling (Edit) synthesized level L, before it checks
//                         whether its caller has gone (limits_test: a cancelled scale)
namespace mps::server::fault {
namespace {

struct Armed {
  enum class Kind { hold, pause, error } kind = Kind::hold;
  long milliseconds = 0;
};

std::mutex g_mutex;
std::map<std::string, Armed, std::less<>> g_points;
std::atomic<bool> g_any{false};
std::once_flag g_from_environment;

Armed parse_action(const std::string& entry, const std::string& action) {
  Armed armed;
  if (action == "hold") return armed;
  if (action == "error") {
    armed.kind = Armed::Kind::error;
    return armed;
  }
  if (action.rfind("pause(", 0) == 0 && action.size() > 7 && action.back() == ')') {
    const std::string digits = action.substr(6, action.size() - 7);
    char* end = nullptr;
    const long ms = std::strtol(digits.c_str(), &end, 10);
    if (!digits.empty() && *end == '\0' && ms >= 0 && ms <= 3'600'000) {
      armed.kind = Armed::Kind::pause;
      armed.milliseconds = ms;
      return armed;
    }
  }
  throw std::invalid_argument("MPS_FAULT_POINTS: '" + entry +
                              "': the action is hold, pause(MS) or error");
}

void arm_locked(const std::string& spec) {
  g_points.clear();
  std::size_t from = 0;
  while (from <= spec.size()) {
    std::size_t to = spec.find(';', from);
    if (to == std::string::npos) to = spec.size();
    const std::string entry = spec.substr(from, to - from);
    from = to + 1;
    if (entry.empty()) continue;
    const auto eq = entry.find('=');
    if (eq == std::string::npos || eq == 0) {
      throw std::invalid_argument("MPS_FAULT_POINTS: '" + entry + "' is not NAME=ACTION");
    }
    g_points[entry.substr(0, eq)] = parse_action(entry, entry.substr(eq + 1));
  }
  g_any.store(!g_points.empty(), std::memory_order_relaxed);
}

void from_environment() {
  std::call_once(g_from_environment, [] {
    const char* spec = std::getenv("MPS_FAULT_POINTS");
    if (spec == nullptr) return;
    std::lock_guard lock(g_mutex);
    arm_locked(spec);
  });
}

}  // namespace

bool any_armed() {
  from_environment();
  return g_any.load(std::memory_order_relaxed);
}

void arm(const std::string& spec) {
  from_environment();
  std::lock_guard lock(g_mutex);
  arm_locked(spec);
}

void hit(std::string_view name, const std::function<bool()>& cancelled) {
  if (!any_armed()) return;
  Armed armed;
  {
    std::lock_guard lock(g_mutex);
    const auto it = g_points.find(name);
    if (it == g_points.end()) return;
    armed = it->second;
  }
  if (armed.kind == Armed::Kind::error) {
    throw ServiceError(grpc::StatusCode::INTERNAL,
                       "fault point '" + std::string(name) + "' (MPS_FAULT_POINTS)");
  }
  const auto until = std::chrono::steady_clock::now() + std::chrono::milliseconds(armed.milliseconds);
  while (armed.kind == Armed::Kind::hold || std::chrono::steady_clock::now() < until) {
    if (cancelled && cancelled()) return;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
}

}  // namespace mps::server::fault
