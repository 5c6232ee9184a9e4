#pragma once
// The server's own memory: what the process holds before it serves anything (code, libraries,
// gRPC's threads and pools), which the memory budget covers beside the reservations of the work.

#include <cstddef>

namespace mps::server {

/// Bytes of the calling process resident in memory now (/proc/self/statm), 0 if unknown.
std::size_t resident_bytes();

}  // namespace mps::server
