// Tile jobs on the threads of this process (mps/tile_jobs.h). A job's own parallel regions leave
// cores idle in their serial parts (building a search tree, the top of a clustering, encoding);
// tiles that run side by side fill them. The output of a job is a function of its bytes, so the
// hierarchy does not depend on how many run at once.

#include <omp.h>

#include <algorithm>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

#include "mps/tile_jobs.h"

namespace mps {

namespace {

/// What the threads of one step share. Every call of the caller's functions holds `mutex`.
struct Step {
  std::mutex mutex;
  std::size_t next = 0;   ///< the job to make next
  std::size_t taken = 0;  ///< outputs taken
  std::exception_ptr error;
};

void work(Step& step, std::size_t count, const TileJobRunner::MakeJob& make,
          const std::function<TileJobResult(const TileJob&)>& compute,
          const TileJobRunner::TakeOutput& take, const TileJobRunner::Progress& progress) {
  for (;;) {
    std::size_t i = 0;
    TileJob job;
    {
      std::lock_guard lock(step.mutex);
      if (step.error || step.next == count) return;
      i = step.next++;
      try {
        if (progress) progress(step.taken);
        job = make(i);
      } catch (...) {
        step.error = std::current_exception();
        return;
      }
    }
    try {
      TileJobResult result = compute(job);
      job = {};
      std::lock_guard lock(step.mutex);
      take(i, std::move(result.output), result.ran_by);
      // So that the report of the last job's start comes too when it is made before the others
      // end (0 <= done < count).
      if (++step.taken < count && progress && step.next == count && !step.error) {
        progress(step.taken);
      }
    } catch (...) {
      std::lock_guard lock(step.mutex);
      if (!step.error) step.error = std::current_exception();
      return;
    }
  }
}

}  // namespace

void run_tile_jobs_on_threads(std::size_t count, int threads, const TileJobRunner::MakeJob& make,
                              const std::function<TileJobResult(const TileJob&)>& compute,
                              const TileJobRunner::TakeOutput& take,
                              const TileJobRunner::Progress& progress) {
  const std::size_t n = std::min<std::size_t>(std::size_t(std::max(threads, 1)), count);
  if (n <= 1) {
    for (std::size_t i = 0; i < count; ++i) {
      if (progress) progress(i);
      TileJobResult result = compute(make(i));
      take(i, std::move(result.output), result.ran_by);
    }
    return;
  }
  // New threads start from the process's default thread count, not the caller's (an analysis's
  // AnalysisOptions::threads): each is given its share of the caller's.
  const int per_job = std::max(1, omp_get_max_threads() / int(n));
  Step step;
  std::vector<std::thread> pool;
  pool.reserve(n);
  for (std::size_t t = 0; t < n; ++t) {
    pool.emplace_back([&] {
      omp_set_num_threads(per_job);
      work(step, count, make, compute, take, progress);
    });
  }
  for (std::thread& t : pool) t.join();
  if (step.error) std::rethrow_exception(step.error);
}

void share_cores_among_tile_workers(int workers) {
  omp_set_num_threads(std::max(1, omp_get_num_procs() / std::max(workers, 1)));
}

void LocalTileJobRunner::run(std::size_t count, const MakeJob& make, const TakeOutput& take,
                             const Progress& progress) {
  run_tile_jobs_on_threads(
      count, threads_, make,
      [](const TileJob& job) { return TileJobResult{run_tile_job(job.kind, job.input), {}}; },
      take, progress);
}

}  // namespace mps
