// Tiled analysis (tiling.h): a model smaller than a tile is analysed as before; a larger one,
// tile by tile, gives one hierarchy whose global synthesis rebuilds every analysed level bit for
// bit, whose finest level is the input, with no seams at tile borders, the same for any thread
// count and tile order, and tiles that merge up to one root.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <array>
#include <map>
#include <set>
#include <mutex>
#include <numeric>
#include <thread>

#include "mps/error.h"
#include "mps/hierarchy.h"
#include "mps/knn.h"
#include "mps/tile_jobs.h"
#include "mps/tiling.h"
#include "shapes.h"

namespace mps {
namespace {

AnalysisOptions tiled(std::size_t tile_points, int threads = 0, std::uint64_t shuffle = 0) {
  AnalysisOptions o;
  o.tiling.tile_points = tile_points;
  o.tiling.shuffle_seed = shuffle;
  o.threads = threads;
  return o;
}

bool same_bits(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  return a.size() == b.size() &&
         (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(Vec3)) == 0);
}

template <typename T>
bool same_bits(const std::vector<T>& a, const std::vector<T>& b) {
  return a.size() == b.size() &&
         (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(T)) == 0);
}

void expect_same_hierarchy(const Hierarchy& a, const Hierarchy& b) {
  ASSERT_EQ(a.level_count(), b.level_count());
  EXPECT_TRUE(same_bits(a.base.positions, b.base.positions));
  EXPECT_TRUE(same_bits(a.base.normals, b.base.normals));
  for (int l = 1; l < a.level_count(); ++l) {
    const DetailLevel& x = a.details[std::size_t(l)];
    const DetailLevel& y = b.details[std::size_t(l)];
    EXPECT_TRUE(same_bits(x.triangles, y.triangles)) << "level " << l;
    EXPECT_TRUE(same_bits(x.beta1, y.beta1)) << "level " << l;
    EXPECT_TRUE(same_bits(x.beta2, y.beta2)) << "level " << l;
    EXPECT_TRUE(same_bits(x.delta, y.delta)) << "level " << l;
    EXPECT_TRUE(same_bits(x.delta_tilde, y.delta_tilde)) << "level " << l;
    EXPECT_TRUE(same_bits(x.corrected, y.corrected)) << "level " << l;
    EXPECT_TRUE(same_bits(x.correction, y.correction)) << "level " << l;
  }
}

TEST(Tiling, AModelSmallerThanATileIsAnalysedAsBefore) {
  const PointSet input = test::height_field(60);
  const AnalysisResult whole = analyze(input);
  const AnalysisResult one_tile = analyze(input, tiled(input.size()));
  EXPECT_TRUE(one_tile.stats.tiles.empty());
  expect_same_hierarchy(whole.hierarchy, one_tile.hierarchy);
}

TEST(Tiling, FinestTilesSplitTheOctreeUntilEachFits) {
  const PointSet input = test::sphere(20000);
  const AnalysisResult r = analyze(input, tiled(3000));
  ASSERT_FALSE(r.stats.tiles.empty());
  ASSERT_EQ(r.stats.tiles.levels.size(), r.levels.size());
  std::size_t total = 0;
  for (const LevelTile& t : r.stats.tiles.levels.back()) {
    EXPECT_LE(t.points, 3000u);
    total += t.points;
  }
  EXPECT_EQ(total, input.size());
  EXPECT_GT(r.stats.tiles.finest_tiles(), 6u);
  // Every level's tiles hold its points once; the coarser ones are fewer, up to a single root.
  for (std::size_t l = 0; l < r.levels.size(); ++l) {
    std::size_t sum = 0;
    for (const LevelTile& t : r.stats.tiles.levels[l]) sum += t.points;
    EXPECT_EQ(sum, r.levels[l].size()) << "level " << l;
    if (l > 0) {
      EXPECT_LE(r.stats.tiles.levels[l - 1].size(), r.stats.tiles.levels[l].size());
    }
  }
  EXPECT_EQ(r.stats.tiles.levels.front().size(), 1u);
  EXPECT_EQ(r.stats.tiles.levels.front()[0].cell.depth, 0);
}

