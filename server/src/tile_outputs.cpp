#include "tile_outputs.h"

#include <openssl/evp.h>

#include <stdexcept>
#include <utility>

#include "service_error.h"

namespace mps::server {

TileOutputs::TileOutputs(MemoryBudget& budget, std::size_t capacity)
    : budget_(budget), capacity_(capacity) {}

TileOutputs::Digest TileOutputs::digest(const TileJob& job) {
  Digest out{};
  EVP_MD_CTX* ctx = EVP_MD_CTX_new();
  const unsigned char kind = static_cast<unsigned char>(job.kind);
  unsigned int size = 0;
  const bool ok = ctx != nullptr && EVP_DigestInit_ex(ctx, EVP_sha256(), nullptr) == 1 &&
                  EVP_DigestUpdate(ctx, &kind, 1) == 1 &&
                  EVP_DigestUpdate(ctx, job.input.data(), job.input.size()) == 1 &&
                  EVP_DigestFinal_ex(ctx, out.data(), &size) == 1 && size == out.size();
  EVP_MD_CTX_free(ctx);
  if (!ok) throw std::runtime_error("SHA-256 of a tile job failed");
  return out;
}

std::shared_ptr<const TileOutputs::Output> TileOutputs::find(const Digest& key) {
  MutexLock lock(mutex_);
  const auto it = entries_.find(key);
  if (it == entries_.end()) {
    ++counts_.misses;
    return nullptr;
  }
  ++counts_.hits;
  lru_.splice(lru_.begin(), lru_, it->second.lru);
  return it->second.output;
}

void TileOutputs::put(const Digest& key, std::shared_ptr<const Output> output) {
  const std::size_t size = output->bytes.size() + output->ran_by.size();
  if (size > capacity_) return;
  MemoryBudget::Reservation reserved;
  try {
    // Outside mutex_: a reservation that needs room calls free() (Registry::make_room).
    reserved = budget_.reserve(size, "a tile job's output");
  } catch (const ServiceError&) {
    return;  // no room: the output is simply not kept
  }
  MutexLock lock(mutex_);
  if (entries_.count(key) != 0) return;
  evict_locked(capacity_ - size);
  lru_.push_front(key);
  entries_.emplace(key, Entry{std::move(output), std::move(reserved), lru_.begin()});
  bytes_ += size;
}

void TileOutputs::free(std::size_t bytes) {
  MutexLock lock(mutex_);
  evict_locked(bytes < bytes_ ? bytes_ - bytes : 0);
}

void TileOutputs::evict_locked(std::size_t down_to) {
  while (bytes_ > down_to && !lru_.empty()) {
    const auto it = entries_.find(lru_.back());
    bytes_ -= it->second.reserved.bytes();
    entries_.erase(it);
    lru_.pop_back();
  }
}

TileOutputs::Counts TileOutputs::counts() const {
  MutexLock lock(mutex_);
  Counts out = counts_;
  out.bytes = bytes_;
  out.entries = entries_.size();
  return out;
}

void ReusingTileJobRunner::run(std::size_t count, const MakeJob& make, const TakeOutput& take,
                               const Progress& progress) {
  const auto compute = [this](const TileJob& job) {
    ++jobs_;
    const TileOutputs::Digest key = TileOutputs::digest(job);
    if (const auto kept = outputs_.find(key)) {
      ++reused_;
      return TileJobResult{kept->bytes, kept->ran_by};
    }
    auto output = std::make_shared<TileOutputs::Output>();
    output->bytes = run_tile_job(job.kind, job.input);
    TileJobResult result{output->bytes, {}};
    outputs_.put(key, std::move(output));
    return result;
  };
  run_tile_jobs_on_threads(count, threads_, make, compute, take, progress);
}

}  // namespace mps::server
