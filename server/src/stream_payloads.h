#pragma once
// Where a stream's level payloads come from, and what the stream holds of the memory budget
// while it makes them. Payloads of the snapshot's own levels are the same bytes for every stream
// that asks for the same encoding: encoded once, shared through the cache (encoding is
// deterministic). Levels made for this stream alone (live band factors) are its own.
//
// The stream's hold on the budget follows what it holds (a reservation of 160 bytes a point of
// the largest level made every happy-1m stream hold 168 MiB for 5 MB payloads): its message
// buffers always; a level's encoding work while it encodes (a cache miss, or a level made for
// this stream alone); then the payload it sends, shared with the cache or its own; and across
// levels what the next one is made from (`kept`: a live level, the client's level of grouped
// details).

#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>

#include "payload_cache.h"
#include "registry.h"
#include "stream_plan.h"

namespace mps::server {

class StreamPayloads {
 public:
  using Encode = std::function<std::string()>;
  StreamPayloads(const std::string& id, std::uint64_t version, const StreamPlan& plan,
                 PayloadCache* cache, MemoryBudget::Reservation* reservation)
      : id_(id), version_(version), plan_(plan), cache_(cache), reservation_(reservation) {}

  /// Holds the stream's base, what it keeps, and `bytes` more: RESOURCE_EXHAUSTED when the
  /// budget has no room for them.
  void hold(std::size_t bytes);
  /// Bytes kept across levels (what the next level is made from).
  void set_kept(std::size_t bytes) { kept_ = bytes; }
  void add_kept(std::size_t bytes) { kept_ += bytes; }

  /// A payload of this stream alone: `work` held while `encode` runs, then its size.
  PayloadCache::Payload own(std::size_t work, const Encode& encode);
  /// The cache's payload of `level` under `key` (encoded on a miss, `work` held meanwhile), or
  /// the stream's own without a cache.
  PayloadCache::Payload cached(int level, std::string key, std::size_t work, const Encode& encode);

 private:
  const std::string& id_;
  std::uint64_t version_;
  const StreamPlan& plan_;
  PayloadCache* cache_;
  MemoryBudget::Reservation* reservation_;
  std::size_t kept_ = 0;
};

}  // namespace mps::server
