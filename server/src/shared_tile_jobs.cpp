#include "shared_tile_jobs.h"

#include <chrono>
#include <iostream>
#include <utility>

#include "fault_points.h"
#include "mps/error.h"
#include "postgres_session.h"
#include "tile_outputs.h"

namespace mps::server {
namespace {

// The advisory lock class of a step's coordinator (analysis_jobs' claims use 7170342).
constexpr const char* kStepLock = "7170343";

// How often an idle worker looks for jobs, and an analysis for outputs: a job takes from tens of
// milliseconds (a small tile) to seconds, so a poll costs a fraction of one.
constexpr int kWorkerPollMs = 20;
constexpr int kCollectPollMs = 10;

void create_tables(pg::Connection& c) {
  pg::Transaction t(c);
  c.exec("SELECT pg_advisory_xact_lock(7170341)");  // the schema's lock (store_postgres.cpp)
  c.exec("CREATE TABLE IF NOT EXISTS tile_steps(id bigserial PRIMARY KEY, coordinator text NOT "
         "NULL, started timestamptz NOT NULL DEFAULT now())");
  // One row per job of a running step; `output` (or `error`) is written by the worker that ran
  // it, and the analysis deletes the row when it takes the output.
  c.exec("CREATE TABLE IF NOT EXISTS tile_jobs(id bigserial PRIMARY KEY, step bigint NOT NULL, "
         "job integer NOT NULL, kind smallint NOT NULL, input bytea NOT NULL, output bytea, "
         "error text, ran_by text)");
  c.exec("ALTER TABLE tile_jobs ALTER COLUMN input SET STORAGE EXTERNAL, ALTER COLUMN output "
         "SET STORAGE EXTERNAL");
  c.exec("CREATE INDEX IF NOT EXISTS tile_jobs_step ON tile_jobs(step)");
  t.commit();
}

std::string lock_key(std::uint64_t step) { return std::to_string(step & 0x7fffffff); }

class SharedRunner final : public CountedTileJobRunner {
 public:
  SharedRunner(std::string url, TileOutputs& outputs) : url_(std::move(url)), outputs_(outputs) {}

  void run(std::size_t count, const MakeJob& make, const TakeOutput& take,
           const Progress& progress) override {
    pg::Connection c(url_);
    const std::uint64_t step =
        c.exec("INSERT INTO tile_steps(coordinator) VALUES ('analysis') RETURNING id").u64(0, 0);
    // Held while this step runs: workers take its jobs only while it is (a session lock: it goes
    // with this connection if the process dies).
    c.exec(("SELECT pg_advisory_lock(" + std::string(kStepLock) + ", " + lock_key(step) + ")")
               .c_str());
    try {
      collect(c, step, count, make, take, progress);
    } catch (...) {
      // The step's jobs are of no use to anyone now.
      try {
        c.exec("DELETE FROM tile_jobs WHERE step = $1", pg::Params().u64(step));
        c.exec("DELETE FROM tile_steps WHERE id = $1", pg::Params().u64(step));
      } catch (const std::exception&) {
        // Unreachable store: workers delete them once they see the step's lock gone.
      }
      throw;
    }
    c.exec("DELETE FROM tile_steps WHERE id = $1", pg::Params().u64(step));
  }

 private:
  void collect(pg::Connection& c, std::uint64_t step, std::size_t count, const MakeJob& make,
               const TakeOutput& take, const Progress& progress) {
    std::vector<TileOutputs::Digest> digests(count);
    std::size_t taken = 0;
    for (std::size_t i = 0; i < count; ++i) {
      const TileJob job = make(i);
      ++jobs_;
      digests[i] = TileOutputs::digest(job);
      if (const auto kept = outputs_.find(digests[i])) {
        ++reused_;
        take(i, kept->bytes, kept->ran_by);
        ++taken;
        continue;
      }
      c.exec("INSERT INTO tile_jobs(step, job, kind, input) VALUES ($1, $2, $3, $4)",
             pg::Params().u64(step).u64(i).u64(std::uint64_t(job.kind)).bytes(
                 std::string_view(reinterpret_cast<const char*>(job.input.data()),
                                  job.input.size())));
    }
    while (taken < count) {
      if (progress) progress(taken);
      pg::Rows done = c.exec(
          "DELETE FROM tile_jobs WHERE step = $1 AND (output IS NOT NULL OR error IS NOT NULL) "
          "RETURNING job, output, error, ran_by",
          pg::Params().u64(step));
      for (int r = 0; r < done.count(); ++r) {
        const std::size_t i = std::size_t(done.u64(r, 0));
        if (i >= count) throw std::runtime_error("tile jobs: an output of no job of this step");
        if (!done.is_null(r, 2)) throw InvalidInput("a tile job failed: " + done.bytes(r, 2));
        const std::string bytes = done.bytes(r, 1);
        auto output = std::make_shared<TileOutputs::Output>();
        output->bytes.assign(bytes.begin(), bytes.end());
        output->ran_by = done.is_null(r, 3) ? "" : done.bytes(r, 3);
        take(i, output->bytes, output->ran_by);
        outputs_.put(digests[i], std::move(output));
        ++taken;
      }
      if (done.count() == 0) std::this_thread::sleep_for(std::chrono::milliseconds(kCollectPollMs));
    }
  }

