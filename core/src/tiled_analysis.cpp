// The steps of a tiled analysis, tile after tile (tiled_analysis.h). Each tile's computation
// reads only its context: its own points and its neighbours' within a halo, in the level's index
// order. Its result is therefore a function of the level and the tile alone, whatever the order
// the tiles run in or the thread count.

#include "tiled_analysis.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>

#include "details_internal.h"
#include "mps/error.h"
#include "mps/tile_jobs.h"
#include "tile_job_format.h"
#include "mps/knn.h"
#include "normals_internal.h"
#include "synthesis_internal.h"

namespace mps::detail {

BoundingBox bounds_of(const std::vector<Vec3>& positions, const std::vector<Index>& which) {
  BoundingBox box;
  if (which.empty()) return box;
  box.min = box.max = positions[which[0]];
  for (const Index i : which) {
    box.min = box.min.cwiseMin(positions[i]);
    box.max = box.max.cwiseMax(positions[i]);
  }
  return box;
}

namespace {

BoundingBox expanded(const BoundingBox& box, Scalar by) {
  return {box.min - Vec3::Constant(by), box.max + Vec3::Constant(by)};
}

bool intersects(const BoundingBox& a, const BoundingBox& b) {
  return (a.min.array() <= b.max.array()).all() && (b.min.array() <= a.max.array()).all();
}

bool contains(const BoundingBox& box, const Vec3& p) {
  return (box.min.array() <= p.array()).all() && (p.array() <= box.max.array()).all();
}

/// The ball about `center` of radius `radius` lies strictly inside `box`: every point of the level
/// within it is in a context cut by the box.
bool ball_inside(const BoundingBox& box, const Vec3& center, Scalar radius) {
  return std::isfinite(radius) && ((center.array() - radius) > box.min.array()).all() &&
         ((center.array() + radius) < box.max.array()).all();
}

std::vector<BoundingBox> tile_bounds(const TileCut& tiles, const std::vector<Vec3>& positions) {
  std::vector<BoundingBox> out(tiles.size());
  for (std::size_t t = 0; t < tiles.size(); ++t) out[t] = bounds_of(positions, tiles[t].points);
  return out;
}

/// The points of the level inside `box`, ascending: a context keeps the level's order, so that
/// its k-neighbourhoods break ties as the whole level's do.
std::vector<Index> context(const TileCut& tiles, const std::vector<BoundingBox>& bounds,
                           const std::vector<Vec3>& positions, const BoundingBox& box) {
  std::vector<Index> out;
  for (std::size_t t = 0; t < tiles.size(); ++t) {
    if (tiles[t].points.empty() || !intersects(bounds[t], box)) continue;
    for (const Index i : tiles[t].points) {
      if (contains(box, positions[i])) out.push_back(i);
    }
  }
  std::sort(out.begin(), out.end());
  return out;
}

/// `box` grown to whole cells of the grid of side `cell` (faces at its multiples; 0: `box`). A
/// context cut by it changes only when a point in it does, or when its box crosses a face: not
/// when the tile's spacing moves its halo by a little (issue 27).
BoundingBox snapped(const BoundingBox& box, Scalar cell) {
  if (!(cell > 0)) return box;
  const Vec3 lo = (box.min / cell).array().floor();
  const Vec3 hi = (box.max / cell).array().floor();
  return {lo * cell, (hi + Vec3::Ones()) * cell};
}

/// Appends row `i` of each channel of `from` to the same channel of `to` (same layout).
void append_attribute_rows(const PointAttributes& from, const std::vector<Index>& rows,
                           PointAttributes& to) {
  for (std::size_t k = 0; k < from.size(); ++k) {
    const std::size_t m = std::size_t(from[k].components);
    for (const Index i : rows) {
      const auto first = from[k].values.begin() + std::ptrdiff_t(std::size_t(i) * m);
      to[k].values.insert(to[k].values.end(), first, first + std::ptrdiff_t(m));
    }
  }
}

/// positions[which] and normals[which], without the attributes (which MLS does not read).
PointSet geometry_subset(const PointSet& points, const std::vector<Index>& which) {
  PointSet out;
  out.positions.reserve(which.size());
  for (const Index i : which) out.positions.push_back(points.positions[i]);
  if (points.has_normals()) {
    out.normals.reserve(which.size());
    for (const Index i : which) out.normals.push_back(points.normals[i]);
  }
  return out;
}

/// The points `which` with every channel.
PointSet subset(const PointSet& points, const std::vector<Index>& which) {
  PointSet out = geometry_subset(points, which);
  out.attributes = attribute_layout(points.attributes);
  append_attribute_rows(points.attributes, which, out.attributes);
  return out;
}

/// Distances from the tile's points to their 16th nearest among them (sampled): their mean, the
/// unit of the tile's halos, and their median, the unit of its clustering grid (a patch of new
/// points, denser or sparser than the rest, moves it less, so that the grid's power of two stays).
/// The side of its cell when it has too few points for that.
struct TileSpacing {
  Scalar mean = 0, median = 0;
};

TileSpacing tile_spacing(const std::vector<Vec3>& positions, const Tile& tile, Scalar cell_side) {
  constexpr std::size_t k = 17;  // the point itself and 16 neighbours
  if (tile.points.size() < k) return {cell_side, cell_side};
  std::vector<Vec3> own;
  own.reserve(tile.points.size());
  for (const Index i : tile.points) own.push_back(positions[i]);
  const KnnIndex index(own);
  const std::size_t stride = std::max<std::size_t>(1, own.size() / 4096);
  std::vector<Index> idx;
  std::vector<Scalar> d2;
  Scalar sum = 0;
  std::vector<Scalar> distances;
  for (std::size_t i = 0; i < own.size(); i += stride) {
    index.knn(own[i], k, idx, d2);
    distances.push_back(std::sqrt(d2.back()));
    sum += distances.back();
  }
  const auto middle = distances.begin() + std::ptrdiff_t(distances.size() / 2);
  std::nth_element(distances.begin(), middle, distances.end());
  return {sum / Scalar(distances.size()), *middle};
}

/// The tiles that hold points, in the order their jobs are made (octree order, or shuffled).
std::vector<std::size_t> job_tiles(const TileCut& tiles, const TilingOptions& tiling) {
  std::vector<std::size_t> out;
  for (const std::size_t t : tile_run_order(tiles.size(), tiling)) {
    if (!tiles[t].points.empty()) out.push_back(t);
  }
  return out;
}

/// The power of two at or above `side` (0 for 0): a grid cell that a small change of the tile's
/// spacing leaves as it is.
Scalar grid_cell(Scalar side) {
  if (!(side > 0) || !std::isfinite(side)) return 0;
  return std::exp2(std::ceil(std::log2(side)));
}

std::shared_ptr<TileJobRunner> runner_of(const TilingOptions& tiling) {
  if (tiling.runner) return tiling.runner;
  return std::make_shared<LocalTileJobRunner>(tiling.tile_threads);
}

}  // namespace

TiledCoarsening tiled_coarsen(const PointSet& fine, TileCut& tiles,
                              const CoarseningOptions& options, const TilingOptions& tiling,
                              std::size_t tile_points, const TileProgress& on_tile) {
  const std::vector<BoundingBox> bounds = tile_bounds(tiles, fine.positions);
  std::vector<std::uint32_t> tile_of(fine.size());
  for (std::size_t t = 0; t < tiles.size(); ++t) {
    for (const Index i : tiles[t].points) tile_of[i] = std::uint32_t(t);
  }
  const Scalar root_side = [&] {
    Scalar side = 0;
    for (const BoundingBox& b : bounds) side = std::max(side, b.largest_side());
    return side;
  }();
  std::vector<PointSet> kept(tiles.size());
  std::vector<double> failing(tiles.size(), 0);
  const std::vector<std::size_t> order = job_tiles(tiles, tiling);
  // Job i coarsens tile order[i]'s context: its points and the finer level's within
  // coarsening_halo of them, in the level's order.
  const auto make = [&](std::size_t i) {
    const std::size_t t = order[i];
    Tile& tile = tiles[t];
    const Scalar cell_side = std::max(bounds[t].largest_side(), root_side * Scalar(1e-9));
    const TileSpacing spacing = tile_spacing(fine.positions, tile, cell_side);
    tile.spacing = spacing.mean;
    // The halo snapped outward to a grid of a quarter of it or more (the power of two at or above
    // it), so that the job's bytes stay when the tile's spacing moves the halo by a little; the
    // clustering grid keeps a change of the points within the cells it touches (issue 27).
    const Scalar halo = tiling.coarsening_halo * tile.spacing;
    const Scalar cell = grid_cell(tiling.clustering_grid * spacing.median);
    const BoundingBox box = snapped(expanded(bounds[t], halo), cell > 0 ? grid_cell(halo / 4) : 0);
    const std::vector<Index> ctx = context(tiles, bounds, fine.positions, box);
    CoarsenJob job{options, subset(fine, ctx), std::vector<std::uint8_t>(ctx.size(), 0)};
    job.options.clustering.grid_cell = cell;
    for (std::size_t j = 0; j < ctx.size(); ++j) job.own[j] = tile_of[ctx[j]] == t;
    return TileJob{TileJobKind::kCoarsen, encode(job)};
  };
  const auto take = [&](std::size_t i, std::vector<std::uint8_t> bytes, const std::string& ran_by) {
    const std::size_t t = order[i];
    CoarsenOutput output = decode_coarsen_output(bytes);
    kept[t] = std::move(output.kept);
    tiles[t].analysed_by = ran_by;
    failing[t] = output.made == 0 ? 0
                                  : double(output.failing) * double(kept[t].size()) /
                                        double(output.made);
  };
  runner_of(tiling)->run(order.size(), make, take, [&](std::size_t done) {
    if (on_tile) on_tile(done, order.size());
  });
  TiledCoarsening out;
  out.coarse.attributes = attribute_layout(fine.attributes);
  double failing_sum = 0;
  for (std::size_t t = 0; t < tiles.size(); ++t) {
    Tile coarse_tile{tiles[t].cell, {}, 0, tiles[t].analysed_by};
    std::vector<Index> rows;
    for (std::size_t j = 0; j < kept[t].size(); ++j) {
      coarse_tile.points.push_back(Index(out.coarse.positions.size()));
      out.coarse.positions.push_back(kept[t].positions[j]);
      out.coarse.normals.push_back(kept[t].normals[j]);
      rows.push_back(Index(j));
    }
    if (!kept[t].attributes.empty()) append_attribute_rows(kept[t].attributes, rows, out.coarse.attributes);
    out.tiles.push_back(std::move(coarse_tile));
    failing_sum += failing[t];
  }
  out.failing_after_refinement = std::size_t(std::llround(failing_sum));
  merge_siblings(out.tiles, tile_points);
  return out;
}

namespace {

/// A tile's extraction, copied into the level's arrays at its points' indices.
struct LevelArrays {
  DetailExtraction& out;
  std::vector<std::array<DetailScalar, 3>> correction, fast_correction;
  bool fast = false;

