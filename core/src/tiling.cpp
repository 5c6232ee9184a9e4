// The octree of a tiled analysis: the root cube, the finest level's cells, the merging of
// siblings as the levels get coarser, and the layout analysis reports.

#include "mps/tiling.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <random>

#include "tiled_analysis.h"

namespace mps {

namespace {

/// Cells a side at the deepest depth: positions are binned once into this grid.
constexpr int kMaxDepth = 21;

std::uint32_t child_index(const TileCell& c) { return (c.x & 1) | (c.y & 1) << 1 | (c.z & 1) << 2; }

TileCell parent_of(const TileCell& c) { return {c.depth - 1, c.x >> 1, c.y >> 1, c.z >> 1}; }

}  // namespace

std::size_t TileLayout::finest_tiles() const {
  if (levels.empty()) return 0;
  return std::size_t(std::count_if(levels.back().begin(), levels.back().end(),
                                   [](const LevelTile& t) { return t.points > 0; }));
}

BoundingBox cell_box(const BoundingBox& root, const TileCell& cell) {
  const Scalar side = root.largest_side() / Scalar(std::uint64_t(1) << cell.depth);
  BoundingBox box;
  box.min = root.min + side * Vec3(Scalar(cell.x), Scalar(cell.y), Scalar(cell.z));
  box.max = box.min + Vec3::Constant(side);
  return box;
}

BoundingBox root_cube(const std::vector<Vec3>& positions) {
  const BoundingBox box = bounding_box(positions);
  // A cell of one global grid of cubes of side 2^k, the smallest that holds the box. So the cells
  // of a model stay where they are when points are added within its cube (and most of them when
  // the cube must grow): the tiles a change does not touch keep their points, and their jobs the
  // same bytes (mps/tile_jobs.h). The grid of side s has its faces at s (n + phi): with faces at
  // multiples of s, the origin would be a face at every scale, and no cube would hold a model
  // around it; phi (the golden ratio's fractional part, so that no scale lines up with another)
  // puts the origin inside a cell at every scale.
  constexpr Scalar kPhi = Scalar(0.6180339887498949);
  const Scalar largest = std::max(box.largest_side(), Scalar(1e-300));
  Scalar side = std::exp2(std::ceil(std::log2(largest)));
  BoundingBox cube;
  for (int grow = 0; grow < 64; ++grow, side *= 2) {
    const Vec3 cell = (box.min / side - Vec3::Constant(kPhi)).array().floor().matrix();
    cube.min = (cell + Vec3::Constant(kPhi)) * side;
    cube.max = cube.min + Vec3::Constant(side);
    // The maximum must lie inside the last cell: strictly below the cube's far faces.
    if ((box.min.array() >= cube.min.array()).all() && (box.max.array() < cube.max.array()).all()) {
      break;
    }
  }
  if (!cube.min.allFinite() || !cube.max.allFinite() || !(box.min.array() >= cube.min.array()).all() ||
      !(box.max.array() < cube.max.array()).all()) {
    // Coordinates the grid cannot hold at this scale (a box far smaller than its distance from
    // the origin, by 2^50 and more): the box's own cube, a little larger than its largest side.
    cube.min = box.min;
    cube.max = cube.min + Vec3::Constant(largest * (1 + Scalar(1e-9)));
  }
  return cube;
}

namespace detail {

namespace {

struct GridPoint {
  std::uint32_t x, y, z;
};

void split_cell(const std::vector<GridPoint>& grid, const TileCell& cell, std::vector<Index> points,
                std::size_t tile_points, TileCut& out) {
  if (points.size() <= tile_points || cell.depth >= kMaxDepth) {
    out.push_back({cell, std::move(points), 0, {}});
    return;
  }
  std::vector<Index> children[8];
  const int shift = kMaxDepth - cell.depth - 1;
  for (const Index i : points) {
    const GridPoint& g = grid[i];
    const std::uint32_t c = ((g.x >> shift) & 1) | ((g.y >> shift) & 1) << 1 |
                            ((g.z >> shift) & 1) << 2;
    children[c].push_back(i);
  }
  points = {};
  for (std::uint32_t c = 0; c < 8; ++c) {
    const TileCell child{cell.depth + 1, cell.x << 1 | (c & 1), cell.y << 1 | (c >> 1 & 1),
                         cell.z << 1 | (c >> 2 & 1)};
    split_cell(grid, child, std::move(children[c]), tile_points, out);
  }
}

}  // namespace

TileCut finest_tiles(const std::vector<Vec3>& positions, const BoundingBox& root,
                     std::size_t tile_points) {
  const Scalar cells = Scalar(std::uint64_t(1) << kMaxDepth);
  const Scalar scale = cells / root.largest_side();
  std::vector<GridPoint> grid(positions.size());
  for (std::size_t i = 0; i < positions.size(); ++i) {
    const Vec3 g = ((positions[i] - root.min) * scale).cwiseMax(Scalar(0)).cwiseMin(cells - 1);
    grid[i] = {std::uint32_t(g.x()), std::uint32_t(g.y()), std::uint32_t(g.z())};
  }
  std::vector<Index> all(positions.size());
  std::iota(all.begin(), all.end(), Index(0));
  TileCut cut;
  split_cell(grid, TileCell{}, std::move(all), std::max<std::size_t>(1, tile_points), cut);
  return cut;
}

/// Merges each run of eight sibling tiles whose points fit in one tile into their parent, until
/// none is left: the coarser levels get fewer, larger tiles, up to the root. Siblings are
/// consecutive in octree order, and so are their points.
void merge_siblings(TileCut& cut, std::size_t tile_points) {
  for (bool merged = true; merged;) {
    merged = false;
    TileCut next;
    for (std::size_t i = 0; i < cut.size();) {
      bool siblings = i + 8 <= cut.size() && cut[i].cell.depth > 0;
      std::size_t total = 0;
      for (std::size_t c = 0; siblings && c < 8; ++c) {
        const TileCell& cell = cut[i + c].cell;
        siblings = cell.depth == cut[i].cell.depth && child_index(cell) == c &&
                   parent_of(cell) == parent_of(cut[i].cell);
        total += cut[i + c].points.size();
      }
      if (siblings && total <= tile_points) {
        // Until its own coarsening job runs (the coarsest level's never does), the tile is
        // credited to whoever made its first sibling's points.
        Tile parent{parent_of(cut[i].cell), {}, 0, cut[i].analysed_by};
        parent.points.reserve(total);
        for (std::size_t c = 0; c < 8; ++c) {
          parent.points.insert(parent.points.end(), cut[i + c].points.begin(),
                               cut[i + c].points.end());
        }
        next.push_back(std::move(parent));
        i += 8;
        merged = true;
      } else {
        next.push_back(std::move(cut[i++]));
      }
    }
    cut = std::move(next);
  }
}

std::vector<std::size_t> tile_run_order(std::size_t tiles, const TilingOptions& tiling) {
  std::vector<std::size_t> order(tiles);
  std::iota(order.begin(), order.end(), std::size_t(0));
  if (tiling.shuffle_seed != 0) {
    std::mt19937_64 random(tiling.shuffle_seed);
    std::shuffle(order.begin(), order.end(), random);
  }
  return order;
}

std::vector<LevelTile> summarize_tiles(const TileCut& tiles, const std::vector<Vec3>& positions) {
  std::vector<LevelTile> out;
  out.reserve(tiles.size());
  for (const Tile& tile : tiles) {
    out.push_back({tile.cell, tile.points.size(), bounds_of(positions, tile.points), tile.analysed_by});
  }
  return out;
}

}  // namespace detail
}  // namespace mps
