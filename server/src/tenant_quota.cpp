#include "tenant_quota.h"

#include <algorithm>
#include <cstdio>

namespace mps::server {

namespace {
// MiB with one decimal, for messages.
std::string mib(std::uint64_t bytes) {
  char text[32];
  std::snprintf(text, sizeof text, "%.1f", double(bytes) / double(1 << 20));
  return text;
}
}  // namespace

ServiceError over_quota(const Limits& limits, std::string_view tenant, std::uint64_t stored,
                        std::uint64_t after, const std::string& what) {
  return ServiceError(
      grpc::StatusCode::RESOURCE_EXHAUSTED,
      "tenant '" + std::string(tenant) + "' would keep " + mib(after) + " MiB with " + what + " (" +
          mib(after - std::min(after, stored)) + " MiB more), over its quota of " +
          std::to_string(limits.max_tenant_bytes >> 20) + " MiB (--max-tenant-mb; " + mib(stored) +
          " MiB kept now); delete a hierarchy first",
      limit_info("max-tenant-mb", limits.max_tenant_bytes >> 20));
}

void check_hierarchy_count(const Limits& limits, std::size_t owned, std::string_view tenant) {
  if (owned < limits.max_hierarchies) return;
  throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                     "the server holds its maximum of " + std::to_string(limits.max_hierarchies) +
                         " hierarchies for tenant '" + std::string(tenant) + "'; delete one first",
                     limit_info("max-hierarchies", limits.max_hierarchies));
}

}  // namespace mps::server
