#include "payload_cache.h"

#include <iterator>
#include <limits>
#include <utility>

#include "fault_points.h"

namespace mps::server {

PayloadCache::Payload PayloadCache::get(const Key& key,
                                        const std::function<std::string()>& encode) {
  std::shared_ptr<Slot> slot;
  {
    MutexLock lock(mutex_);
    const auto current = current_.find(key.id);
    if (current == current_.end() || current->second != key.version) {
      ++encoded_;
    } else {
      auto it = entries_.find(key);
      if (it == entries_.end()) {
        lru_.push_front(key);
        it = entries_.emplace(key, Entry{std::make_shared<Slot>(), 0, lru_.begin()}).first;
      } else {
        lru_.splice(lru_.begin(), lru_, it->second.lru);
      }
      slot = it->second.slot;
    }
  }
  if (!slot) return std::make_shared<const std::string>(encode());  // not the current version

  fault::hit("payload.waiting");  // about to wait for (or make) the slot's payload
  MutexLock fill(slot->mutex);
  if (slot->payload) {
    MutexLock lock(mutex_);
    ++hits_;
    return slot->payload;
  }
  Payload payload;
  try {
    fault::hit("payload.encoding");  // the slot's one encoder, holding its lock
    payload = std::make_shared<const std::string>(encode());
  } catch (...) {
    MutexLock lock(mutex_);
    const auto it = entries_.find(key);
    if (it != entries_.end() && it->second.slot == slot) erase_locked(it);
    throw;
  }
  slot->payload = payload;
  // Asked before taking the cache's lock: room() reads the registry, which calls into the cache
  // only outside its own lock, so neither lock is ever taken inside the other.
  const std::size_t room = room_ ? room_() : std::numeric_limits<std::size_t>::max();
  MutexLock lock(mutex_);
  ++encoded_;
  const auto it = entries_.find(key);
  if (it == entries_.end() || it->second.slot != slot) return payload;  // dropped meanwhile
  if (payload->size() > room) {
    erase_locked(it);
    return payload;
  }
  trim_locked(room - payload->size());
  const auto kept = entries_.find(key);
  if (kept != entries_.end() && kept->second.slot == slot) {
    kept->second.bytes = payload->size();
    bytes_ += payload->size();
  }
  return payload;
}

void PayloadCache::set_room(std::function<std::size_t()> room) {
  MutexLock lock(mutex_);
  room_ = std::move(room);
}

void PayloadCache::set_current(const std::string& id, std::uint64_t version) {
  MutexLock lock(mutex_);
  current_[id] = version;
  for (auto it = entries_.lower_bound(Key{id, 0, 0, {}});
       it != entries_.end() && it->first.id == id;) {
    const auto next = std::next(it);
    if (it->first.version != version) erase_locked(it);
    it = next;
  }
}

void PayloadCache::drop(const std::string& id) {
  MutexLock lock(mutex_);
  current_.erase(id);
  for (auto it = entries_.lower_bound(Key{id, 0, 0, {}});
       it != entries_.end() && it->first.id == id;) {
    const auto next = std::next(it);
    erase_locked(it);
    it = next;
  }
}

void PayloadCache::trim(std::size_t bytes) {
  MutexLock lock(mutex_);
  trim_locked(bytes);
}

void PayloadCache::erase_locked(std::map<Key, Entry>::iterator it) {
  bytes_ -= it->second.bytes;
  lru_.erase(it->second.lru);
  entries_.erase(it);
}

void PayloadCache::trim_locked(std::size_t bytes) {
  // From the least recently used end; entries still being encoded hold no bytes and stay.
  auto at = lru_.end();
  while (bytes_ > bytes && at != lru_.begin()) {
    --at;
    const auto it = entries_.find(*at);
    if (it->second.bytes == 0) continue;
    const auto after = std::next(at);  // stays valid: erase_locked removes `at` only
    erase_locked(it);
    at = after;
  }
}

std::size_t PayloadCache::bytes() const {
  MutexLock lock(mutex_);
  return bytes_;
}

std::size_t PayloadCache::entries() const {
  MutexLock lock(mutex_);
  return entries_.size();
}

std::uint64_t PayloadCache::encoded() const {
  MutexLock lock(mutex_);
  return encoded_;
}

std::uint64_t PayloadCache::hits() const {
  MutexLock lock(mutex_);
  return hits_;
}

}  // namespace mps::server
