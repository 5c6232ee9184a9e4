#pragma once
// Tile jobs: each tile's step of a tiled analysis (tiling.h) as bytes. A job's input holds
// everything its computation reads (the tile's context, the options), and its output is a
// function of those bytes alone, the same on any machine that runs this build, for any thread
// count. So a runner may run a step's jobs anywhere: one after another in this process, on other
// replicas that claim them from a shared store, or not at all when it has an output for the same
// input bytes already (the tiles a change of the model did not touch).

#include <cstddef>
#include <cstdint>
#include <functional>
#include <span>
#include <string>
#include <vector>

namespace mps {

enum class TileJobKind : std::uint8_t {
  kCoarsen = 1,  ///< Eq. 4 over a tile's context; the centroids the tile keeps
  kDetails = 2,  ///< Eq. 5 for a tile's points over the coarser level around them
};

struct TileJob {
  TileJobKind kind = TileJobKind::kCoarsen;
  std::vector<std::uint8_t> input;
};

/// What a replica that runs a job computes. Throws InvalidInput for bytes that are not a job of
/// this build (a version tag leads every input).
std::vector<std::uint8_t> run_tile_job(TileJobKind kind, std::span<const std::uint8_t> input);

/// "coarsen" or "details".
const char* tile_job_kind_name(TileJobKind kind);

/// Where the jobs of one step run. Implementations: LocalTileJobRunner here; the server's runners
/// that share jobs with other replicas through PostgreSQL and reuse outputs it already has.
class TileJobRunner {
 public:
  virtual ~TileJobRunner() = default;
  /// Makes job i (called once for each i, in order; it may be called on any thread, one call at
  /// a time).
  using MakeJob = std::function<TileJob(std::size_t i)>;
  /// Takes job i's output and the name of who ran it (empty: this process). Called once for each
  /// job, in any order, one call at a time.
  using TakeOutput =
      std::function<void(std::size_t i, std::vector<std::uint8_t> output, const std::string& ran_by)>;
  /// Reports that `done` of the jobs are done and the others not yet (0 <= done < count); it may
  /// throw (Cancelled) to stop the step.
  using Progress = std::function<void(std::size_t done)>;
  /// Runs `count` jobs and returns when every output is taken; an exception from a job, `take`
  /// or `progress` stops it and propagates.
  virtual void run(std::size_t count, const MakeJob& make, const TakeOutput& take,
                   const Progress& progress) = 0;
};

/// What computing one job gave: its output and who ran it (empty: this process).
struct TileJobResult {
  std::vector<std::uint8_t> output;
  std::string ran_by;
};

/// Runs the jobs of one step on `threads` threads of this process, several tiles at once: each
/// thread makes a job, computes it with `compute` and hands its output to `take`. `make`, `take`
/// and `progress` are called one at a time (make in order of i, take in any order), as
/// TileJobRunner::run promises its caller. The OpenMP threads of the calling thread are shared out
/// among the jobs (each job's parallel regions run on max(1, threads of the caller / `threads`)),
/// so a step uses the cores an analysis was given and no more. The first exception stops the
/// making of jobs; the jobs under way finish, and it propagates. 1 thread: one job after
/// another on the calling thread, each on every core.
void run_tile_jobs_on_threads(std::size_t count, int threads, const TileJobRunner::MakeJob& make,
                              const std::function<TileJobResult(const TileJob&)>& compute,
                              const TileJobRunner::TakeOutput& take,
                              const TileJobRunner::Progress& progress);

/// For a thread of its own that runs tile jobs beside `workers - 1` others (a server's shared
/// tile workers): the parallel regions of its jobs use max(1, cores / workers) threads, so that
/// the workers together use every core once.
void share_cores_among_tile_workers(int workers);

/// Runs each job in this process: `threads` tiles at once (run_tile_jobs_on_threads); 1, one
/// after another, each job on every core.
class LocalTileJobRunner final : public TileJobRunner {
 public:
  explicit LocalTileJobRunner(int threads = 1) : threads_(threads) {}
  void run(std::size_t count, const MakeJob& make, const TakeOutput& take,
           const Progress& progress) override;

 private:
  int threads_;
};

}  // namespace mps
