#pragma once
// Tile jobs (mps/tile_jobs.h) shared by every replica of a PostgreSQL store: an analysis writes
// the jobs of each step into the table tile_jobs, every replica's workers claim them
// (SELECT ... FOR UPDATE SKIP LOCKED, the claim held by the open transaction) and write the
// outputs back, and the analysis takes them in any order. A worker that dies ends its
// transaction with its connection, so its job is claimed again; an analysis that dies releases
// its step's lock with its connection, and the first worker to notice deletes the step's jobs.
// The outputs are the same bytes wherever they are computed, so the hierarchy is the one a single
// server makes, bit for bit.

#include <atomic>
#include <condition_variable>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "mps/tile_jobs.h"

namespace mps::server {

class TileOutputs;
class CountedTileJobRunner;

class SharedTileJobs {
 public:
  /// Creates the tables if needed; `name` gives the replica's name for the outputs its workers
  /// write (asked at each job).
  SharedTileJobs(std::string url, int workers, std::function<std::string()> name);
  /// Starts the `workers` threads that claim jobs: once the replica's name is known (the port it
  /// listens on), so that no output is written without it.
  void start();
  /// Stops the workers (a job under way is finished first).
  ~SharedTileJobs();
  SharedTileJobs(const SharedTileJobs&) = delete;
  SharedTileJobs& operator=(const SharedTileJobs&) = delete;

  /// A runner for one analysis: its jobs go through the table, except those `outputs` has
  /// already (the outputs it takes from the table go into `outputs` too).
  std::shared_ptr<CountedTileJobRunner> runner(TileOutputs& outputs);

 private:
  void work();
  bool sleep_unless_stopped(int milliseconds);

  const std::string url_;
  const std::function<std::string()> name_;
  const int worker_count_;
  std::mutex mutex_;
  std::condition_variable wake_;
  bool stop_ = false;  // with mutex_
  std::vector<std::thread> workers_;
};

}  // namespace mps::server
