#include "server_limits.h"

#include <climits>
#include <stdexcept>
#include <string>

namespace mps::server {

void validate(const Limits& limits) {
  const auto fail = [](const std::string& why) { throw std::invalid_argument(why); };
  if (limits.max_upload_bytes == 0) fail("the upload limit must be at least 1 MiB");
  if (limits.max_upload_points < 16) fail("the upload point limit must be at least 16");
  if (limits.max_hierarchies == 0) fail("the hierarchy limit must be at least 1");
  if (limits.max_tenant_bytes == 0) fail("the tenant byte quota must be at least 1 MiB");
  if (limits.memory_budget_bytes == 0) fail("the memory budget must be at least 1 MiB");
  if (limits.max_concurrent_streams < 1) fail("the stream limit must be at least 1");
  if (limits.max_follow_streams < 0 || limits.max_follow_streams > limits.max_concurrent_streams) {
    fail("the follower limit must be in 0.." + std::to_string(limits.max_concurrent_streams) +
         " (the stream limit)");
  }
  // gRPC takes message sizes as int.
  if (limits.max_message_bytes < (std::size_t(1) << 20) ||
      limits.max_message_bytes > std::size_t(INT_MAX)) {
    fail("the message limit must be in 1..2047 MiB");
  }
  if (limits.max_name_bytes == 0 || limits.max_name_bytes > 4096) {
    fail("the name limit must be in 1..4096 bytes");
  }
  if (limits.upload_idle_timeout.count() <= 0 || limits.upload_timeout.count() <= 0) {
    fail("upload timeouts must be positive");
  }
  if (limits.upload_chunk_points < 1) fail("the upload chunk must hold at least 1 point");
  if (limits.max_tenant_uploads < 1) fail("the upload limit per tenant must be at least 1");
  if (limits.keep_versions < 1 || limits.keep_versions > 1000) {
    fail("the versions kept must be in 1..1000");
  }
}

}  // namespace mps::server