/// Synthesis is the same global computation as for an untiled hierarchy, and it rebuilds every
/// level analysis made, bit for bit; the finest level is the input (its order too).
TEST(Tiling, GlobalSynthesisRebuildsEveryTiledLevelBitForBit) {
  const PointSet input = test::height_field(150);
  const AnalysisResult r = analyze(input, tiled(4000));
  ASSERT_GT(r.stats.tiles.finest_tiles(), 3u);
  ASSERT_GE(r.hierarchy.level_count(), 3);
  EXPECT_TRUE(same_bits(r.levels.back().positions, input.positions));
  const std::vector<PointSet> rebuilt = synthesize(r.hierarchy);
  ASSERT_EQ(rebuilt.size(), r.levels.size());
  for (std::size_t l = 1; l + 1 < rebuilt.size(); ++l) {
    EXPECT_TRUE(same_bits(rebuilt[l].positions, r.levels[l].positions)) << "level " << l;
    EXPECT_TRUE(same_bits(rebuilt[l].normals, r.levels[l].normals)) << "level " << l;
  }
  const PointError finest = point_error(rebuilt.back().positions, input.positions,
                                        bounding_box(input.positions).largest_side());
  EXPECT_LT(finest.max, 1e-6);
  // Nearly every detail and normal came from its tile's context.
  EXPECT_GT(r.stats.tiles.tile_computed, 50 * r.stats.tiles.recomputed_whole);
  std::printf("tile-computed %zu, recomputed over the whole level %zu\n", r.stats.tiles.tile_computed,
              r.stats.tiles.recomputed_whole);
}

/// A halo too narrow for many details and normals: those that read beyond their tile's context are
/// computed again over a wider one around them, not over the whole level, and the levels stay what
/// global synthesis rebuilds, bit for bit.
TEST(Tiling, EscapedDetailsAreComputedAgainOverAWiderContextNotTheWholeLevel) {
  const PointSet input = test::height_field(150);
  AnalysisOptions options = tiled(4000);
  options.tiling.detail_halo = 0.5;
  const AnalysisResult r = analyze(input, options);
  ASSERT_GT(r.stats.tiles.finest_tiles(), 3u);
  EXPECT_GT(r.stats.tiles.recomputed_wider, 1000u);
  EXPECT_LT(r.stats.tiles.recomputed_whole, r.stats.tiles.recomputed_wider / 100 + 1);
  const std::vector<PointSet> rebuilt = synthesize(r.hierarchy);
  ASSERT_EQ(rebuilt.size(), r.levels.size());
  for (std::size_t l = 1; l + 1 < rebuilt.size(); ++l) {
    EXPECT_TRUE(same_bits(rebuilt[l].positions, r.levels[l].positions)) << "level " << l;
    EXPECT_TRUE(same_bits(rebuilt[l].normals, r.levels[l].normals)) << "level " << l;
  }
  std::printf("tile-computed %zu, over a wider context %zu, over the whole level %zu\n",
              r.stats.tiles.tile_computed, r.stats.tiles.recomputed_wider,
              r.stats.tiles.recomputed_whole);
}

TEST(Tiling, TheResultDoesNotDependOnThreadsOrTileOrder) {
  const PointSet input = test::torus(240, 90);
  const AnalysisResult one = analyze(input, tiled(3000, 1));
  const AnalysisResult two = analyze(input, tiled(3000, 2));
  const AnalysisResult shuffled = analyze(input, tiled(3000, 2, 77));
  ASSERT_GT(one.stats.tiles.finest_tiles(), 4u);
  expect_same_hierarchy(one.hierarchy, two.hierarchy);
  expect_same_hierarchy(one.hierarchy, shuffled.hierarchy);
}

/// Tiles analysed side by side on the analysis's threads (TilingOptions::tile_threads) give the
/// hierarchy one after another gives, bit for bit, with attributes; progress still reaches the
/// last tile of each stage, and a cancel stops them.
TEST(Tiling, TilesAnalysedAtOnceGiveTheSameHierarchy) {
  PointSet input = test::torus(240, 90);
  test::add_test_attributes(input);
  const AnalysisResult one = analyze(input, tiled(3000, 2));
  ASSERT_GT(one.stats.tiles.finest_tiles(), 4u);
  for (const int tile_threads : {2, 3}) {
    AnalysisOptions options = tiled(3000, 2, tile_threads == 3 ? 77 : 0);
    options.tiling.tile_threads = tile_threads;
    bool reached_the_last = false;
    const AnalysisResult at_once = analyze(input, options, [&](const Progress& p) {
      if (p.tiles == 0) return true;
      EXPECT_LT(p.tiles_done, p.tiles);
      reached_the_last = reached_the_last || p.tiles_done + 1 == p.tiles;
      return true;
    });
    expect_same_hierarchy(one.hierarchy, at_once.hierarchy);
    for (std::size_t l = 0; l < one.levels.size(); ++l) {
      for (std::size_t k = 0; k < input.attributes.size(); ++k) {
        EXPECT_EQ(one.levels[l].attributes[k].values, at_once.levels[l].attributes[k].values) << l;
      }
    }
    EXPECT_EQ(at_once.stats.tiles.tile_computed, one.stats.tiles.tile_computed);
    EXPECT_TRUE(reached_the_last) << tile_threads;
    std::size_t seen = 0;
    EXPECT_THROW(analyze(input, options,
                         [&](const Progress& p) { return p.tiles == 0 || ++seen < 3; }),
                 Cancelled);
    EXPECT_EQ(seen, 3u);
  }
}

