#pragma once
// Encoded level payloads shared by every stream that asks for the same bytes: each (hierarchy,
// version, level, encoding) is encoded once, on first demand, and every later stream of that
// version sends the same payload. Encoding is deterministic, so a cached payload is byte for byte
// what the stream would have encoded itself.

#include <cstdint>
#include <functional>
#include <list>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>

#include "mutex.h"

namespace mps::server {

class PayloadCache {
 public:
  /// What names one payload of one level of one version: the hierarchy, the version, the level,
  /// and every parameter of its encoding (flattened by the caller into `encoding`, e.g.
  /// "points q14 n10 s5 +normals").
  struct Key {
    std::string id;
    std::uint64_t version = 0;
    int level = 0;
    std::string encoding;
    auto tie() const { return std::tie(id, version, level, encoding); }
    bool operator<(const Key& o) const { return tie() < o.tie(); }
  };
  using Payload = std::shared_ptr<const std::string>;

  /// The payload of `key`: the cached one, else encode() once (concurrent callers of one key
  /// wait for the first one's result instead of encoding it again). The result is kept only when
  /// key.version is the current version of key.id (see set_current) and fits in room(), after
  /// evicting the least recently used payloads; otherwise it is returned uncached. What encode
  /// throws propagates and caches nothing.
  Payload get(const Key& key, const std::function<std::string()>& encode);

  /// Bytes the cache may hold at most; asked at every insertion (the memory budget less what the
  /// registry holds).
  void set_room(std::function<std::size_t()> room);

  /// Only `version` of `id` is cached from now on; the entries of its other versions go.
  void set_current(const std::string& id, std::uint64_t version);
  /// Drops every entry of `id` (the hierarchy was deleted).
  void drop(const std::string& id);
  /// Evicts least recently used entries until at most `bytes` are held.
  void trim(std::size_t bytes);

  std::size_t bytes() const;
  std::size_t entries() const;
  /// Payloads encoded (misses) and served from the cache (hits), since construction.
  std::uint64_t encoded() const;
  std::uint64_t hits() const;

 private:
  struct Slot {
    Mutex mutex;  ///< held while the first demand encodes
    Payload payload MPS_GUARDED_BY(mutex);
  };
  struct Entry {
    std::shared_ptr<Slot> slot;
    std::size_t bytes = 0;  ///< 0 while not yet filled
    std::list<Key>::iterator lru;
  };
  void erase_locked(std::map<Key, Entry>::iterator it) MPS_REQUIRES(mutex_);
  void trim_locked(std::size_t bytes) MPS_REQUIRES(mutex_);

  mutable Mutex mutex_;
  std::map<Key, Entry> entries_ MPS_GUARDED_BY(mutex_);
  std::list<Key> lru_ MPS_GUARDED_BY(mutex_);  ///< front: most recently used
  std::map<std::string, std::uint64_t> current_ MPS_GUARDED_BY(mutex_);
  /// Set once (set_room) before the first get(), which calls it without mutex_: it reads the
  /// registry, which takes its own locks (see get()).
  std::function<std::size_t()> room_;
  std::size_t bytes_ MPS_GUARDED_BY(mutex_) = 0;
  std::uint64_t encoded_ MPS_GUARDED_BY(mutex_) = 0;
  std::uint64_t hits_ MPS_GUARDED_BY(mutex_) = 0;
};

}  // namespace mps::server
