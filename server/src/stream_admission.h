#pragma once
// Admission of streams: a StreamLevels call holds a slot of its tenant's concurrent-stream limit
// (and a follower one of the followers' limit) while it runs.

#include <atomic>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <string_view>
#include <utility>

#include "mutex.h"

namespace mps::server {

/// A slot of the concurrent-stream limit (and of the followers' one), released on destruction.
class StreamSlot {
 public:
  StreamSlot(std::atomic<int>* counter, std::atomic<int>* followers)
      : counter_(counter), followers_(followers) {}
  StreamSlot(StreamSlot&& o) noexcept
      : counter_(std::exchange(o.counter_, nullptr)),
        followers_(std::exchange(o.followers_, nullptr)) {}
  StreamSlot(const StreamSlot&) = delete;
  StreamSlot& operator=(const StreamSlot&) = delete;
  StreamSlot& operator=(StreamSlot&&) = delete;
  ~StreamSlot() {
    if (counter_ != nullptr) counter_->fetch_sub(1);
    if (followers_ != nullptr) followers_->fetch_sub(1);
  }

 private:
  std::atomic<int>* counter_;
  std::atomic<int>* followers_;
};

/// Admission of streams: how many StreamLevels calls (and followers among them) each tenant runs.
class StreamAdmission {
 public:
  /// At most `max_streams` streams of one tenant, of which at most `max_followers` follow.
  StreamAdmission(int max_streams, int max_followers)
      : max_streams_(max_streams), max_followers_(max_followers) {}

  /// RESOURCE_EXHAUSTED when `tenant` runs max_concurrent_streams streams already, or, for a
  /// follower, max_follow_streams followers.
  StreamSlot acquire(bool follow, std::string_view tenant) MPS_EXCLUDES(mutex_);

 private:
  struct Counts {
    std::atomic<int> streams{0};
    std::atomic<int> followers{0};
  };
  /// The counts of `tenant`, made on its first stream.
  Counts& counts(std::string_view tenant) MPS_EXCLUDES(mutex_);

  int max_streams_;
  int max_followers_;
  Mutex mutex_;
  // A tenant's counts live as long as the admission (their slots point at them).
  std::map<std::string, std::unique_ptr<Counts>, std::less<>> counts_ MPS_GUARDED_BY(mutex_);
};

}  // namespace mps::server
