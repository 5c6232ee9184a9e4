#pragma once
// What one tenant may keep: its count of hierarchies (--max-hierarchies) and its bytes
// (--max-tenant-mb). The registry counts; these are the answers when a count is over.

#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>

#include "server_limits.h"
#include "service_error.h"

namespace mps::server {

/// A write that would take `tenant` over its byte quota: `stored` bytes kept now, `after` with
/// `what` ("an upload", "version 3 of 'h1'"). RESOURCE_EXHAUSTED naming max-tenant-mb.
ServiceError over_quota(const Limits& limits, std::string_view tenant, std::uint64_t stored,
                        std::uint64_t after, const std::string& what);

/// RESOURCE_EXHAUSTED naming max-hierarchies when `tenant` owns `owned` hierarchies already, as
/// many as it may.
void check_hierarchy_count(const Limits& limits, std::size_t owned, std::string_view tenant);

}  // namespace mps::server
