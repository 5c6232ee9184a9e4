#pragma once
// The steps of a tiled analysis (tiling.h), one level at a time: each runs over every tile in
// turn, on the tile's points and a halo of its neighbours' (its context), and assembles one
// level with one index space. Internal to mps_core; analyze() drives them.

#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "mps/details.h"
#include "mps/levels.h"
#include "mps/mls.h"
#include "mps/tiling.h"

namespace mps::detail {

/// One tile of one level while analysis runs: its points (level indices, ascending).
struct Tile {
  TileCell cell;
  std::vector<Index> points;
  /// Mean distance from the tile's points to their 16th nearest among them: the unit of its
  /// halos. Set when the tile is coarsened (every level but the coarsest is).
  Scalar spacing = 0;
  /// Who ran the tile's coarsening job (empty: this process).
  std::string analysed_by;
};

/// One level's tiles in octree order; together they hold each point of the level once.
using TileCut = std::vector<Tile>;

/// Called after each tile with the tiles done and the tiles to do (those that hold points) of
/// the step; it may throw (Cancelled) to stop the analysis between tiles.
using TileProgress = std::function<void(std::size_t done, std::size_t total)>;

/// The finest level's tiles: octree cells under `root`, split while they hold more than
/// `tile_points` positions (all eight children of a split cell are tiles, empty ones too).
TileCut finest_tiles(const std::vector<Vec3>& positions, const BoundingBox& root,
                     std::size_t tile_points);

/// Merges runs of eight sibling tiles whose points fit in `tile_points` into their parent, until
/// none is left (the coarser levels' tiles, up to a single root).
void merge_siblings(TileCut& cut, std::size_t tile_points);

struct TiledCoarsening {
  PointSet coarse;   ///< the coarser level, tile after tile
  TileCut tiles;     ///< its tiles: the finer level's, with siblings merged where they fit
  std::size_t failing_after_refinement = 0;
};

/// Eq. 4 tile by tile: each tile's context (its points and the finer level's points within
/// coarsening_halo of them) is coarsened whole, and the tile keeps the centroids whose nearest
/// cluster member is its own. Sets each tile's spacing.
TiledCoarsening tiled_coarsen(const PointSet& fine, TileCut& tiles,
                              const CoarseningOptions& options, const TilingOptions& tiling,
                              std::size_t tile_points, const TileProgress& on_tile = {});

/// extract_details (details_internal.h) tile by tile, over the coarser level within detail_halo
/// of each tile's points. A detail whose synthesis read beyond its context is extracted again over
/// the whole coarser level, so that every result is what the whole level gives. `fast_coarse` is
/// the coarser level as fast synthesis rebuilds it (null: `coarse` itself). Counts into `layout`.
DetailExtraction tiled_extract_details(const std::vector<Vec3>& fine, const TileCut& fine_tiles,
                                       const PointSet& coarse, const TileCut& coarse_tiles,
                                       const PointSet* fast_coarse, const MlsOptions& mls,
                                       const DetailOptions& options, const TilingOptions& tiling,
                                       TileLayout& layout, const TileProgress& on_tile = {});

/// synthesized_normals (synthesis_internal.h) tile by tile: the covariance normals of `level`'s
/// positions, oriented like `reference`, bit for bit the whole level's.
void tiled_normals(PointSet& level, const std::vector<Vec3>& reference, const TileCut& tiles,
                   std::size_t k, const TilingOptions& tiling, TileLayout& layout);

/// The order tiles run in: octree order, or shuffled by tiling.shuffle_seed.
std::vector<std::size_t> tile_run_order(std::size_t tiles, const TilingOptions& tiling);

/// The box of positions[which] (a zero box when `which` is empty).
BoundingBox bounds_of(const std::vector<Vec3>& positions, const std::vector<Index>& which);

/// The level's tiles as the layout reports them.
std::vector<LevelTile> summarize_tiles(const TileCut& tiles, const std::vector<Vec3>& positions);

}  // namespace mps::detail
