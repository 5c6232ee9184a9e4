#include "fault_points.h"

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <map>
#include <mutex>
#include <stdexcept>
#include <thread>

#include "mutex.h"
#include "registry.h"

// The names in use, and the test that arms each:
//   stream.sent-level-L   after a stream wrote level L of a version (cluster_test: a replica
//                         killed mid-stream; e2e_test: level 0 arrives before the finest is made)
//   analysis.reserved     after an analysis reserved its memory, before it computes
//                         (hardening_test: a second analysis refused while the first holds it)
//   analysis.progress     after an analysis published a progress report; a hold ends when its
//                         call is abandoned (cancelled, client gone) or the server shuts down
//                         (hardening_test, vanished_client_test, cluster_test: an analysis
//                         certainly still computing when the test cancels, kills or stops);
//                         a stall there never ends (hardening_test: the grace bounds the exit)
//   registry.waiting-for-change
//                         a follower about to wait for a new version, holding the registry's
//                         lock: arm it with pause(0) only, to count (service_logic_test)
//   stream.region-skipped a region follower skipped a version that does not reach its region
//                         (region_stream_test: the outside edit was seen, and not sent)
//   payload.waiting       a stream about to wait for (or make) a cached payload (count it)
//   payload.encoding      the one stream encoding a cached payload, holding its slot: others
//                         wait (service_logic_test: concurrent first demands encode once)
//   edit.scaled-level-L   after a band scaling (Edit) synthesized level L, before it checks
//                         whether its caller has gone (limits_test: a cancelled scale)
//   upload.stored         after an upload's hierarchy is added, before the call looks at its
//                         cancellation and answers (upload_test: work after the last chunk is
//                         not timed; a client gone before the reply leaves nothing behind)
//   upload.streamed       an upload's PLY header is in and its body is stored as it arrives
//                         (count it: streamed_upload_test shows its case was not read whole)
//   upload.chunk_stored   an upload stored as it arrives (PLY, with a store) has written
//                         one more chunk of its input (upload_test: a failure, or the client
//                         gone, in the middle of the chunks leaves no hierarchy and no chunk)
//   upload.before_commit  every chunk of such an upload is written, its hierarchy not yet made
//                         (upload_test: a cancel at that moment leaves nothing)
//   tile_job.before_claim a tile worker (shared_tile_jobs.cpp) is about to look for a job; a
//                         hold keeps it from claiming any (ClusterTest.Kill9OfATileWorker...)
//   tile_job.claimed      a tile worker holds the claim of a job it has not run yet
//   change.progress       an AddPoints or ErasePoints re-analysis published progress (issue 27)
//   change.before_install such a change is analysed, its version not yet installed
//                         (hardening_test: a kill -9 there loses nothing acknowledged)
namespace mps::server::fault {
namespace {

struct Action {
  enum class Kind { hold, stall, pause, error } kind = Kind::hold;
  long milliseconds = 0;
  std::size_t hits = 0;
};

Mutex g_mutex;
std::condition_variable g_hit;  // a point was reached, or the points were armed again; g_mutex
std::map<std::string, Action, std::less<>> g_points MPS_GUARDED_BY(g_mutex);
// arm() calls: a hold or pause of an earlier one ends
std::uint64_t g_generation MPS_GUARDED_BY(g_mutex) = 0;
std::atomic<bool> g_any{false};
std::once_flag g_from_environment;

Action parse_action(const std::string& entry, const std::string& action) {
  Action armed;
  if (action == "hold") return armed;
  if (action == "stall") {
    armed.kind = Action::Kind::stall;
    return armed;
  }
  if (action == "error") {
    armed.kind = Action::Kind::error;
    return armed;
  }
  if (action.rfind("pause(", 0) == 0 && action.size() > 7 && action.back() == ')') {
    const std::string digits = action.substr(6, action.size() - 7);
    char* end = nullptr;
    const long ms = std::strtol(digits.c_str(), &end, 10);
    if (!digits.empty() && *end == '\0' && ms >= 0 && ms <= 3'600'000) {
      armed.kind = Action::Kind::pause;
      armed.milliseconds = ms;
      return armed;
    }
  }
  throw std::invalid_argument("MPS_FAULT_POINTS: '" + entry +
                              "': the action is hold, stall, pause(MS) or error");
}

void arm_locked(const std::string& spec) MPS_REQUIRES(g_mutex) {
  g_points.clear();
  ++g_generation;
  g_hit.notify_all();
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
    MutexLock lock(g_mutex);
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
  MutexLock lock(g_mutex);
  arm_locked(spec);
}

void hit(std::string_view name, const std::function<bool()>& cancelled) {
  if (!any_armed()) return;
  Action action;
  std::uint64_t generation = 0;
  {
    MutexLock lock(g_mutex);
    const auto it = g_points.find(name);
    if (it == g_points.end()) return;
    ++it->second.hits;
    action = it->second;
    generation = g_generation;
  }
  g_hit.notify_all();
  if (action.kind == Action::Kind::error) {
    throw ServiceError(grpc::StatusCode::INTERNAL,
                       "fault point '" + std::string(name) + "' (MPS_FAULT_POINTS)");
  }
  const auto until = std::chrono::steady_clock::now() + std::chrono::milliseconds(action.milliseconds);
  const bool waits = action.kind == Action::Kind::hold || action.kind == Action::Kind::stall;
  while (waits || std::chrono::steady_clock::now() < until) {
    if (action.kind != Action::Kind::stall && cancelled && cancelled()) return;
    {
      MutexLock lock(g_mutex);
      if (g_generation != generation) return;  // armed again: released
      g_hit.wait_for(lock.native(), std::chrono::milliseconds(10));
      if (g_generation != generation) return;
    }
  }
}

std::size_t hits(std::string_view name) {
  from_environment();
  MutexLock lock(g_mutex);
  const auto it = g_points.find(name);
  return it == g_points.end() ? 0 : it->second.hits;
}

bool wait_for_hits(std::string_view name, std::size_t count, std::chrono::milliseconds timeout) {
  from_environment();
  MutexLock lock(g_mutex);
  return g_hit.wait_for(lock.native(), timeout, [&] {
    g_mutex.assert_held();  // the wait calls it with g_mutex held
    const auto it = g_points.find(name);
    return it != g_points.end() && it->second.hits >= count;
  });
}

}  // namespace mps::server::fault