/// Stands for replicas that claim a step's jobs from a store: all the inputs are made first, then
/// two threads ("replica-a", "replica-b") run them last first, each from a copy of the bytes
/// alone, and hand the outputs back in the order they finish.
class ReplicasRunner final : public TileJobRunner {
 public:
  std::size_t jobs = 0;
  void run(std::size_t count, const MakeJob& make, const TakeOutput& take,
           const Progress& progress) override {
    std::vector<TileJob> made;
    for (std::size_t i = 0; i < count; ++i) made.push_back(make(i));
    jobs += count;
    std::mutex mutex;
    std::size_t next = count, done = 0;
    const auto replica = [&](const std::string name) {
      for (;;) {
        std::size_t i;
        {
          std::lock_guard lock(mutex);
          if (next == 0) return;
          i = --next;
        }
        const std::vector<std::uint8_t> input = made[i].input;
        std::vector<std::uint8_t> output = run_tile_job(made[i].kind, input);
        std::lock_guard lock(mutex);
        take(i, std::move(output), name);
        if (++done < count && progress) progress(done);
      }
    };
    std::thread a(replica, "replica-a"), b(replica, "replica-b");
    a.join();
    b.join();
  }
};

/// A step's jobs may run anywhere, in any order: the hierarchy is the same bit for bit as the one
/// this process computes alone, and each tile names who ran it.
TEST(Tiling, TileJobsRunElsewhereGiveTheSameHierarchy) {
  const PointSet input = test::torus(240, 90);
  const AnalysisResult here = analyze(input, tiled(3000));
  AnalysisOptions options = tiled(3000);
  auto replicas = std::make_shared<ReplicasRunner>();
  options.tiling.runner = replicas;
  const AnalysisResult there = analyze(input, options);
  ASSERT_GT(here.stats.tiles.finest_tiles(), 4u);
  expect_same_hierarchy(here.hierarchy, there.hierarchy);
  EXPECT_GT(replicas->jobs, 2 * here.stats.tiles.finest_tiles());
  std::map<std::string, std::size_t> by;
  for (const auto& level : there.stats.tiles.levels) {
    for (const LevelTile& tile : level) {
      if (tile.points > 0) ++by[tile.analysed_by];
    }
  }
  EXPECT_EQ(by.count(""), 0u) << "a tile that nobody ran";
  EXPECT_GT(by["replica-a"] + by["replica-b"], 0u);
  for (const auto& level : here.stats.tiles.levels) {
    for (const LevelTile& tile : level) EXPECT_EQ(tile.analysed_by, "");
  }
}

/// A job's bytes come from a store that other processes write: bytes that are not a job of this
/// build are refused with InvalidInput, not read out of bounds.
TEST(Tiling, MalformedTileJobBytesAreRefused) {
  const PointSet input = test::height_field(60);
  std::vector<TileJob> jobs;
  class Recorder final : public TileJobRunner {
   public:
    explicit Recorder(std::vector<TileJob>& jobs) : jobs_(jobs) {}
    void run(std::size_t count, const MakeJob& make, const TakeOutput& take,
             const Progress&) override {
      for (std::size_t i = 0; i < count; ++i) {
        jobs_.push_back(make(i));
        take(i, run_tile_job(jobs_.back().kind, jobs_.back().input), {});
      }
    }
   private:
    std::vector<TileJob>& jobs_;
  };
  AnalysisOptions options = tiled(1500);
  options.tiling.runner = std::make_shared<Recorder>(jobs);
  analyze(input, options);
  ASSERT_GE(jobs.size(), 2u);
  for (const TileJob& job : jobs) {
    const std::vector<std::uint8_t>& bytes = job.input;
    for (const std::size_t cut : {std::size_t(0), std::size_t(3), bytes.size() / 2, bytes.size() - 1}) {
      const std::vector<std::uint8_t> truncated(bytes.begin(), bytes.begin() + std::ptrdiff_t(cut));
      EXPECT_THROW(run_tile_job(job.kind, truncated), InvalidInput) << cut;
    }
    std::vector<std::uint8_t> longer = bytes;
    longer.push_back(0);
    EXPECT_THROW(run_tile_job(job.kind, longer), InvalidInput);
    std::vector<std::uint8_t> other_build = bytes;
    other_build[0] ^= 1;
    EXPECT_THROW(run_tile_job(job.kind, other_build), InvalidInput);
    EXPECT_THROW(run_tile_job(TileJobKind(9), bytes), InvalidInput) << "an unknown kind";
  }
}

