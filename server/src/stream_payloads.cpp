#include "stream_payloads.h"

#include <memory>
#include <utility>

namespace mps::server {

void StreamPayloads::hold(std::size_t bytes) {
  if (reservation_ == nullptr) return;
  const std::size_t want = stream_base_bytes(plan_) + kept_ + bytes;
  if (want > reservation_->bytes()) {
    reservation_->grow(want - reservation_->bytes(), "a stream of '" + id_ + "'");
  } else {
    reservation_->resize(want);
  }
}

PayloadCache::Payload StreamPayloads::own(std::size_t work, const Encode& encode) {
  hold(work);
  auto payload = std::make_shared<const std::string>(encode());
  hold(payload->size());
  return PayloadCache::Payload(std::move(payload));
}

PayloadCache::Payload StreamPayloads::cached(int level, std::string key, std::size_t work,
                                             const Encode& encode) {
  if (cache_ == nullptr) return own(work, encode);
  PayloadCache::Payload payload = cache_->get({id_, version_, level, std::move(key)}, [&] {
    hold(work);
    return encode();
  });
  hold(payload->size());
  return payload;
}

}  // namespace mps::server
