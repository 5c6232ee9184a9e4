#pragma once
// One analysis, in two halves: the job that runs on a thread of its own (the hierarchy's writer
// lock, the store's claim, the memory reservations, the core's analysis and the install), and the
// relay on the call's thread that streams its progress and answers a cancellation or a shutdown at
// once, whatever the core is doing, without waiting for the job (which then does not install).

#include <grpcpp/grpcpp.h>

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <mutex>
#include <optional>
#include <string>

#include "mps/hierarchy.h"
#include "mps/stats.h"
#include "mps/v1/mps.grpc.pb.h"
#include "registry.h"

namespace mps::server {

/// What an analysis's thread and its call share. The thread computes and installs; the call
/// relays progress and may give up (cancellation, shutdown) without waiting for it.
struct AnalysisJob {
  std::mutex mutex;
  std::condition_variable changed;
  bool done = false;
  bool abandoned = false;          ///< the call returned: do not install
  std::atomic<bool> stop{false};   ///< the progress callback answers false from now on
  std::optional<Progress> progress;
  bool fresh = false;              ///< progress not relayed yet
  std::exception_ptr error;
  AnalysisStats stats;
  std::uint64_t version = 0;
};

/// The job's half, on its own thread: analyses hierarchy `id` with `options` and installs the
/// result unless the call abandoned it; whatever happens, ends with `job.done` set (and
/// `job.error` when it threw). Holds the writer lock of the hierarchy and the memory it reserved
/// until it returns, whether or not the call still waits for it.
void run_analysis_job(Registry& registry, const std::string& id,
                      const v1::AnalysisOptions& options, AnalysisJob& job);

/// The call's half: relays `job`'s progress to `writer` (throttled to one message per stage or per
/// 50 ms) until it is done, then its summary for hierarchy `id`, or rethrows its error. CANCELLED
/// within a poll of 20 ms when the call is cancelled or the registry shuts down (the job is then
/// abandoned and stops at its next progress report).
grpc::Status relay_analysis(AnalysisJob& job, const Registry& registry,
                            grpc::ServerContext* context, const std::string& id,
                            grpc::ServerWriter<v1::AnalyzeResponse>* writer);

}  // namespace mps::server
