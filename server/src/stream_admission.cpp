#include "stream_admission.h"

#include <cstdint>
#include <string>

#include "service_error.h"

namespace mps::server {

StreamAdmission::Counts& StreamAdmission::counts(std::string_view tenant) {
  MutexLock lock(mutex_);
  auto it = counts_.find(tenant);
  if (it == counts_.end()) {
    it = counts_.emplace(std::string(tenant), std::make_unique<Counts>()).first;
  }
  return *it->second;
}

StreamSlot StreamAdmission::acquire(bool follow, std::string_view tenant) {
  Counts& counts = this->counts(tenant);
  // Counted first, then checked: concurrent callers cannot both take the last slot.
  const int running = counts.streams.fetch_add(1);
  const int following = follow ? counts.followers.fetch_add(1) : 0;
  StreamSlot slot(&counts.streams, follow ? &counts.followers : nullptr);
  if (running >= max_streams_) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server already runs its maximum of " + std::to_string(max_streams_) +
                           " concurrent streams for tenant '" + std::string(tenant) +
                           "'; try again later",
                       limit_info("max-streams", std::uint64_t(max_streams_)));
  }
  if (follow && following >= max_followers_) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server already runs its maximum of " + std::to_string(max_followers_) +
                           " following streams for tenant '" + std::string(tenant) +
                           "'; try again later, or stream without follow",
                       limit_info("max-follow-streams", std::uint64_t(max_followers_)));
  }
  return slot;
}

}  // namespace mps::server
