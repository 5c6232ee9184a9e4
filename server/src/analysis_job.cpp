#include "analysis_job.h"

#include <chrono>
#include <memory>
#include <utility>

#include "fault_points.h"
#include "logic.h"
#include "mps/error.h"
#include "mps/wire/convert.h"
#include "tile_outputs.h"

namespace mps::server {
namespace {

using Clock = std::chrono::steady_clock;

// How an analysis that threw ended, for the store's record of its claim.
std::string analysis_outcome(std::exception_ptr error) {
  try {
    std::rethrow_exception(std::move(error));
  } catch (const Cancelled&) {
    return "cancelled";
  } catch (const std::exception& e) {
    return std::string("failed: ") + e.what();
  } catch (...) {
    return "failed";
  }
}

// The job's work proper; throws Cancelled once the call abandoned it or the server shuts down.
void analyse_and_install(Registry& registry, const std::string& id,
                         const v1::AnalysisOptions& options, AnalysisJob& job,
                         std::unique_ptr<AnalysisClaim>& claim) {
  auto writer_lock = registry.lock_writer(id);
  const auto give_up = [&] { return job.stop.load() || registry.shutting_down(); };
  if (give_up()) throw Cancelled();
  // With a shared store, one replica at a time analyses a hierarchy: wait for the claim (held by
  // a live replica's connection only), then read the version to analyse.
  claim = registry.claim_analysis(id, give_up);
  if (!claim) throw Cancelled();
  const EntryView view = registry.view(id);
  const std::size_t points = view.input->size();
  const std::size_t tile_points =
      options.tile_points() != 0 ? options.tile_points() : registry.limits().tile_points;
  MemoryBudget::Reservation work = registry.budget().reserve(
      estimated_analysis_bytes(*view.input, tile_points, registry.limits().tile_threads),
      "an analysis of " + std::to_string(points) + " points");
  MemoryBudget::Reservation model =
      registry.budget().reserve(estimated_model_bytes(*view.input),
                                "the hierarchy of " + std::to_string(points) + " points");
  fault::hit("analysis.reserved", give_up);
  const ProgressCallback progress = [&](const Progress& p) {
    if (give_up()) return false;
    {
      std::lock_guard lock(job.mutex);
      job.progress = p;
      job.fresh = true;
      job.changed.notify_all();
    }
    fault::hit("analysis.progress", give_up);
    return !give_up();
  };
  v1::AnalysisOptions effective = options;
  effective.set_tile_points(tile_points);
  const auto runner = registry.tile_runner();
  AnalysisOutcome outcome = run_analysis(*view.input, effective, progress, runner);
  outcome.stats.tiles.jobs = runner->jobs();
  outcome.stats.tiles.jobs_reused = runner->reused();
  work.release();
  const std::string name = registry.replica_name();
  for (auto& level : outcome.stats.tiles.levels) {
    for (LevelTile& tile : level) {
      if (tile.analysed_by.empty()) tile.analysed_by = name;  // run here, not by another replica
    }
  }
  std::lock_guard lock(job.mutex);
  if (job.abandoned) throw Cancelled();
  job.version = registry.install(id, view.snapshot.version, outcome.model, outcome.stats,
                                 std::move(model));
  job.stats = std::move(outcome.stats);
  claim->finish("done");
}

void write_progress(const Progress& p, grpc::ServerWriter<v1::AnalyzeResponse>* writer) {
  v1::AnalyzeResponse message;
  v1::AnalyzeProgress* out = message.mutable_progress();
  out->set_stage(p.stage);
  out->set_level(p.level);
  out->set_fraction(p.fraction);
  out->set_tiles_done(p.tiles_done);
  out->set_tiles(p.tiles);
  writer->Write(message);
}

}  // namespace

void run_analysis_job(Registry& registry, const std::string& id,
                      const v1::AnalysisOptions& options, AnalysisJob& job) {
  std::unique_ptr<AnalysisClaim> claim;
  try {
    analyse_and_install(registry, id, options, job, claim);
  } catch (...) {
    if (claim) claim->finish(analysis_outcome(std::current_exception()));
    std::lock_guard lock(job.mutex);
    job.error = std::current_exception();
  }
  {
    std::lock_guard lock(job.mutex);
    job.done = true;
  }
  job.changed.notify_all();
}

grpc::Status relay_analysis(AnalysisJob& job, const Registry& registry,
                            grpc::ServerContext* context, const std::string& id,
                            grpc::ServerWriter<v1::AnalyzeResponse>* writer) {
  auto last_write = Clock::now() - std::chrono::seconds(1);
  std::string last_stage;
  std::unique_lock lock(job.mutex);
  for (;;) {
    job.changed.wait_for(lock, std::chrono::milliseconds(20));
    if (job.done) break;
    const bool shutting_down = registry.shutting_down();
    if (context->IsCancelled() || shutting_down) {
      job.abandoned = true;
      job.stop.store(true);
      return grpc::Status(grpc::StatusCode::CANCELLED,
                          shutting_down ? "the server is shutting down"
                                        : "the analysis was cancelled by the client");
    }
    if (!job.fresh) continue;
    job.fresh = false;
    const Progress p = *job.progress;
    const auto now = Clock::now();
    if (p.stage == last_stage && now - last_write < std::chrono::milliseconds(50)) continue;
    last_stage = p.stage;
    last_write = now;
    lock.unlock();
    write_progress(p, writer);
    lock.lock();
  }
  if (job.error) std::rethrow_exception(job.error);
  v1::AnalyzeResponse message;
  v1::AnalysisSummary* summary = message.mutable_summary();
  wire::to_proto(job.stats, summary);
  summary->set_id(id);
  summary->set_version(job.version);
  lock.unlock();
  writer->Write(message);
  return grpc::Status::OK;
}

}  // namespace mps::server