  void copy(const DetailExtraction& local, std::size_t j, Index i, const std::vector<Index>& ctx,
            const std::vector<std::ptrdiff_t>& corrected_at) {
    DetailLevel& d = out.details;
    const DetailLevel& l = local.details;
    for (int v = 0; v < 3; ++v) d.triangles[i][std::size_t(v)] = ctx[l.triangles[j][std::size_t(v)]];
    d.beta1[i] = l.beta1[j];
    d.beta2[i] = l.beta2[j];
    d.delta[i] = l.delta[j];
    if (fast) d.delta_tilde[i] = l.delta_tilde[j];
    if (corrected_at[j] >= 0) {
      correction[i] = l.correction[std::size_t(corrected_at[j])];
      if (fast) fast_correction[i] = l.fast_correction[std::size_t(corrected_at[j])];
    }
    out.projected[i] = local.projected[j];
    out.projected_normals[i] = local.projected_normals[j];
    out.synthesized[i] = local.synthesized[j];
    if (fast) {
      out.fast_synthesized[i] = local.fast_synthesized[j];
      out.fast_projected_normals[i] = local.fast_projected_normals[j];
    }
    out.outcome[i] = local.outcome[j];
  }

  /// The extraction of `which` (points of the level) into the arrays; `ctx` maps its coarse
  /// indices to the level's.
  void copy_all(const DetailExtraction& local, const std::vector<Index>& which,
                const std::vector<Index>& ctx, const std::vector<std::uint8_t>* keep) {
    std::vector<std::ptrdiff_t> corrected_at(which.size(), -1);
    for (std::size_t c = 0; c < local.details.corrected.size(); ++c) {
      corrected_at[local.details.corrected[c]] = std::ptrdiff_t(c);
    }
    for (std::size_t j = 0; j < which.size(); ++j) {
      if (!keep || (*keep)[j]) copy(local, j, which[j], ctx, corrected_at);
    }
  }
};

std::vector<Vec3> positions_of(const std::vector<Vec3>& positions, const std::vector<Index>& which) {
  std::vector<Vec3> out;
  out.reserve(which.size());
  for (const Index i : which) out.push_back(positions[i]);
  return out;
}

/// Points whose computation read beyond the context it ran in (level indices, ascending), how far
/// each one read, and the unit of their tile's halos.
struct Escapes {
  std::vector<Index> points;
  std::vector<Scalar> reach;
  Scalar spacing = 0;
};

/// Times a tile's escaped points are computed again over a wider context (their reach balls with
/// a margin doubled each time) before the whole level: the first wider context holds nearly all
/// of them (a neighbourhood reads farther only where a clipped context made it wrong). So no step
/// of a tiled analysis reads a whole level for a few points, which analysing out of core needs;
/// it is not faster (mps-tiling-bench, bench/RESULTS.md: 4M and 16M points within 1-4 %).
constexpr int kWiderContexts = 3;

/// The box that holds each escaped point's reach ball, expanded by `margin`.
BoundingBox reach_box(const std::vector<Vec3>& positions, const Escapes& escapes, Scalar margin) {
  BoundingBox box;
  box.min = Vec3::Constant(std::numeric_limits<Scalar>::infinity());
  box.max = -box.min;
  for (std::size_t j = 0; j < escapes.points.size(); ++j) {
    const Vec3& p = positions[escapes.points[j]];
    box.min = box.min.cwiseMin(p - Vec3::Constant(escapes.reach[j]));
    box.max = box.max.cwiseMax(p + Vec3::Constant(escapes.reach[j]));
  }
  return expanded(box, margin);
}

bool finite(const BoundingBox& box) { return box.min.allFinite() && box.max.allFinite(); }

/// Runs `compute(box, points, escapes)` on every tile's escaped points over wider contexts
/// (kWiderContexts rounds, the margin doubled each round), and returns those still escaping, for
/// the whole level. `compute` keeps what it can and appends the rest, with their reach, to its
/// third argument.
template <class Compute>
std::vector<Index> widen(const std::vector<Vec3>& positions, std::vector<Escapes> groups,
                         Scalar halo, const Compute& compute) {
  std::vector<Index> left;
  for (int round = 0; round < kWiderContexts && !groups.empty(); ++round) {
    std::vector<Escapes> next;
    for (const Escapes& group : groups) {
      const BoundingBox box =
          reach_box(positions, group, halo * group.spacing * Scalar(2 << round));
      if (!finite(box)) {
        left.insert(left.end(), group.points.begin(), group.points.end());
        continue;
      }
      Escapes still{{}, {}, group.spacing};
      compute(box, group.points, still);
      if (!still.points.empty()) next.push_back(std::move(still));
    }
    groups = std::move(next);
  }
  for (const Escapes& group : groups) left.insert(left.end(), group.points.begin(), group.points.end());
  std::sort(left.begin(), left.end());
  return left;
}

}  // namespace

DetailExtraction tiled_extract_details(const std::vector<Vec3>& fine, const TileCut& fine_tiles,
                                       const PointSet& coarse, const TileCut& coarse_tiles,
                                       const PointSet* fast_coarse, const MlsOptions& mls,
                                       const DetailOptions& options, const TilingOptions& tiling,
                                       TileLayout& layout, const TileProgress& on_tile) {
  const bool fast = options.store_delta_tilde;
  DetailExtraction out = sized_extraction(fine.size(), fast);
  LevelArrays arrays{out, {}, {}, fast};
  arrays.correction.resize(fine.size());
  if (fast) arrays.fast_correction.resize(fine.size());
  const std::vector<BoundingBox> coarse_bounds = tile_bounds(coarse_tiles, coarse.positions);
  const bool separate_fast = fast && fast_coarse;
  // The job of `points` over the coarser level's points `ctx` (those inside `box`).
  const auto job_for = [&](const BoundingBox& box, const std::vector<Index>& points,
                           const std::vector<Index>& ctx) {
    DetailsJob job;
    job.mls = mls;
    job.options = options;
    job.box = box;
    job.coarse = geometry_subset(coarse, ctx);
    job.separate_fast = separate_fast;
    if (separate_fast) job.fast_coarse = geometry_subset(*fast_coarse, ctx);
    job.fine = positions_of(fine, points);
    return job;
  };
  // Keeps the details of `points` whose synthesis read only inside the job's box, and hands the
  // others on with how far they read. Returns those kept.
  const auto keep = [&](const DetailsOutput& output, const BoundingBox& box,
                        const std::vector<Index>& points, const std::vector<Index>& ctx,
                        Escapes& escaped) {
    if (output.reach.size() != points.size() || output.extraction.outcome.size() != points.size()) {
      throw InvalidInput("tile job: a details output of another job");
    }
    std::vector<std::uint8_t> kept_here(points.size(), 0);
    std::size_t kept = 0;
    for (std::size_t j = 0; j < points.size(); ++j) {
      kept_here[j] = ball_inside(box, fine[points[j]], Scalar(output.reach[j]));
      kept += kept_here[j];
      if (!kept_here[j]) {
        escaped.points.push_back(points[j]);
        escaped.reach.push_back(Scalar(output.reach[j]));
      }
    }
    arrays.copy_all(output.extraction, points, ctx, &kept_here);
    return kept;
  };
  // Escapes with no coarse point in their box at all: they read beyond it, however far.
  const auto escape_all = [](const std::vector<Index>& points, Escapes& escaped) {
    escaped.points.insert(escaped.points.end(), points.begin(), points.end());
    escaped.reach.resize(escaped.points.size(), std::numeric_limits<Scalar>::infinity());
  };
  // The first pass, one job per tile: its points over the coarser level within detail_halo.
  std::vector<Escapes> escaped;
  std::vector<std::size_t> order;
  std::vector<BoundingBox> boxes(fine_tiles.size());
  std::vector<std::vector<Index>> contexts(fine_tiles.size());
  for (const std::size_t t : job_tiles(fine_tiles, tiling)) {
    const Tile& tile = fine_tiles[t];
    // Snapped outward to a grid of a quarter of the halo or more (the power of two at or above
    // it), so that the job's bytes stay when the tile's spacing moves the halo by a little; the
    // box grows by less than half a halo a side.
    const Scalar halo = tiling.detail_halo * tile.spacing;
    boxes[t] = snapped(expanded(bounds_of(fine, tile.points), halo),
                       tiling.clustering_grid > 0 ? grid_cell(halo / 4) : 0);
    contexts[t] = context(coarse_tiles, coarse_bounds, coarse.positions, boxes[t]);
    if (!contexts[t].empty()) {
      order.push_back(t);
    } else {
      escaped.push_back({{}, {}, tile.spacing});
      escape_all(tile.points, escaped.back());
    }
  }
  runner_of(tiling)->run(
      order.size(),
      [&](std::size_t i) {
        const std::size_t t = order[i];
        return TileJob{TileJobKind::kDetails,
                       encode(job_for(boxes[t], fine_tiles[t].points, contexts[t]))};
      },
      [&](std::size_t i, std::vector<std::uint8_t> bytes, const std::string&) {
        const std::size_t t = order[i];
        Escapes escapes{{}, {}, fine_tiles[t].spacing};
        layout.tile_computed += keep(decode_details_output(bytes), boxes[t], fine_tiles[t].points,
                                     contexts[t], escapes);
        contexts[t] = {};
        if (!escapes.points.empty()) escaped.push_back(std::move(escapes));
      },
      [&](std::size_t done) {
        if (on_tile) on_tile(done, order.size());
      });
  // The escapes, here: their jobs are few and small.
  const auto extract_in = [&](const BoundingBox& box, const std::vector<Index>& points,
                              Escapes& still) {
    const std::vector<Index> ctx = context(coarse_tiles, coarse_bounds, coarse.positions, box);
    if (ctx.empty()) {
      escape_all(points, still);
      return std::size_t(0);
    }
    return keep(run(job_for(box, points, ctx)), box, points, ctx, still);
  };
  const std::vector<Index> left =
      widen(fine, std::move(escaped), tiling.detail_halo,
            [&](const BoundingBox& box, const std::vector<Index>& points, Escapes& still) {
              layout.recomputed_wider += extract_in(box, points, still);
            });
  if (!left.empty()) {
    // Their synthesis reads beyond every wider context: extracted over the whole coarser level.
    layout.recomputed_whole += left.size();
    const MlsSurface surface(coarse, mls);
    std::unique_ptr<MlsSurface> fast_surface;
    if (fast && fast_coarse) fast_surface = std::make_unique<MlsSurface>(*fast_coarse, mls);
    const DetailExtraction extraction = detail::extract_details(
        positions_of(fine, left), surface, fast_surface ? *fast_surface : surface, options);
    std::vector<Index> identity(coarse.size());
    for (std::size_t i = 0; i < identity.size(); ++i) identity[i] = Index(i);
    arrays.copy_all(extraction, left, identity, nullptr);
  }
  for (std::size_t i = 0; i < fine.size(); ++i) {
    if (!(out.outcome[i] & kOutcomeCorrected)) continue;
    out.details.corrected.push_back(Index(i));
    out.details.correction.push_back(arrays.correction[i]);
    if (fast) out.details.fast_correction.push_back(arrays.fast_correction[i]);
  }
  out.counts = count_outcomes(out.outcome);
  return out;
}

void tiled_normals(PointSet& level, const std::vector<Vec3>& reference, const TileCut& tiles,
                   std::size_t k, const TilingOptions& tiling, TileLayout& layout) {
  const std::vector<Vec3>& positions = level.positions;
  level.normals.assign(positions.size(), Vec3::UnitZ());
  const std::vector<BoundingBox> bounds = tile_bounds(tiles, positions);
  // The normals of `points` over the level inside `box` (which holds them); keeps those whose
  // neighbourhood lies inside it and hands the others on. Returns those kept.
  const auto normals_in = [&](const BoundingBox& box, const std::vector<Index>& points,
                              Escapes& escaped) {
    const std::vector<Index> ctx = context(tiles, bounds, positions, box);
    const std::vector<Vec3> local = positions_of(positions, ctx);
    const KnnIndex index(local);
    // The points among the context (all of them lie in it).
    std::vector<Index> which;
    std::vector<Vec3> own_reference;
    which.reserve(points.size());
    for (const Index i : points) {
      which.push_back(Index(std::lower_bound(ctx.begin(), ctx.end(), i) - ctx.begin()));
      own_reference.push_back(reference[i]);
    }
    std::vector<Vec3> normals(local.size(), Vec3::UnitZ());
    std::vector<Scalar> radii(which.size());
    covariance_normals_at(local, index, &which, own_reference, k, normals, &radii);
    std::size_t kept = 0;
    for (std::size_t j = 0; j < which.size(); ++j) {
      const Index i = points[j];
      const Scalar reach = Scalar(rounded_up_reach(radii[j]));
      if (ball_inside(box, positions[i], reach)) {
        level.normals[i] = normals[which[j]];
        ++kept;
      } else {
        escaped.points.push_back(i);
        escaped.reach.push_back(reach);
      }
    }
    return kept;
  };
  std::vector<Escapes> escaped;
  for (const std::size_t t : tile_run_order(tiles.size(), tiling)) {
    const Tile& tile = tiles[t];
    if (tile.points.empty()) continue;
    const BoundingBox box = expanded(bounds[t], tiling.detail_halo * tile.spacing);
    Escapes escapes{{}, {}, tile.spacing};
    layout.tile_computed += normals_in(box, tile.points, escapes);
    if (!escapes.points.empty()) escaped.push_back(std::move(escapes));
  }
  const std::vector<Index> left =
      widen(positions, std::move(escaped), tiling.detail_halo,
            [&](const BoundingBox& box, const std::vector<Index>& points, Escapes& still) {
              layout.recomputed_wider += normals_in(box, points, still);
            });
  if (left.empty()) return;
  layout.recomputed_whole += left.size();
  const KnnIndex index(positions);
  std::vector<Vec3> left_reference;
  for (const Index i : left) left_reference.push_back(reference[i]);
  covariance_normals_at(positions, index, &left, left_reference, k, level.normals, nullptr);
}

}  // namespace mps::detail
