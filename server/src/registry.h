#pragma once
// The hierarchies a server holds: id -> (name, input, current version as an immutable
// mps::Model snapshot). A reader grabs the snapshot's shared_ptr and keeps reading that version
// however many edits land meanwhile; a writer (analysis, edit) builds the next Model outside the
// lock and installs it.

#include <grpcpp/support/status.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "mps/editing.h"
#include "mps/stats.h"
#include "mps/v1/mps.pb.h"
#include "payload_cache.h"

namespace mps::server {

/// An error that carries its gRPC status code (not-found, limits, version conflicts) and the
/// ErrorInfo a client reads from the status details (a REASON_UNSPECIFIED one gets the code's
/// usual reason in to_status).
class ServiceError : public std::runtime_error {
 public:
  ServiceError(grpc::StatusCode code, const std::string& message, v1::ErrorInfo info = {})
      : std::runtime_error(message), code_(code), info_(std::move(info)) {}
  grpc::StatusCode code() const { return code_; }
  const v1::ErrorInfo& info() const { return info_; }

 private:
  grpc::StatusCode code_;
  v1::ErrorInfo info_;
};

/// ErrorInfo of a reason, with the hierarchy and its current version when they matter.
inline v1::ErrorInfo error_info(v1::ErrorInfo::Reason reason, const std::string& id = {},
                                std::uint64_t current_version = 0) {
  v1::ErrorInfo info;
  info.set_reason(reason);
  info.set_id(id);
  info.set_current_version(current_version);
  return info;
}

/// ErrorInfo of an exceeded limit: its mps-server option and value.
inline v1::ErrorInfo limit_info(const std::string& option, std::uint64_t value) {
  v1::ErrorInfo info;
  info.set_reason(v1::ErrorInfo::LIMIT_EXCEEDED);
  info.set_limit(option);
  info.set_limit_value(value);
  return info;
}

struct Limits {
  /// Largest upload payload; also gRPC's receive limit is max_message_bytes per message.
  std::size_t max_upload_bytes = std::size_t(512) << 20;
  std::size_t max_upload_points = 5'000'000;
  std::size_t max_hierarchies = 64;
  /// Estimated bytes of everything held (inputs, structures, synthesized levels).
  std::size_t memory_budget_bytes = std::size_t(4) << 30;
  int max_concurrent_streams = 64;
  /// Largest single gRPC message either way.
  std::size_t max_message_bytes = std::size_t(4) << 20;
};

/// Bytes a Model holds: every level's positions and normals as double, plus the stored structure.
std::size_t model_bytes(const Model& model);

struct Snapshot {
  std::shared_ptr<const Model> model;  ///< null before analysis
  std::uint64_t version = 0;
};

/// What Info and List show of an entry.
struct EntryView {
  std::string id;
  std::string name;
  std::shared_ptr<const PointSet> input;
  Snapshot snapshot;
  std::optional<AnalysisStats> analysis;
  std::size_t held_bytes = 0;
  std::uint64_t order = 0;  ///< creation order, 1, 2, ... (List's pages follow it)
};

class Registry {
 public:
  explicit Registry(Limits limits);

  const Limits& limits() const { return limits_; }

  /// Encoded payloads of the current versions, shared by every stream. It holds at most what the
  /// memory budget leaves beside the hierarchies, and gives way to them: an upload or analysis
  /// that needs the room evicts payloads first. A version's payloads go when the version is
  /// replaced, a hierarchy's when it is deleted.
  PayloadCache& payloads() { return payloads_; }

  /// Adds an uploaded point set; RESOURCE_EXHAUSTED over max_hierarchies or the memory budget.
  std::string add(std::string name, PointSet input);

  /// NOT_FOUND for an unknown id.
  EntryView view(const std::string& id) const;
  std::vector<EntryView> list() const;

  /// The current version; FAILED_PRECONDITION before analysis. With `version` non-zero, it must
  /// be the current one (older versions live on only inside the streams reading them).
  Snapshot snapshot(const std::string& id, std::uint64_t version = 0) const;

  /// Serializes the writers (analysis, edits) of one hierarchy; hold it while computing the next
  /// version. NOT_FOUND for an unknown id.
  struct WriterLock {
    std::shared_ptr<std::mutex> mutex;  // outlives the lock even if the entry is deleted
    std::unique_lock<std::mutex> lock;
  };
  WriterLock lock_writer(const std::string& id);

  /// RESOURCE_EXHAUSTED if `extra` more bytes would exceed the memory budget.
  void reserve(std::size_t extra) const;

  /// Installs `model` as version current + 1 (holding the writer lock). `based_on` is the version
  /// it was computed from: ABORTED if the entry changed or was deleted meanwhile.
  std::uint64_t install(const std::string& id, std::uint64_t based_on,
                        std::shared_ptr<const Model> model,
                        std::optional<AnalysisStats> analysis = std::nullopt);

  /// NOT_FOUND for an unknown id. Readers keep their snapshots.
  void remove(const std::string& id);

  /// Waits up to `wait` for the version of `id` to differ from `version`. Returns the new
  /// snapshot, or nullopt on timeout; NOT_FOUND once the entry is deleted, CANCELLED on shutdown.
  std::optional<Snapshot> wait_for_change(const std::string& id, std::uint64_t version,
                                          std::chrono::milliseconds wait) const;

  /// Wakes every waiter; afterwards waits answer CANCELLED.
  void shutdown();
  bool shutting_down() const { return shutdown_.load(); }

  /// A slot of the concurrent-stream limit, released on destruction.
  class StreamSlot {
   public:
    explicit StreamSlot(std::atomic<int>* counter) : counter_(counter) {}
    StreamSlot(StreamSlot&& o) noexcept : counter_(std::exchange(o.counter_, nullptr)) {}
    StreamSlot(const StreamSlot&) = delete;
    StreamSlot& operator=(const StreamSlot&) = delete;
    StreamSlot& operator=(StreamSlot&&) = delete;
    ~StreamSlot() {
      if (counter_ != nullptr) counter_->fetch_sub(1);
    }

   private:
    std::atomic<int>* counter_;
  };
  /// RESOURCE_EXHAUSTED when max_concurrent_streams streams run already.
  StreamSlot acquire_stream();

 private:
  struct Entry {
    EntryView view;  ///< what Info and List copy out
    std::shared_ptr<std::mutex> writer = std::make_shared<std::mutex>();
    std::uint64_t order = 0;
  };
  const Entry& find(const std::string& id) const;  // requires mutex_
  std::size_t held_bytes_locked() const;
  // Evicts cached payloads so that `extra` more bytes fit in the budget beside the hierarchies.
  void make_room(std::size_t extra) const;

  Limits limits_;
  mutable PayloadCache payloads_;  // never locked inside mutex_
  mutable std::mutex mutex_;
  mutable std::condition_variable changed_;
  std::map<std::string, Entry> entries_;
  std::uint64_t next_id_ = 1;
  std::atomic<bool> shutdown_{false};
  std::atomic<int> streams_{0};
};

}  // namespace mps::server
