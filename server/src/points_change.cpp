#include "points_change.h"

#include <algorithm>
#include <chrono>
#include <memory>
#include <utility>

#include "fault_points.h"
#include "logic.h"
#include "mps/error.h"
#include "mps/hierarchy.h"
#include "mps/wire/convert.h"
#include "tile_outputs.h"

namespace mps::server {
namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

Vec3 vec_of(const v1::Vector3& v) { return Vec3(v.x(), v.y(), v.z()); }

// ABORTED unless `expected` is 0 or the current version (as Edit's test-and-set).
void check_expected(const std::string& id, std::uint64_t expected, std::uint64_t current) {
  if (expected == 0 || expected == current) return;
  throw ServiceError(grpc::StatusCode::ABORTED,
                     "expected version " + std::to_string(expected) + " of '" + id +
                         "', but the current version is " + std::to_string(current),
                     error_info(v1::ErrorInfo::VERSION_MISMATCH, id, current));
}

// The analysis of the new point set, as a version whose finest level is `points` exactly: every
// level as the analysis made it is given to the model (the anchor is the finest level), rather
// than the finest synthesized again, which reproduces it only to ~1e-9 of the model's size.
AnalysisOutcome analyse_exactly(const PointSet& points, const v1::AnalysisOptions& options,
                                const ProgressCallback& progress,
                                const std::shared_ptr<CountedTileJobRunner>& runner) {
  AnalysisOptions core_options = wire::analysis_options(options);
  // The tiles the change did not touch give the jobs of the last analysis again, whose outputs
  // are taken instead of computed (tile_outputs.h).
  core_options.tiling.runner = runner;
  SynthesisOptions synthesis;
  synthesis.variant = wire::synthesis_variant(options.variant());
  synthesis.lazy_normals = true;
  const auto start = Clock::now();
  AnalysisResult result = analyze(points, core_options, progress);
  const auto build = Clock::now();
  auto hierarchy = std::make_shared<const Hierarchy>(std::move(result.hierarchy));
  AnalysisOutcome out;
  out.model = std::make_shared<const Model>(
      Model::restored(std::move(hierarchy), synthesis, std::move(result.levels)));
  out.stats = std::move(result.stats);
  out.stats.tiles.jobs = runner->jobs();
  out.stats.tiles.jobs_reused = runner->reused();
  out.stats.stages.push_back({"build version", seconds_since(build)});
  out.stats.total_seconds = seconds_since(start);
  return out;
}

}  // namespace

v1::AnalysisOptions reanalysis_options(const Model& model,
                                       const std::optional<AnalysisStats>& stats,
                                       std::uint64_t default_tile_points) {
  const Hierarchy& hierarchy = model.hierarchy();
  v1::AnalysisOptions options;
  options.set_mls_k(std::uint32_t(hierarchy.mls.k));
  options.set_scaling(wire::to_proto(hierarchy.scaling));
  options.set_variant(wire::to_proto(model.synthesis_options().variant));
  const std::uint64_t tiles = stats ? stats->tiles.tile_points : 0;
  options.set_tile_points(tiles != 0 ? tiles : default_tile_points);
  return options;
}

std::size_t fewest_points_after_change(const Model& model) {
  return std::max<std::size_t>(16, model.hierarchy().mls.k);
}

EraseRegion erase_region_of(const v1::ErasePointsRequest& request) {
  EraseRegion region;
  if (request.has_box()) {
    if (!request.box().has_min() || !request.box().has_max()) {
      throw InvalidInput("the erase box needs both min and max");
    }
    region.box = {vec_of(request.box().min()), vec_of(request.box().max())};
  } else if (request.has_sphere()) {
    if (!request.sphere().has_center()) throw InvalidInput("the erase sphere needs a centre");
    region.shape = EraseRegion::Shape::kSphere;
    region.center = vec_of(request.sphere().center());
    region.radius = request.sphere().radius();
  } else {
    throw InvalidInput("an erase needs a region: a box or a sphere");
  }
  check_erase_region(region, "the erase region");
  return region;
}

void apply_points_change(Registry& registry, const PointsChange& change,
                         v1::PointsChangeResponse* out) {
  const auto start = Clock::now();
  const auto give_up = [&] {
    return (change.cancelled && change.cancelled()) || registry.shutting_down();
  };
  auto writer_lock = registry.lock_writer(change.id);
  // With a shared store, one replica at a time re-analyses a hierarchy (as Analyze).
  std::unique_ptr<AnalysisClaim> claim = registry.claim_analysis(change.id, give_up);
  if (!claim) throw Cancelled();
  const Snapshot snapshot = registry.snapshot(change.id);  // FAILED_PRECONDITION before analysis
  check_expected(change.id, change.expected_version, snapshot.version);
  const Model& model = *snapshot.model;
  out->set_id(change.id);
  PointSet points = change.make(model.level(model.level_count() - 1), out);
  out->set_finest_points(points.size());
  if (out->points_added() == 0 && out->points_removed() == 0) {
    out->set_version(snapshot.version);  // nothing changes: no version
    claim->finish("done");
    return;
  }
  const std::size_t fewest = fewest_points_after_change(model);
  if (points.size() < fewest) {
    throw ServiceError(grpc::StatusCode::FAILED_PRECONDITION,
                       change.what + " would leave " + std::to_string(points.size()) +
                           " points; a hierarchy needs at least " + std::to_string(fewest) +
                           " (delete it instead); the hierarchy is unchanged");
  }
  const v1::AnalysisOptions options = reanalysis_options(
      model, registry.view(change.id).analysis, registry.limits().tile_points);
  MemoryBudget::Reservation work = registry.budget().reserve(
      estimated_analysis_bytes(points, options.tile_points(), registry.limits().tile_threads),
      "the re-analysis of " + change.what);
  MemoryBudget::Reservation held = registry.budget().reserve(
      estimated_model_bytes(points), "the new version of " + change.what);
  const ProgressCallback progress = [&](const Progress&) {
    fault::hit("change.progress", give_up);
    return !give_up();
  };
  AnalysisOutcome outcome = analyse_exactly(points, options, progress, registry.tile_runner());
  work.release();
  outcome.stats.points_added = out->points_added();
  outcome.stats.points_removed = out->points_removed();
  const std::string name = registry.replica_name();
  for (auto& level : outcome.stats.tiles.levels) {
    for (LevelTile& tile : level) {
      if (tile.analysed_by.empty()) tile.analysed_by = name;  // run here, not by another replica
    }
  }
  fault::hit("change.before_install", give_up);
  if (give_up()) throw Cancelled();
  out->set_version(registry.install(change.id, snapshot.version, outcome.model, outcome.stats,
                                    std::move(held)));
  claim->finish("done");
  wire::to_proto(outcome.stats, out->mutable_analysis());
  out->mutable_analysis()->set_id(change.id);
  out->mutable_analysis()->set_version(out->version());
  wire::to_proto(seconds_since(start), out->mutable_duration());
}

}  // namespace mps::server
