#pragma once
// Outputs of tile jobs (mps/tile_jobs.h) this server computed, kept by the digest of their
// inputs: an analysis that meets a job whose input bytes it has seen takes the output it has
// instead of computing it again. A change of a model (AddPoints, ErasePoints) re-analyses it
// whole, and the tiles it did not touch give the same jobs, so only the touched tiles, their
// halos and the coarser tiles above them are computed (issue 27). The result is bit for bit that
// of computing every job.
//
// The bytes are reserved in the server's memory budget; a reservation that needs room takes it
// from here after the payload cache (Registry::make_room).

#include <array>
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <list>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "memory_budget.h"
#include "mps/tile_jobs.h"
#include "mutex.h"

namespace mps::server {

class TileOutputs {
 public:
  using Digest = std::array<unsigned char, 32>;
  struct Output {
    std::vector<std::uint8_t> bytes;
    std::string ran_by;
  };

  /// Holds at most `capacity` bytes of outputs (0: none), reserved in `budget`.
  TileOutputs(MemoryBudget& budget, std::size_t capacity);

  /// SHA-256 of the job's kind and input.
  static Digest digest(const TileJob& job);

  std::shared_ptr<const Output> find(const Digest& key);
  /// Keeps `output` unless it is larger than the capacity or the budget has no room for it,
  /// evicting the least recently used outputs beyond the capacity.
  void put(const Digest& key, std::shared_ptr<const Output> output);
  /// Evicts least recently used outputs until `bytes` are freed (or none is left).
  void free(std::size_t bytes);

  struct Counts {
    std::uint64_t hits = 0, misses = 0;
    std::size_t bytes = 0, entries = 0;
  };
  Counts counts() const;

 private:
  struct Entry {
    std::shared_ptr<const Output> output;
    MemoryBudget::Reservation reserved;
    std::list<Digest>::iterator lru;
  };
  void evict_locked(std::size_t down_to) MPS_REQUIRES(mutex_);

  MemoryBudget& budget_;
  const std::size_t capacity_;
  mutable Mutex mutex_;
  std::map<Digest, Entry> entries_ MPS_GUARDED_BY(mutex_);
  std::list<Digest> lru_ MPS_GUARDED_BY(mutex_);  ///< most recently used first
  std::size_t bytes_ MPS_GUARDED_BY(mutex_) = 0;
  Counts counts_ MPS_GUARDED_BY(mutex_);
};

/// A runner of one analysis that counts its jobs, and those whose output it had already.
class CountedTileJobRunner : public TileJobRunner {
 public:
  std::size_t jobs() const { return jobs_; }
  std::size_t reused() const { return reused_; }

 protected:
  // run() is called by one analysis, one step at a time; its jobs may run on several threads.
  std::atomic<std::size_t> jobs_ = 0, reused_ = 0;
};

/// Runs jobs in this process, `threads` tiles at once (run_tile_jobs_on_threads), and takes the
/// outputs `outputs` has for the same input bytes; those it computes go into `outputs`.
class ReusingTileJobRunner final : public CountedTileJobRunner {
 public:
  ReusingTileJobRunner(TileOutputs& outputs, int threads) : outputs_(outputs), threads_(threads) {}
  void run(std::size_t count, const MakeJob& make, const TakeOutput& take,
           const Progress& progress) override;

 private:
  TileOutputs& outputs_;
  const int threads_;
};

}  // namespace mps::server