  const std::string url_;
  TileOutputs& outputs_;
};

}  // namespace

SharedTileJobs::SharedTileJobs(std::string url, int workers, std::function<std::string()> name)
    : url_(std::move(url)), name_(std::move(name)), worker_count_(workers) {
  pg::Connection c(url_);
  create_tables(c);
}

void SharedTileJobs::start() {
  for (int i = 0; i < worker_count_; ++i) {
    workers_.emplace_back([this] {
      share_cores_among_tile_workers(worker_count_);
      work();
    });
  }
}

SharedTileJobs::~SharedTileJobs() {
  {
    std::lock_guard lock(mutex_);
    stop_ = true;
  }
  wake_.notify_all();
  for (std::thread& t : workers_) t.join();
}

std::shared_ptr<CountedTileJobRunner> SharedTileJobs::runner(TileOutputs& outputs) {
  return std::make_shared<SharedRunner>(url_, outputs);
}

bool SharedTileJobs::sleep_unless_stopped(int milliseconds) {
  std::unique_lock lock(mutex_);
  wake_.wait_for(lock, std::chrono::milliseconds(milliseconds), [&] { return stop_; });
  return !stop_;
}

// One worker: claim the oldest unclaimed job, run it, write its output, in one transaction (the
// claim is its row lock). A lost store is waited out.
void SharedTileJobs::work() {
  const auto stopped = [this] {
    std::lock_guard lock(mutex_);
    return stop_;
  };
  std::unique_ptr<pg::Connection> c;
  while (!stopped()) {
    fault::hit("tile_job.before_claim", stopped);
    try {
      if (!c || !c->healthy()) {
        c = std::make_unique<pg::Connection>(url_);
        c->exec("SET application_name = 'mps tile worker'");
      }
      pg::Transaction t(*c);
      pg::Rows job = c->exec(
          "SELECT id, step, kind, input FROM tile_jobs WHERE output IS NULL AND error IS NULL "
          "ORDER BY id LIMIT 1 FOR UPDATE SKIP LOCKED");
      if (job.count() == 0) {
        t.commit();
        sleep_unless_stopped(kWorkerPollMs);
        continue;
      }
      const std::uint64_t id = job.u64(0, 0), step = job.u64(0, 1);
      // A step whose analysis is gone (its lock free): its jobs go, unrun.
      const std::string probe = std::string("SELECT pg_try_advisory_lock_shared(") + kStepLock +
                                ", " + lock_key(step) + ")";
      if (c->exec(probe.c_str()).u64(0, 0) != 0) {
        c->exec((std::string("SELECT pg_advisory_unlock_shared(") + kStepLock + ", " +
                 lock_key(step) + ")").c_str());
        c->exec("DELETE FROM tile_jobs WHERE step = $1", pg::Params().u64(step));
        c->exec("DELETE FROM tile_steps WHERE id = $1", pg::Params().u64(step));
        t.commit();
        continue;
      }
      c->exec("SET LOCAL application_name = 'mps tile worker: running'");
      fault::hit("tile_job.claimed", stopped);  // holding the claim
      const std::string input = job.bytes(0, 3);
      std::string output, error;
      try {
        const std::vector<std::uint8_t> out = run_tile_job(
            TileJobKind(job.u64(0, 2)),
            std::span(reinterpret_cast<const std::uint8_t*>(input.data()), input.size()));
        output.assign(out.begin(), out.end());
      } catch (const std::exception& e) {
        error = e.what();
      }
      if (error.empty()) {
        c->exec("UPDATE tile_jobs SET output = $1, ran_by = $2 WHERE id = $3",
                pg::Params().bytes(output).text(name_()).u64(id));
      } else {
        c->exec("UPDATE tile_jobs SET error = $1, ran_by = $2 WHERE id = $3",
                pg::Params().text(error).text(name_()).u64(id));
      }
      t.commit();
    } catch (const std::exception& e) {
      std::cerr << "mps-server: tile worker: " << e.what() << "; trying again\n";
      c.reset();
      sleep_unless_stopped(1000);
    }
  }
}

}  // namespace mps::server
