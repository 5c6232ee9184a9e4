#pragma once
// Tiles: the octree cells an analysis runs in, one at a time, each with a halo from its
// neighbours. A tile is a unit of work, not of the representation: the hierarchy stays one set
// of levels with one index space per level, and synthesis stays the same global computation.
// What makes that exact is checked, not assumed: a detail or normal computed over a tile's
// context is kept only where every neighbourhood it read lies inside the context's box (then the
// whole level would give the same neighbours, in the same order, bit for bit); the few others
// are recomputed over the whole level.

#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "mps/point_set.h"
#include "mps/types.h"

namespace mps {

class TileJobRunner;

struct TilingOptions {
  /// Target size of a finest-level tile: an octree cell is split while it holds more input
  /// points. 0, or an input of at most this many points: one tile, the whole-model analysis.
  std::size_t tile_points = 0;
  /// Halo of a tile's coarsening, in units of the tile's mean distance to the 16th neighbour:
  /// the clustering and smoothing near a border see the neighbours' points as the inside does.
  Scalar coarsening_halo = 2;
  /// Halo of a tile's details and normals (the coarser level around the tile's points), in the
  /// same unit. Points whose synthesis reads beyond it are recomputed over the whole level
  /// (AnalysisStats' tile figures count them).
  Scalar detail_halo = 3;
  /// Each tile's clustering starts from a global grid of cubes (ClusteringOptions::grid_cell) of
  /// side this many of the tile's median 16-neighbour distance, rounded up to a power of two, so
  /// that a change of the model moves only the clusters of the cells it touches and the tiles
  /// around it keep their jobs' bytes (issue 27). 0: the paper's top-down splitting of the whole
  /// context.
  Scalar clustering_grid = 8;
  /// For tests: tiles run in an order shuffled by this seed (0: octree order). The result must
  /// not depend on it.
  std::uint64_t shuffle_seed = 0;
  /// Where each step's tile jobs run (mps/tile_jobs.h); null: in this process, `tile_threads`
  /// tiles at once. The result does not depend on it.
  std::shared_ptr<TileJobRunner> runner;
  /// Tiles analysed at once when `runner` is null, sharing the analysis's threads (each job on
  /// max(1, threads / tile_threads) of them). 1: one after another, each on every thread. The
  /// result does not depend on it.
  int tile_threads = 1;
};

/// An octree cell under the model's root cube: depth 0 is the cube, and x, y, z count cells of
/// side cube / 2^depth along each axis.
struct TileCell {
  int depth = 0;
  std::uint32_t x = 0, y = 0, z = 0;
  bool operator==(const TileCell&) const = default;
};

/// One tile of one level, as analysis made it.
struct LevelTile {
  TileCell cell;
  std::size_t points = 0;   ///< of the level, in this tile
  BoundingBox bounds;       ///< of those points (a zero box when there are none)
  /// Who analysed it: empty in core; a server names the replica that ran it.
  std::string analysed_by;
};

/// How an analysis was tiled: the root cube and, for each level (0 coarsest), its tiles in octree
/// order. Empty for a whole-model analysis.
struct TileLayout {
  BoundingBox root;  ///< a cube
  std::vector<std::vector<LevelTile>> levels;
  /// Details and normals computed over a tile's context; those computed again over a wider
  /// context around them because their neighbourhoods reached beyond their tile's; and those
  /// computed over the whole level because they reached beyond every wider context too.
  std::size_t tile_computed = 0;
  std::size_t recomputed_wider = 0;
  std::size_t recomputed_whole = 0;
  /// Tile jobs of the analysis, and those whose output a server's runner had from an earlier
  /// analysis of the same input bytes (tile_jobs.h); counted by the server, 0 in core.
  std::size_t jobs = 0;
  std::size_t jobs_reused = 0;
  bool empty() const { return levels.empty(); }
  /// The target size of a finest tile the analysis ran with.
  std::size_t tile_points = 0;
  /// Tiles of the finest level that hold points.
  std::size_t finest_tiles() const;
};

/// The box of `cell` under `root`.
BoundingBox cell_box(const BoundingBox& root, const TileCell& cell);

/// The cube analysis tiles `positions` under: the smallest cube of a global grid of cubes of side
/// 2^k (faces at 2^k (n + 0.618...), so that no scale has a face through the origin) that holds
/// their bounding box, with the maximum strictly inside. Adding points within it leaves it, and
/// the cells of the untouched tiles, where they are.
BoundingBox root_cube(const std::vector<Vec3>& positions);

}  // namespace mps
