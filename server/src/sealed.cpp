#include "sealed.h"

#include <cstring>

#include "store.h"

namespace mps::server {
namespace {

constexpr std::string_view kMagic = "MPSC1";
constexpr std::uint64_t kPrime1 = 0x9E3779B185EBCA87ull;
constexpr std::uint64_t kPrime2 = 0xC2B2AE3D27D4EB4Full;

std::uint64_t rotl(std::uint64_t x, int r) { return (x << r) | (x >> (64 - r)); }

// splitmix64's finalizer: every input bit reaches every output bit.
std::uint64_t avalanche(std::uint64_t h) {
  h ^= h >> 30;
  h *= 0xBF58476D1CE4E5B9ull;
  h ^= h >> 27;
  h *= 0x94D049BB133111EBull;
  return h ^ (h >> 31);
}

}  // namespace

std::uint64_t checksum64(std::string_view bytes) {
  // One round per 8-byte word, each a bijection of the state for a given word (xor, multiply by
  // an odd constant, rotate), so two inputs that differ in one word end in different states.
  std::uint64_t h = kPrime2 ^ bytes.size();
  std::size_t i = 0;
  for (; i + 8 <= bytes.size(); i += 8) {
    std::uint64_t w = 0;
    std::memcpy(&w, bytes.data() + i, 8);
    h = rotl((h ^ w) * kPrime1, 31) * kPrime2;
  }
  std::uint64_t tail = 0;
  if (i < bytes.size()) std::memcpy(&tail, bytes.data() + i, bytes.size() - i);
  h = rotl((h ^ tail) * kPrime1, 31) * kPrime2;
  return avalanche(h);
}

std::string seal(std::string_view bytes) {
  std::string out;
  out.reserve(kMagic.size() + 8 + bytes.size());
  out.append(kMagic);
  const std::uint64_t sum = checksum64(bytes);
  char b[8];
  std::memcpy(b, &sum, 8);
  out.append(b, 8);
  out.append(bytes);
  return out;
}

std::string_view unseal(std::string_view record, const std::string& what) {
  if (record.substr(0, kMagic.size()) != kMagic) return record;
  if (record.size() < kMagic.size() + 8) {
    throw StoreError("store: " + what + " is truncated");
  }
  std::uint64_t sum = 0;
  std::memcpy(&sum, record.data() + kMagic.size(), 8);
  const std::string_view bytes = record.substr(kMagic.size() + 8);
  if (checksum64(bytes) != sum) {
    throw StoreError("store: " + what + " is corrupt (its checksum does not match: the file was "
                     "changed or damaged on disk)");
  }
  return bytes;
}

}  // namespace mps::server
