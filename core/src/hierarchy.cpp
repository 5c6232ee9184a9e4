#include "mps/hierarchy.h"

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <memory>
#include <string>
#include <utility>

#include "mps/attribute_details.h"
#include "mps/check.h"
#include "mps/error.h"
#include "normals_internal.h"
#include "parallel.h"
#include "details_internal.h"
#include "synthesis_internal.h"
#include "tiled_analysis.h"

// Full analysis (Section 4, Eqs. 4-5, for l = L .. 1) and full synthesis (Section 5, for
// l = 1 .. L). Analysis assigns every level 1..L the normals that synthesis will compute for it
// (covariance normals oriented by n(q), Section 5) before that level's surface is used, so
// synthesis rebuilds exactly the surfaces the details were extracted on.

namespace mps {

std::size_t Hierarchy::point_count(int level) const {
  if (level < 0 || level >= level_count()) {
    throw InvalidInput("level " + std::to_string(level) + " out of range (the hierarchy has " +
                       std::to_string(level_count()) + " levels)");
  }
  return level == 0 ? base.size() : details[static_cast<std::size_t>(level)].size();
}

std::size_t Hierarchy::structure_bytes() const {
  std::size_t bytes = base.size() * 3 * sizeof(float) * (base.has_normals() ? 2 : 1);
  for (const DetailLevel& d : details) bytes += d.bytes();
  return bytes;
}

namespace {

// What analysis hands on to be stored: each detail level as long as its level, every base vertex
// in the coarser level, every position finite. Checked always (MPS_CHECK): a hierarchy that broke
// one would be stored and fail every later read, far from the cause.
void check_analysed(const Hierarchy& hierarchy, const std::vector<PointSet>& levels) {
  MPS_CHECK(hierarchy.details.size() == levels.size(), "one detail level per level");
  for (std::size_t l = 0; l < levels.size(); ++l) {
    for (const Vec3& p : levels[l].positions) {
      MPS_CHECK(p.allFinite(), "level " + std::to_string(l) + " has a non-finite point");
    }
    if (l == 0) continue;
    const DetailLevel& details = hierarchy.details[l];
    MPS_CHECK(details.size() == levels[l].size(),
              "level " + std::to_string(l) + ": " + std::to_string(details.size()) +
                  " details for " + std::to_string(levels[l].size()) + " points");
    const std::size_t coarse = levels[l - 1].size();
    for (const auto& t : details.triangles) {
      MPS_CHECK(t[0] < coarse && t[1] < coarse && t[2] < coarse,
                "level " + std::to_string(l) + ": a base vertex beyond the coarser level");
    }
  }
}

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

void report(const ProgressCallback& progress, const std::string& stage, int level,
            double fraction, std::size_t tiles_done = 0, std::size_t tiles = 0) {
  if (progress &&
      !progress({stage, level, std::clamp(fraction, 0.0, 1.0), tiles_done, tiles})) {
    throw Cancelled();
  }
}

std::string short_number(double v) {
  char text[32];
  std::snprintf(text, sizeof text, "%.6g", v);
  return text;
}

std::string point_text(const std::vector<Vec3>& positions, std::size_t i) {
  const Vec3& p = positions[i];
  return "point " + std::to_string(i) + " at (" + short_number(p.x()) + ", " +
         short_number(p.y()) + ", " + short_number(p.z()) + ")";
}

/// Largest coordinate magnitude an input may have: the analysis squares distances and sums them
/// over neighbourhoods, which overflow past about 1e150 (a sphere scaled by 1e300 read as "all
/// points coincide").
constexpr Scalar kMaxInputCoordinate = 1e100;

/// A point far outside the rest, when there is one: its index, or SIZE_MAX. Far: over a million
/// times the points' median distance from their coordinate-wise median.
std::size_t far_outlier(const std::vector<Vec3>& positions) {
  const std::size_t n = positions.size();
  Vec3 median;
  std::vector<Scalar> values(n);
  for (int c = 0; c < 3; ++c) {
    for (std::size_t i = 0; i < n; ++i) values[i] = positions[i][c];
    std::nth_element(values.begin(), values.begin() + std::ptrdiff_t(n / 2), values.end());
    median[c] = values[n / 2];
  }
  std::size_t farthest = 0;
  for (std::size_t i = 0; i < n; ++i) {
    values[i] = (positions[i] - median).norm();
    if (values[i] > values[farthest]) farthest = i;
  }
  const Scalar largest = values[farthest];
  std::nth_element(values.begin(), values.begin() + std::ptrdiff_t(n / 2), values.end());
  const Scalar typical = values[n / 2];
  return typical > 0 && largest > 1e6 * typical ? farthest : SIZE_MAX;
}

/// Collinear or coincident inputs have no surface: no normal, no base triangle. Coplanar ones are
/// fine (a flat surface). The messages tell these apart from coordinates too large to compute
/// with and from one point far outside the rest, which look the same to the covariance.
void check_spans_a_surface(const std::vector<Vec3>& positions) {
  std::size_t largest = 0;
  for (std::size_t i = 0; i < positions.size(); ++i) {
    if (positions[i].lpNorm<Eigen::Infinity>() >
        positions[largest].lpNorm<Eigen::Infinity>()) {
      largest = i;
    }
  }
  if (!positions.empty() && positions[largest].lpNorm<Eigen::Infinity>() > kMaxInputCoordinate) {
    throw InvalidInput("input: " + point_text(positions, largest) +
                       " has coordinates too large to compute with (beyond " +
                       short_number(kMaxInputCoordinate) +
                       " their squared distances overflow); scale the model down");
  }
  Vec3 mean = Vec3::Zero();
  for (const Vec3& p : positions) mean += p;
  mean /= Scalar(positions.size());
  Mat3 cov = Mat3::Zero();
  for (const Vec3& p : positions) cov.noalias() += (p - mean) * (p - mean).transpose();
  Eigen::SelfAdjointEigenSolver<Mat3> eig(cov, Eigen::EigenvaluesOnly);
  const Vec3 lambda = eig.eigenvalues();  // ascending
  if (!(lambda(2) > 0)) throw InvalidInput("input: all points coincide");
  if (!(lambda(1) > 1e-12 * lambda(2))) {
    if (const std::size_t far = far_outlier(positions); far != SIZE_MAX) {
      throw InvalidInput("input: " + point_text(positions, far) +
                         " lies far outside the rest (over a million times their median "
                         "distance from their centre): the coordinates span too many orders of "
                         "magnitude to find a surface; remove the outlier");
    }
    throw InvalidInput("input: the points are collinear (they span no surface)");
  }
}

std::size_t float_bytes(const PointSet& points) {
  return points.size() * 3 * sizeof(float) * (points.has_normals() ? 2 : 1);
}

}  // namespace

AnalysisOptions paper_analysis_options() {
  AnalysisOptions o;
  o.coarsening.min_reduction = 0;
  o.coarsening.clustering.refine_only_where_input_holds = false;
  o.coarsening.clustering.boundary_gap = 0;
  o.coarsening.clustering.split_incoherent = false;
  o.details.exhaustive_candidates = 0;
  o.details.wide_neighbourhood_k = 0;
  o.details.fallbacks = false;
  o.details.correction_tolerance = -1;
  o.mls.intersection_fallback.enabled = false;
  return o;
}

std::size_t automatic_coarsest_points(std::size_t input_points, const AutomaticDepth& rule) {
  return input_points > rule.large_input_points
             ? input_points / std::max<std::size_t>(1, rule.large_input_divisor)
             : rule.coarsest_points;
}

AnalysisResult analyze(const PointSet& input, const AnalysisOptions& options,
                       const ProgressCallback& progress) {
  const Clock::time_point start = Clock::now();
  const std::size_t min_points = std::max<std::size_t>(options.mls.k, 16);
  validate_point_set(input, min_points, "input");
  check_spans_a_surface(input.positions);
  if (options.levels < 0 || options.levels > 32) {
    throw InvalidInput("analysis: levels must be in 1..32 (0: automatic), got " +
                       std::to_string(options.levels));
  }
  if (options.levels > 0 && options.coarsest_points > 0) {
    throw InvalidInput("analysis: set the number of levels or the coarsest level's size, not both");
  }
  if (options.max_levels < 1) throw InvalidInput("analysis: max_levels must be at least 1");
  const detail::ScopedThreads threads(options.threads);

  AnalysisResult result;
  AnalysisStats& stats = result.stats;
  stats.input_points = input.size();
  stats.input_bytes = float_bytes(input);

  // Progress fractions: normals 0.1 (when estimated), coarsening 0.4, details 0.5, the
  // coarsening and detail shares spread by points (about 4/3 of the input in all).
  const bool estimate = !input.has_normals();
  const double normals_share = estimate ? 0.1 : 0.0;
  const double coarsen_share = 0.4;
  const double details_share = 1.0 - normals_share - coarsen_share;
  const double total_points = 4.0 / 3.0 * double(input.size());
  // Progress::level: for "normals" and "coarsen", the number of levels built so far; for
  // "details", the level whose details are extracted (0 = coarsest).
  report(progress, "normals", 0, 0);

  // Levels, finest first while they are built.
  std::vector<PointSet> fine_first;
  fine_first.push_back(input);
  // The estimate's covariance normals before orientation: with the same k they are the input
  // level's final normals up to sign (Section 5's normals of the finest level), so that stage
  // needs no kd-tree of its own.
  std::vector<Vec3> input_raw_normals;
  {
    const Clock::time_point t = Clock::now();
    if (estimate) {
      // Reusable when the estimate's fit is the one synthesis runs for the finest level
      // (covariance_normals with k = mls.k and its default kernel).
      const bool reusable = options.normal_estimation.k == options.mls.k &&
                            options.normal_estimation.support_fraction ==
                                NormalEstimationOptions{}.support_fraction;
      detail::estimate_normals(fine_first.back(), options.normal_estimation,
                               reusable ? &input_raw_normals : nullptr);
    } else {
      normalize_normals(fine_first.back());
    }
    add_stage(stats.stages, "normals", seconds_since(t));
  }

  // Eq. 4: P^{l-1} = Lambda(Phi(P^l)), down to the requested depth.
  const bool requested = options.levels > 0;
  const std::size_t target =
      options.coarsest_points > 0 ? options.coarsest_points
                                 : automatic_coarsest_points(input.size(), options.automatic);
  const auto more = [&] {
    if (requested) return static_cast<int>(fine_first.size()) < options.levels;
    // At least one coarser level, where the input has the points for it: a hierarchy of the
    // input alone would stream and edit nothing.
    return (fine_first.size() < 2 || fine_first.back().size() > target) &&
           static_cast<int>(fine_first.size()) < options.max_levels;
  };
  const auto count = [](std::size_t v) { return std::to_string(v); };
  std::vector<std::size_t> failing_neighbourhoods{0};
  // Tiles (tiling.h): each level's, finest first like fine_first.
  const std::size_t tile_points = options.tiling.tile_points;
  const bool tiled = tile_points > 0 && input.size() > tile_points;
  std::vector<detail::TileCut> cuts;
  if (tiled) {
    result.stats.tiles.root = root_cube(input.positions);
    result.stats.tiles.tile_points = tile_points;
    cuts.push_back(detail::finest_tiles(input.positions, result.stats.tiles.root, tile_points));
  }
  double coarsened = 0;
  while (more()) {
    report(progress, "coarsen", static_cast<int>(fine_first.size()),
           normals_share + coarsen_share * std::min(1.0, coarsened / total_points));
    const Clock::time_point t = Clock::now();
    PointSet coarse;
    std::size_t failing = 0;
    if (tiled) {
      const int built = static_cast<int>(fine_first.size());
      const double at = normals_share + coarsen_share * std::min(1.0, coarsened / total_points);
      const double share = coarsen_share * double(fine_first.back().size()) / total_points;
      detail::TiledCoarsening step = detail::tiled_coarsen(
          fine_first.back(), cuts.back(), options.coarsening, options.tiling, tile_points,
          [&](std::size_t done, std::size_t total) {
            report(progress, "coarsen", built, at + share * double(done) / double(total), done,
                   total);
          });
      coarse = std::move(step.coarse);
      failing = step.failing_after_refinement;
      cuts.push_back(std::move(step.tiles));
    } else {
      CoarseningResult step = coarsen(fine_first.back(), options.coarsening);
      PointAttributes means = cluster_attribute_means(fine_first.back().attributes, step.coarse);
      coarse = std::move(step.coarse.centroids);
      coarse.attributes = std::move(means);
      failing = step.coarse.failing_after_refinement;
    }
    add_stage(stats.stages, "coarsen", seconds_since(t));
    coarsened += double(fine_first.back().size());
    const std::size_t fine_size = fine_first.back().size();
    std::string stop;
    if (coarse.size() < options.min_level_points) {
      stop = "coarsening the " + count(fine_size) + "-point level gives " + count(coarse.size()) +
             " points, fewer than the minimum of " + count(options.min_level_points);
    } else if (!(Scalar(fine_size) >= options.min_level_reduction * Scalar(coarse.size()))) {
      stop = "the " + count(fine_size) + "-point level cannot be coarsened further (its clusters keep " +
             count(coarse.size()) + " points)";
    }
    if (!stop.empty()) {
      if (requested) {
        throw InvalidInput("analysis: " + std::to_string(options.levels) + " levels requested, but " +
                           stop + " (level " + std::to_string(fine_first.size() + 1) + " of " +
                           std::to_string(options.levels) + ")");
      }
      stats.depth = "stopped before the target of " + count(target) + " points: " + stop;
      break;
    }
    failing_neighbourhoods.push_back(failing);
    fine_first.push_back(std::move(coarse));
  }
  if (tiled) cuts.resize(fine_first.size());  // a refused last coarsening made no level
  if (stats.depth.empty()) {
    stats.depth = requested ? std::to_string(options.levels) + " levels, as requested"
                  : fine_first.back().size() <= target
                          ? "coarsest level of " + count(fine_first.back().size()) +
                                " points, at most the target of " + count(target)
                          : "stopped at the cap of " + std::to_string(options.max_levels) + " levels";
  }
  std::vector<PointSet>& levels = result.levels;
  levels.assign(std::make_move_iterator(fine_first.rbegin()),
                std::make_move_iterator(fine_first.rend()));
  fine_first.clear();
  const int level_count = static_cast<int>(levels.size());

  Hierarchy& hierarchy = result.hierarchy;
  hierarchy.scaling = options.details.scaling;
  hierarchy.mls = options.mls;
  hierarchy.normal_k = options.mls.k;
  hierarchy.details.resize(static_cast<std::size_t>(level_count));
  stats.levels.resize(static_cast<std::size_t>(level_count));
  stats.levels[0] = {0, levels[0].size(), {}, failing_neighbourhoods.back()};

  // Eq. 5 for l = 1 .. L, coarse to fine, each on the final normals of level l - 1.
  double extracted = 0;
  // The kd-tree of level l - 1, built for its normals and reused by its MLS surface (and the
  // mean k-neighbourhood radius that covariance_normals recorded in it).
  std::shared_ptr<const KnnIndex> previous_index;
  // Level l - 1 as fast synthesis rebuilds it, and its kd-tree.
  const bool fast_chain = options.details.store_delta_tilde;
  PointSet fast_previous;
  std::shared_ptr<const KnnIndex> fast_index;
  for (int l = 1; l < level_count; ++l) {
    const std::size_t ul = static_cast<std::size_t>(l);
    report(progress, "details", l,
           normals_share + coarsen_share + details_share * extracted / total_points);
    Clock::time_point t = Clock::now();
    DetailExtraction extraction;
    if (tiled) {
      // Tiles of level l and l - 1 (cuts is finest first).
      const detail::TileCut& fine_tiles = cuts[std::size_t(level_count - 1 - l)];
      const detail::TileCut& coarse_tiles = cuts[std::size_t(level_count - l)];
      const double at = normals_share + coarsen_share + details_share * extracted / total_points;
      const double share = details_share * double(levels[ul].size()) / total_points;
      extraction = detail::tiled_extract_details(
          levels[ul].positions, fine_tiles, levels[ul - 1], coarse_tiles,
          fast_chain && l > 1 ? &fast_previous : nullptr, options.mls, options.details,
          options.tiling, result.stats.tiles, [&](std::size_t done, std::size_t total) {
            report(progress, "details", l, at + share * double(done) / double(total), done,
                   total);
          });
      if (fast_chain && l < level_count - 1) {
        fast_previous.positions = std::move(extraction.fast_synthesized);
        detail::tiled_normals(fast_previous, extraction.fast_projected_normals, fine_tiles,
                              hierarchy.normal_k, options.tiling, result.stats.tiles);
      }
    } else {
      const MlsSurface coarse =
          previous_index ? MlsSurface(levels[ul - 1], std::move(previous_index), options.mls)
                         : MlsSurface(levels[ul - 1], options.mls);
      previous_index = nullptr;
      // The fast variant is checked over the coarser level as it rebuilds it (level 0 is the
      // same for both variants).
      std::unique_ptr<MlsSurface> fast_surface;
      if (fast_chain && l > 1) {
        fast_surface =
            std::make_unique<MlsSurface>(fast_previous, std::move(fast_index), options.mls);
      }
      fast_index = nullptr;
      extraction = detail::extract_details(levels[ul].positions, coarse,
                                           fast_surface ? *fast_surface : coarse, options.details);
      fast_surface = nullptr;  // it references fast_previous
      if (fast_chain && l < level_count - 1) {
        // The kd-tree references the positions where they stay, in fast_previous.
        fast_previous.positions = std::move(extraction.fast_synthesized);
        fast_index = detail::synthesized_normals(fast_previous, extraction.fast_projected_normals,
                                                 hierarchy.normal_k);
      }
    }
    add_stage(stats.stages, "details", seconds_since(t));
    stats.levels[ul] = {l, levels[ul].size(), extraction.counts,
                        failing_neighbourhoods[std::size_t(level_count - 1 - l)]};
    // An inner level is ours to choose: it becomes what synthesis rebuilds, bit for bit (p, to
    // within the correction tolerance), so the finer details are taken over the very surface
    // synthesis will see.
    if (l < level_count - 1) levels[ul].positions = std::move(extraction.synthesized);
    hierarchy.details[ul] = std::move(extraction.details);
    hierarchy.details[ul].attribute_residuals = attribute_residuals(
        levels[ul - 1].attributes, levels[ul].attributes, hierarchy.details[ul]);

    // Section 5's normals of a synthesized level, so that the next level's details are taken
    // over the surface synthesis will rebuild.
    t = Clock::now();
    if (l == level_count - 1 && !input_raw_normals.empty()) {
      levels[ul].normals =
          detail::orient_raw_normals(input_raw_normals, extraction.projected_normals);
      input_raw_normals = {};
    } else if (l == level_count - 1 && !options.synthesize_input_normals) {
      // The input's own (normalized) normals stay: nothing is built on the finest level.
    } else if (tiled) {
      // The same normals, tile by tile.
      detail::tiled_normals(levels[ul], extraction.projected_normals,
                            cuts[std::size_t(level_count - 1 - l)], hierarchy.normal_k,
                            options.tiling, result.stats.tiles);
    } else {
      // The very computation synthesis runs for this level.
      previous_index =
          detail::synthesized_normals(levels[ul], extraction.projected_normals, hierarchy.normal_k);
    }
    add_stage(stats.stages, "level normals", seconds_since(t));
    extracted += double(levels[ul].size());
  }
  hierarchy.base = levels[0];
  check_analysed(hierarchy, levels);
  if (tiled) {
    for (int l = 0; l < level_count; ++l) {
      result.stats.tiles.levels.push_back(detail::summarize_tiles(
          cuts[std::size_t(level_count - 1 - l)], levels[std::size_t(l)].positions));
    }
  }

  stats.structure_bytes = hierarchy.structure_bytes();
  stats.total_seconds = seconds_since(start);
  report(progress, "done", level_count - 1, 1);
  return result;
}

std::vector<PointSet> synthesize_levels(const Hierarchy& hierarchy, int start_level,
                                        const PointSet& start_points,
                                        const SynthesisOptions& options, int last_level,
                                        const LevelCallback& on_level, SynthesisStats* stats) {
  const Clock::time_point start = Clock::now();
  const int finest = hierarchy.finest_level();
  if (start_level < 0 || start_level > finest) {
    throw InvalidInput("synthesis: start level " + std::to_string(start_level) +
                       " out of range 0.." + std::to_string(finest));
  }
  const int last = last_level < 0 ? finest : last_level;
  if (last > finest || last < start_level) {
    throw InvalidInput("synthesis: last level " + std::to_string(last_level) +
                       " out of range " + std::to_string(start_level) + ".." +
                       std::to_string(finest));
  }
  if (start_points.size() != hierarchy.point_count(start_level)) {
    throw InvalidInput("synthesis: level " + std::to_string(start_level) + " has " +
                       std::to_string(hierarchy.point_count(start_level)) + " points, got " +
                       std::to_string(start_points.size()));
  }
  if (!start_points.has_normals()) {
    throw InvalidInput("synthesis: the start level needs normals");
  }
  validate_point_set(start_points, 1, "synthesis start level");
  for (const Scalar f : options.band_factors) {
    if (!std::isfinite(f)) throw InvalidInput("synthesis: non-finite band factor");
  }
  const detail::ScopedThreads threads(options.threads);

  std::vector<PointSet> out;
  // Reserved, so that `current` and the positions `current_index` references stay in place.
  out.reserve(static_cast<std::size_t>(last - start_level));
  const PointSet* current = &start_points;
  // The kd-tree of the last synthesized level, built for its normals and reused by its MLS.
  std::shared_ptr<const KnnIndex> current_index;
  std::vector<Vec3> normals_q;
  for (int l = start_level + 1; l <= last; ++l) {
    const Clock::time_point t = Clock::now();
    const std::size_t band = static_cast<std::size_t>(l - 1);
    LevelSynthesisOptions level_options;
    level_options.variant = options.variant;
    level_options.band_factor = band < options.band_factors.size() ? options.band_factors[band] : 1;
    level_options.scaling = hierarchy.scaling;
    level_options.normal_k = hierarchy.normal_k;
    PointSet& level = out.emplace_back();
    std::size_t failures = 0;
    {
      const MlsSurface coarse = current_index
                                    ? MlsSurface(*current, std::move(current_index), hierarchy.mls)
                                    : MlsSurface(*current, hierarchy.mls);
      current_index = nullptr;
      failures = detail::synthesize_positions(coarse, hierarchy.details[static_cast<std::size_t>(l)],
                                              level_options, level.positions, nullptr, normals_q);
    }
    level.attributes = synthesize_attributes(
        current->attributes, hierarchy.details[static_cast<std::size_t>(l)],
        options.scale_attributes ? level_options.band_factor : 1);
    current_index = detail::synthesized_normals(level, normals_q, level_options.normal_k);
    current = &level;
    if (stats) {
      stats->points += current->size();
      stats->intersection_failures += failures;
      add_stage(stats->stages, "synthesize level " + std::to_string(l), seconds_since(t));
    }
    if (on_level && !on_level(l, *current)) break;
  }
  if (stats) stats->total_seconds += seconds_since(start);
  return out;
}

std::vector<PointSet> synthesize(const Hierarchy& hierarchy, const SynthesisOptions& options,
                                 int last_level, SynthesisStats* stats) {
  if (hierarchy.level_count() < 1) throw InvalidInput("synthesis: empty hierarchy");
  std::vector<PointSet> levels;
  levels.push_back(hierarchy.base);
  if (stats) stats->points += hierarchy.base.size();
  std::vector<PointSet> finer =
      synthesize_levels(hierarchy, 0, hierarchy.base, options, last_level, {}, stats);
  for (PointSet& p : finer) levels.push_back(std::move(p));
  return levels;
}

}  // namespace mps
