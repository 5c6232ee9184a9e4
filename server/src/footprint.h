#pragma once
// The server's own memory: what the process holds before it serves anything (code, libraries,
// gRPC's threads and pools), which the memory budget covers beside the reservations of the work.

#include <cstddef>

namespace mps::server {

/// Bytes of the calling process resident in memory now (/proc/self/statm), 0 if unknown.
std::size_t resident_bytes();

/// Caps glibc's malloc at one arena per core (its default is 8 per core), unless the environment
/// sets the cap (MALLOC_ARENA_MAX, or glibc.malloc.arena_max in GLIBC_TUNABLES). Each arena keeps
/// what its threads freed; with a thread per call, 16 arenas on 2 cores held ~10 MiB beyond the
/// budget's reservations under load. No more threads than cores run at once, so they contend
/// little for fewer arenas. Call before any thread starts.
void limit_malloc_arenas();

}  // namespace mps::server