/// Progress counts tiles, stage by stage, and a cancel between two tiles stops the analysis.
TEST(Tiling, ProgressCountsTilesAndACancelStopsBetweenTiles) {
  const PointSet input = test::height_field(120);
  std::size_t most_tiles = 0, reports = 0;
  bool reached_the_last = false;
  const AnalysisResult r = analyze(input, tiled(3000), [&](const Progress& p) {
    if (p.tiles == 0) return true;
    EXPECT_LT(p.tiles_done, p.tiles);
    most_tiles = std::max(most_tiles, p.tiles);
    reached_the_last = reached_the_last || p.tiles_done + 1 == p.tiles;
    ++reports;
    return true;
  });
  EXPECT_EQ(most_tiles, r.stats.tiles.finest_tiles());
  EXPECT_TRUE(reached_the_last);
  EXPECT_GT(reports, most_tiles);
  std::size_t seen = 0;
  EXPECT_THROW(analyze(input, tiled(3000),
                       [&](const Progress& p) { return p.tiles == 0 || ++seen < 3; }),
               Cancelled);
  EXPECT_EQ(seen, 3u);
}

/// Colours travel through a tiled analysis: each coarse point's are its cluster's means (taken in
/// its tile's context), and synthesis rebuilds every level's, and the input's bit for bit.
TEST(Tiling, AttributesTravelThroughTiles) {
  PointSet input = test::height_field(110);
  test::add_test_attributes(input);
  const AnalysisResult r = analyze(input, tiled(2500));
  ASSERT_GT(r.stats.tiles.finest_tiles(), 3u);
  const std::vector<PointSet> rebuilt = synthesize(r.hierarchy);
  for (std::size_t l = 0; l < rebuilt.size(); ++l) {
    ASSERT_EQ(rebuilt[l].attributes.size(), input.attributes.size()) << "level " << l;
    ASSERT_EQ(r.levels[l].attributes[0].point_count(), r.levels[l].size()) << "level " << l;
    for (std::size_t k = 0; k < input.attributes.size(); ++k) {
      EXPECT_EQ(rebuilt[l].attributes[k].values, r.levels[l].attributes[k].values) << l;
    }
  }
  EXPECT_EQ(rebuilt.back().attributes[0].values, input.attributes[0].values);
  EXPECT_EQ(rebuilt.back().attributes[1].values, input.attributes[1].values);
}

/// The tile of each point of a level: coarser levels hold their tiles' points one tile after
/// another; the finest level (the input, in its order) by the cell each point lies in.
std::vector<std::size_t> tile_of_points(const AnalysisResult& r, std::size_t level) {
  const std::vector<LevelTile>& tiles = r.stats.tiles.levels[level];
  const std::vector<Vec3>& positions = r.levels[level].positions;
  std::vector<std::size_t> out(positions.size());
  if (level + 1 < r.levels.size()) {
    std::size_t i = 0;
    for (std::size_t t = 0; t < tiles.size(); ++t) {
      for (std::size_t j = 0; j < tiles[t].points; ++j) out[i++] = t;
    }
    return out;
  }
  for (std::size_t i = 0; i < positions.size(); ++i) {
    for (std::size_t t = 0; t < tiles.size(); ++t) {
      const BoundingBox box = cell_box(r.stats.tiles.root, tiles[t].cell);
      if ((positions[i].array() >= box.min.array()).all() &&
          (positions[i].array() < box.max.array()).all()) {
        out[i] = t;
        break;
      }
    }
  }
  return out;
}

