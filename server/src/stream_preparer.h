#pragma once
// Streams prepared before their first viewer (issue 28). Right after a version lands here (an
// analysis, an edit, a revert: Registry::install), a background thread runs the streams named by
// ServerOptions::prepare_streams against it, into the payload cache and no client, as a viewer's
// stream would. The first viewer of the version then reads cached payloads instead of paying for
// them: the closed loop of an any-order details stream synthesizes each level several times,
// which took a first viewer of happy-1m 43-200 s against 4-15 s for an ordered stream.
//
// Payloads are deterministic, so a prepared payload is byte for byte what the viewer's stream
// would have encoded (the cache's contract). A viewer that arrives while a level is in
// preparation waits for it instead of encoding it again (PayloadCache::get).
//
// The thread runs at the calls' priority, not below: a viewer that arrives during a level's
// preparation waits for that thread, which a lower priority would make it wait longer for on a
// busy machine. A newer version of the hierarchy stops the preparation of an older one between
// levels; a preparation starts only while
// at least half of the memory budget is free, and holds its reservations as a stream does. A
// version another replica committed (a shared store) is prepared by that replica, not here.

#include <condition_variable>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "mps/v1/mps.pb.h"
#include "registry.h"

namespace mps::server {

/// The streams --prepare-streams may name, by name: "any-order-details" (quantized details mode,
/// any_order, default quantization: what `mps stream --mode details --any-order` asks) and
/// "any-order-points" (quantized points mode, any_order). Empty for an unknown name.
std::vector<v1::StreamLevelsRequest> prepared_stream_requests(const std::vector<std::string>& names);

class StreamPreparer {
 public:
  /// Prepares `requests` (their ids are ignored) for every version `registry` installs from now on
  /// (it sets the registry's on_install hook).
  StreamPreparer(Registry& registry, std::vector<v1::StreamLevelsRequest> requests);
  /// Detaches from the registry (an install after it prepares nothing), stops the preparation in
  /// flight between levels and joins the thread.
  ~StreamPreparer();
  StreamPreparer(const StreamPreparer&) = delete;
  StreamPreparer& operator=(const StreamPreparer&) = delete;

  /// Queues `version` of `id` (a newer one replaces an older one still queued).
  void installed(const std::string& id, std::uint64_t version);
  /// Blocks until nothing is queued or in preparation (for tests and benchmarks).
  void wait_idle();
  /// Versions whose every stream was prepared to its end, since construction.
  std::uint64_t prepared() const;

 private:
  void run();
  /// Every request's stream of `version` of `id`; false when stopped or superseded on the way.
  bool prepare(const std::string& id, std::uint64_t version);
  bool superseded(const std::string& id, std::uint64_t version) const;

  /// What the registry's hook reaches: this preparer until it is destroyed (the hook may outlive
  /// it, and run while it is destroyed).
  struct Gate {
    std::mutex mutex;
    StreamPreparer* preparer = nullptr;
  };

  Registry& registry_;
  const std::shared_ptr<Gate> gate_ = std::make_shared<Gate>();
  const std::vector<v1::StreamLevelsRequest> requests_;
  mutable std::mutex mutex_;
  std::condition_variable changed_;
  std::map<std::string, std::uint64_t> queued_;  ///< id -> newest version to prepare
  bool busy_ = false;
  bool stopping_ = false;
  std::uint64_t prepared_ = 0;
  std::thread thread_;  // last: it starts once the members above exist
};

}  // namespace mps::server
