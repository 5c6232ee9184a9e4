#pragma once
// The limits an mps-server enforces (its --max-* options), and their validation.

#include <chrono>
#include <cstddef>

namespace mps::server {

/// Every count below (hierarchies, streams, followers) and the byte quota hold per tenant: without
/// --tokens there is one tenant, so they bound the server; with tokens, one tenant cannot take
/// another's share. The memory budget and the sizes are the server's.
/// Limits::tile_cache_bytes until the options are read: an eighth of the memory budget.
inline constexpr std::size_t kTileCacheDefault = std::size_t(512) << 20;

struct Limits {
  /// Largest upload payload; also gRPC's receive limit is max_message_bytes per message.
  std::size_t max_upload_bytes = std::size_t(512) << 20;
  std::size_t max_upload_points = 5'000'000;
  std::size_t max_hierarchies = 64;  ///< per tenant
  /// Per tenant: the most bytes its hierarchies may keep, EntryView::stored_bytes summed (with a
  /// store, what its records take there; without, what they hold in memory). An upload, analysis,
  /// edit or revert that would go over it answers RESOURCE_EXHAUSTED and changes nothing.
  std::size_t max_tenant_bytes = std::size_t(16384) << 20;
  /// Bytes everything may hold at once: stored inputs and models, uploads in flight, the working
  /// memory of analyses and edits, and stream encodings, each reserved before the work starts.
  std::size_t memory_budget_bytes = std::size_t(4) << 30;
  /// Most concurrent StreamLevels calls of one tenant, followers included.
  int max_concurrent_streams = 64;
  /// Most of those that follow (stay open for new versions); at most max_concurrent_streams, so
  /// followers cannot take every slot.
  int max_follow_streams = 16;
  /// Largest single gRPC message either way.
  std::size_t max_message_bytes = std::size_t(4) << 20;
  /// Longest hierarchy name, bytes.
  std::size_t max_name_bytes = 256;
  /// While its payload arrives (header to last chunk), an upload that receives nothing for
  /// upload_idle_timeout, less than upload_min_rate bytes a second averaged over each period of
  /// upload_idle_timeout, or is not complete after upload_timeout, is cancelled and its memory
  /// released. Once the last chunk is in, none of them applies (the server decodes and stores).
  std::chrono::milliseconds upload_idle_timeout{10'000};
  std::chrono::milliseconds upload_timeout{600'000};
  std::size_t upload_min_rate = std::size_t(16) << 10;  ///< bytes a second; 0: none
  /// Points in each chunk an upload stored as it arrives writes (a binary PLY payload with a
  /// store): what it holds of the model at a time. Store::put_input's kInputChunkPoints; smaller
  /// in tests, to make several chunks of a small model.
  std::size_t upload_chunk_points = 65536;
  /// Most uploads of one tenant in flight at once (each holds a thread while it arrives).
  int max_tenant_uploads = 4;
  /// Versions of each hierarchy held for reading and revert: the newest keep_versions (in the
  /// store with --store, in memory as each version's own levels otherwise).
  std::size_t keep_versions = 8;
  /// Target points of a finest tile for analyses that do not ask (AnalysisOptions.tile_points):
  /// larger inputs are analysed tile by tile.
  std::size_t tile_points = 1'000'000;
  /// Bytes of tile job outputs kept for reuse (tile_outputs.h), within the memory budget.
  std::size_t tile_cache_bytes = kTileCacheDefault;
  /// Tile jobs of one analysis run at once in this process, sharing its threads (each job on
  /// max(1, cores / tile_threads) of them). The result does not depend on it.
  int tile_threads = 1;
};

/// A bound on the bytes one hierarchy adds to List's reply beside its name (up to 16 levels with
/// their outcomes, the box and band factors take under 2 KiB).
inline constexpr std::size_t kListEntryBytes = 4096;

/// Throws std::invalid_argument, with a sentence naming the setting, unless `limits` are usable:
/// every count and size at least 1, max_message_bytes within gRPC's int, followers within the
/// streams, timeouts positive. (List's pages are bounded by the message limit, not by how many
/// hierarchies a tenant may hold.)
void validate(const Limits& limits);

}  // namespace mps::server
