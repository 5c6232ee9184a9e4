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

/// Fixes glibc's mmap threshold at 4 MiB (its default rises with every large block freed, up to
/// 32 MiB), unless the environment sets it (MALLOC_MMAP_THRESHOLD_, or glibc.malloc.mmap_threshold
/// in GLIBC_TUNABLES): every block of 4 MiB and more is then mapped on its own and goes back to
/// the system when freed. With the rising threshold, the payloads and points of uploads the budget
/// refused stayed resident in the heap after they were freed: 6 concurrent uploads of 1M points
/// against a 256 MiB budget peaked at 277-338 MiB of RSS, and at 230-255 MiB with it fixed.
void return_large_blocks();

}  // namespace mps::server
