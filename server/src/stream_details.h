#pragma once
// Detail levels in their stored order (details mode, lossless or without any_order): each
// level's tuples, quantized with steps from detail_bits or the stream's error budget; payloads
// shared through the cache.

#include <optional>

#include "stream_source.h"

namespace mps::server {

class OrderedDetailsSource : public LevelPayloadSource {
 public:
  explicit OrderedDetailsSource(const StreamContext& context) : context_(context) {}
  std::optional<LevelPayload> payload(int level) override;

 private:
  const StreamContext& context_;
};

}  // namespace mps::server