/// No seams, on every level: a point whose nearest neighbour lies in another tile is as far from
/// it as points are from their nearest within a tile (no doubled band), and two tiles that meet
/// come as close as neighbours inside a tile do (no gap), within 1.5x.
TEST(Tiling, NoSeamsAtTileBorders) {
  const PointSet input = test::height_field(170, 0.1, 3, 5);
  const AnalysisResult r = analyze(input, tiled(4000));
  ASSERT_GT(r.stats.tiles.finest_tiles(), 3u);
  for (std::size_t l = 0; l < r.levels.size(); ++l) {
    if (r.stats.tiles.levels[l].size() < 2) continue;
    const std::vector<Vec3>& p = r.levels[l].positions;
    const std::vector<std::size_t> tile = tile_of_points(r, l);
    const KnnIndex index(p);
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    double within = 0, across = 0;
    std::size_t within_n = 0, across_n = 0;
    // The closest approach of each pair of tiles that meet.
    std::map<std::pair<std::size_t, std::size_t>, Scalar> approach;
    for (std::size_t i = 0; i < p.size(); ++i) {
      index.knn(p[i], 24, idx, d2);
      const Scalar nearest = std::sqrt(d2[1]);
      if (tile[idx[1]] == tile[i]) {
        within += nearest;
        ++within_n;
      } else {
        across += nearest;
        ++across_n;
      }
      for (std::size_t j = 1; j < idx.size(); ++j) {
        if (tile[idx[j]] == tile[i]) continue;
        const auto key = std::minmax(tile[i], tile[idx[j]]);
        const auto [it, fresh] = approach.try_emplace(key, std::sqrt(d2[j]));
        if (!fresh) it->second = std::min(it->second, std::sqrt(d2[j]));
        break;
      }
    }
    ASSERT_GT(within_n, 0u);
    ASSERT_GT(across_n, 0u) << "no tile meets another at level " << l;
    std::vector<Scalar> closest;
    for (const auto& [pair, d] : approach) closest.push_back(d);
    std::sort(closest.begin(), closest.end());
    const double spacing = within / double(within_n);
    const double across_mean = across / double(across_n);
    const double median_approach = closest[closest.size() / 2];
    std::printf("level %zu: %zu tiles, nearest-neighbour spacing within tiles %.4g, across "
                "borders %.4g (%zu points), median closest approach of tiles that meet %.4g\n",
                l, r.stats.tiles.levels[l].size(), spacing, across_mean, across_n, median_approach);
    EXPECT_GT(across_mean, spacing / 1.5) << "a doubled band at level " << l;
    EXPECT_LT(median_approach, spacing * 1.5) << "a gap at level " << l;
  }
}


/// Bit patterns of a level's positions.
std::set<std::array<std::uint64_t, 3>> position_bits(const std::vector<Vec3>& positions) {
  std::set<std::array<std::uint64_t, 3>> out;
  for (const Vec3& p : positions) {
    std::array<std::uint64_t, 3> key{};
    std::memcpy(key.data(), p.data(), sizeof(key));
    out.insert(key);
  }
  return out;
}

/// Issue 27's locality, in core: a patch added in one corner leaves the levels far from it bit
/// for bit as they were. Of each level's points farther than half the model from the patch, at
/// least 90 % are found, with the same bits, in the same level of the analysis without it (98 to
/// 100 % when this was written, against 36 to 61 % with the paper's top-down splitting of whole
/// contexts, TilingOptions::clustering_grid 0: a change there moves clusters everywhere, and
/// synthesis carries them into every finer level). Not all: refinement and the boundary moves
/// read k-neighbourhoods across cell faces, so a change ripples a few cells along the coarse
/// levels.
TEST(Tiling, ALocalChangeLeavesTheLevelsFarFromItAsTheyWere) {
  const PointSet before = test::height_field(200);
  PointSet after = before;
  const Vec3 patch(-0.9, -0.9, 0);
  for (int i = 0; i < 10; ++i) {
    for (int j = 0; j < 10; ++j) {
      after.positions.emplace_back(patch.x() + 0.004 * i + 0.001, patch.y() + 0.004 * j + 0.001,
                                   0.0);
      after.normals.emplace_back(0, 0, 1);
    }
  }
  const AnalysisOptions options = tiled(2000);
  const AnalysisResult a = analyze(before, options);
  const AnalysisResult b = analyze(after, options);
  ASSERT_EQ(a.levels.size(), b.levels.size());
  for (std::size_t l = 0; l < a.levels.size(); ++l) {
    const auto theirs = position_bits(a.levels[l].positions);
    std::size_t far = 0, same = 0;
    for (const Vec3& p : b.levels[l].positions) {
      if ((p - patch).head<2>().norm() < 1.0) continue;
      ++far;
      std::array<std::uint64_t, 3> key{};
      std::memcpy(key.data(), p.data(), sizeof(key));
      same += theirs.count(key);
    }
    std::printf("level %zu: %zu points, %zu far from the patch, %zu of them unchanged, %zu tiles\n", l,
                b.levels[l].size(), far, same, b.stats.tiles.levels[l].size());
    EXPECT_GT(far, b.levels[l].size() / 2) << "level " << l;
    EXPECT_GE(double(same), 0.9 * double(far)) << "level " << l;
  }
}

}  // namespace
}  // namespace mps
