// Incremental synthesis (issue 16): a Model's edits synthesize again only what depends on the
// change, and every level must come out bit for bit as a full synthesis of the edited version
// (memcmp of positions and normals). The reference is synthesize_levels from the edited level, a
// separate code path (it builds its own trees and keeps no dependency data).
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <atomic>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>

#include "mps/editing.h"
#include "mps/error.h"
#include "mps/io.h"
#include "shapes.h"
#include "shared_data.h"

namespace mps {
namespace {

Affine3x4 rotation_about_z(Scalar angle, const Vec3& translation = Vec3::Zero()) {
  Affine3x4 m;
  m.leftCols<3>() = Eigen::AngleAxis<Scalar>(angle, Vec3::UnitZ()).toRotationMatrix();
  m.col(3) = translation;
  return m;
}

bool same_bits(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  return a.size() == b.size() &&
         (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(Vec3)) == 0);
}

/// Every level of `model` against a full synthesis of its anchor level with its options.
void expect_full_synthesis(const Model& model, const std::string& what) {
  const Hierarchy& h = model.hierarchy();
  const int anchor = model.anchor_level();
  const std::vector<PointSet> full =
      synthesize_levels(h, anchor, model.level(anchor), model.synthesis_options());
  ASSERT_EQ(int(full.size()), model.level_count() - anchor - 1) << what;
  for (int l = anchor + 1; l < model.level_count(); ++l) {
    const PointSet& expected = full[std::size_t(l - anchor - 1)];
    EXPECT_TRUE(same_bits(model.level(l).positions, expected.positions))
        << what << ": positions of level " << l << " differ from a full synthesis";
    EXPECT_TRUE(same_bits(model.level(l).normals, expected.normals))
        << what << ": normals of level " << l << " differ from a full synthesis";
  }
}

/// The levels below the edited one are shared with the model it came from.
void expect_coarser_kept(const Model& edited, const Model& from, int level) {
  for (int l = 0; l < level; ++l) EXPECT_EQ(edited.level_ptr(l), from.level_ptr(l)) << l;
}

/// Points of the levels above `level` that the last edit synthesized again, over their total.
double synthesized_share(const Model& model, int level) {
  std::size_t synthesized = 0, points = 0;
  for (const LevelResynthesis& r : model.resynthesis()) {
    if (r.level <= level) continue;
    synthesized += r.synthesized;
    points += r.points;
  }
  return points == 0 ? 0 : double(synthesized) / double(points);
}

/// The region of `level` around point `at` holding about `share` of its points, lifted along the
/// normal there by `lift` times the radius.
PointSet region_edit(const Model& model, int level, std::size_t at, double share,
                     Scalar lift = 0.15, std::size_t* moved = nullptr) {
  PointSet points = model.level(level);
  const Vec3 center = points.positions[at];
  std::vector<Scalar> d;
  for (const Vec3& p : points.positions) d.push_back((p - center).norm());
  const std::size_t k = std::size_t(share * double(d.size()));
  std::nth_element(d.begin(), d.begin() + std::ptrdiff_t(k), d.end());
  const Scalar radius = d[k];
  Affine3x4 transform = rotation_about_z(0.2);
  transform.col(3) = center - transform.leftCols<3>() * center + lift * radius * points.normals[at];
  const std::size_t count =
      transform_region(points, transform, center, radius, model.hierarchy().normal_k);
  if (moved) *moved = count;
  return points;
}

class Incremental : public ::testing::TestWithParam<SynthesisVariant> {
 protected:
  static void SetUpTestSuite() {
    hierarchy_ = new std::shared_ptr<const Hierarchy>(
        std::make_shared<const Hierarchy>(analyze(test::bumpy_sphere(30000, 0.05, 6)).hierarchy));
  }
  static void TearDownTestSuite() { delete hierarchy_; }
  static Model fresh() {
    SynthesisOptions options;
    options.variant = GetParam();
    return Model(*hierarchy_, options);
  }
  static std::shared_ptr<const Hierarchy>* hierarchy_;
};
std::shared_ptr<const Hierarchy>* Incremental::hierarchy_ = nullptr;

TEST_P(Incremental, FreshModelIsFullSynthesis) {
  const Model m = fresh();
  ASSERT_GE(m.level_count(), 4);
  expect_full_synthesis(m, "fresh model");
  for (int l = 1; l < m.level_count(); ++l) {
    EXPECT_EQ(m.resynthesis()[std::size_t(l)].origin, LevelOrigin::kFull);
  }
}

TEST_P(Incremental, RegionEditOfLevel0) {
  const Model m = fresh();
  std::size_t moved = 0;
  const Model d = m.deformed(0, region_edit(m, 0, 17, 0.05, 0.15, &moved));
  ASSERT_GT(moved, 10u);
  expect_full_synthesis(d, "region edit of level 0");
  // Incremental indeed: every finer level, only a part of each (at most half, or it would have
  // been synthesized in full), and about as many points changed as were synthesized again (the
  // dependency is tight: 97 % on the Igea stand-in).
  for (int l = 1; l < d.level_count(); ++l) {
    const LevelResynthesis& r = d.resynthesis()[std::size_t(l)];
    EXPECT_EQ(r.origin, LevelOrigin::kIncremental) << l;
    EXPECT_GT(r.changed * 10, r.synthesized * 8) << l;
    EXPECT_LE(r.synthesized, r.normals) << l;
  }
  // 5 % of a 531-point level 0 is a region 1.3 neighbourhoods wide: each finer level adds a
  // neighbourhood's width of the coarser level around it (0.33 when this was written).
  EXPECT_LT(synthesized_share(d, 0), 0.45);
}

TEST_P(Incremental, WholeLevelRigidEditFallsBackToFullSynthesis) {
  const Model m = fresh();
  PointSet moved = m.level(0);
  transform_points(moved, rotation_about_z(0.7, Vec3(0.1, -0.2, 0.3)));
  const Model d = m.deformed(0, moved);
  expect_full_synthesis(d, "rigid edit of level 0");
  for (int l = 1; l < d.level_count(); ++l) {
    EXPECT_EQ(d.resynthesis()[std::size_t(l)].origin, LevelOrigin::kFull) << l;
  }
}

TEST_P(Incremental, SuccessiveEditsAtLevel0AndAMiddleLevel) {
  const Model m = fresh();
  const int middle = m.level_count() / 2;
  ASSERT_GT(middle, 0);
  // Two overlapping region edits of level 0, then one of a middle level, then level 0 again
  // (which replaces the middle level's deformation: in full from there), then the middle again.
  const Model a = m.deformed(0, region_edit(m, 0, 17, 0.05));
  expect_full_synthesis(a, "first edit");
  const Model b = a.deformed(0, region_edit(a, 0, 17, 0.04, -0.1));
  expect_full_synthesis(b, "second edit, same place");
  expect_coarser_kept(b, a, 0);
  const Model c = b.deformed(middle, region_edit(b, middle, 1234, 0.03));
  expect_full_synthesis(c, "edit of a middle level");
  expect_coarser_kept(c, b, middle);
  EXPECT_EQ(c.anchor_level(), middle);
  EXPECT_EQ(c.resynthesis()[std::size_t(middle + 1)].origin, LevelOrigin::kIncremental);
  const Model e = c.deformed(0, region_edit(c, 0, 300, 0.05));
  expect_full_synthesis(e, "level 0 after the middle level");
  const Model f = e.deformed(middle, region_edit(e, middle, 99, 0.02));
  expect_full_synthesis(f, "middle level again");
  // An edit that changes nothing shares every level.
  const Model same = f.deformed(middle, f.level(middle));
  for (int l = 0; l < f.level_count(); ++l) {
    EXPECT_EQ(same.level_ptr(l) == f.level_ptr(l), l != middle) << l;
  }
}

TEST_P(Incremental, AFarMoveReachesWhereThePointLands) {
  // One point of level 0 moved across the shape: the finer points around where it lands read it
  // now (a neighbourhood it newly enters), as do those it left.
  const Model m = fresh();
  PointSet points = m.level(0);
  const Index i = 5;
  std::size_t far = 0;
  for (std::size_t j = 0; j < points.size(); ++j) {
    if ((points.positions[j] - points.positions[i]).norm() >
        (points.positions[far] - points.positions[i]).norm()) {
      far = j;
    }
  }
  set_positions(points, {i}, {points.positions[far] + 0.01 * points.normals[far]},
                m.hierarchy().normal_k);
  const Model d = m.deformed(0, points);
  expect_full_synthesis(d, "far move of one point");
  EXPECT_EQ(d.resynthesis()[1].origin, LevelOrigin::kIncremental);
}

// Each base-triangle vertex is part of what a point reads, t2 included: on each level, the
// detail whose t2 lies farthest from its point, beyond its t0 and t1, is the one a reach built
// from t0 and t1 alone would miss (measured: 2, 6 and 5 details of levels 1-3 then have t2
// outside it). Moving only that coarse vertex, slightly along its normal, must redo the point.
TEST_P(Incremental, MovingOnlyAFarT2VertexRedoesItsPoint) {
  const Model m = fresh();
  for (int l = 1; l < m.level_count(); ++l) {
    SCOPED_TRACE("level " + std::to_string(l));
    const DetailLevel& details = m.hierarchy().details[std::size_t(l)];
    const PointSet& fine = m.level(l);
    const PointSet& coarse = m.level(l - 1);
    std::size_t farthest = 0;
    Scalar beyond = -std::numeric_limits<Scalar>::infinity();
    for (std::size_t i = 0; i < details.size(); ++i) {
      const auto& t = details.triangles[i];
      const Vec3& p = fine.positions[i];
      const Scalar d2 = (coarse.positions[t[2]] - p).norm();
      const Scalar d01 = std::max((coarse.positions[t[0]] - p).norm(),
                                  (coarse.positions[t[1]] - p).norm());
      if (d2 - d01 > beyond) {
        beyond = d2 - d01;
        farthest = i;
      }
    }
    ASSERT_GT(beyond, 0) << "no detail has t2 beyond t0 and t1";
    const Index vertex = details.triangles[farthest][2];
    PointSet points = coarse;
    const Scalar spacing = (coarse.positions[details.triangles[farthest][0]] -
                            coarse.positions[vertex]).norm();
    set_positions(points, {vertex},
                  {points.positions[vertex] + 1e-3 * spacing * points.normals[vertex]},
                  m.hierarchy().normal_k);
    const Model d = m.deformed(l - 1, points);
    expect_full_synthesis(d, "t2 vertex of level " + std::to_string(l) + " moved");
    EXPECT_FALSE(same_bits({d.level(l).positions[farthest]}, {fine.positions[farthest]}))
        << "the point whose t2 moved kept its position";
  }
}

TEST_P(Incremental, BandScalingAndEditsUnderBandFactors) {
  const Model m = fresh();
  const std::size_t bands = std::size_t(m.level_count() - 1);
  std::vector<Scalar> factors(bands, 1);
  factors[bands - 1] = 2;  // the finest band only: the coarser levels are kept
  const Model a = m.deformed(0, region_edit(m, 0, 40, 0.05));
  const Model s = a.with_band_factors(factors);
  expect_full_synthesis(s, "band scaling of the finest band");
  for (int l = 0; l + 1 < s.level_count(); ++l) EXPECT_EQ(s.level_ptr(l), a.level_ptr(l)) << l;
  EXPECT_EQ(s.resynthesis().back().origin, LevelOrigin::kFull);
  // Every band, then an edit under those factors (incremental with band factors != 1).
  std::vector<Scalar> all(bands, Scalar(0.5));
  const Model t = s.with_band_factors(all);
  expect_full_synthesis(t, "band scaling of every band");
  const Model u = t.deformed(0, region_edit(t, 0, 40, 0.05));
  expect_full_synthesis(u, "region edit under band factors");
  EXPECT_EQ(u.resynthesis()[1].origin, LevelOrigin::kIncremental);
  // Restored from the edited levels, then edited again.
  std::vector<PointSet> stored;
  for (int l = 0; l <= u.anchor_level(); ++l) stored.push_back(u.level(l));
  const Model r = Model::restored(u.hierarchy_ptr(), u.synthesis_options(), stored);
  const Model v = r.deformed(0, region_edit(r, 0, 41, 0.05));
  expect_full_synthesis(v, "edit of a restored model");
}

/// Every level of two models, bit for bit.
void expect_same_levels(const Model& a, const Model& b, const std::string& what) {
  ASSERT_EQ(a.level_count(), b.level_count()) << what;
  for (int l = 0; l < a.level_count(); ++l) {
    EXPECT_TRUE(same_bits(a.level(l).positions, b.level(l).positions)) << what << ", level " << l;
    EXPECT_TRUE(same_bits(a.level(l).normals, b.level(l).normals)) << what << ", level " << l;
  }
}

// A deferred edit (the server answers an Edit before the finer levels exist) makes, on another
// thread, the levels deformed() makes, bit for bit; its coarser levels are there at once.
TEST_P(Incremental, DeferredEditMakesTheLevelsOfDeformed) {
  const Model m = fresh();
  const PointSet edited = region_edit(m, 0, 17, 0.05);
  const Model sync = m.deformed(0, edited);
  const Model deferred = m.deformed_deferred(0, edited);
  EXPECT_TRUE(deferred.level_ready(0));
  EXPECT_FALSE(deferred.level_ready(m.level_count() - 1));  // nobody has made it yet
  EXPECT_EQ(deferred.anchor_level(), 0);
  EXPECT_EQ(deferred.point_count(m.level_count() - 1), m.level(m.level_count() - 1).size());
  EXPECT_GT(deferred.index_bytes(), 0u);  // an estimate, without waiting
  // Readers on two threads while a third makes the levels: each reader gets every level.
  const Model copy = deferred;  // copies share the deferred work
  std::thread maker([&] { deferred.finish(); });
  std::atomic<int> read{0};
  std::thread reader([&] {
    for (int l = copy.level_count() - 1; l >= 0; --l) read += int(copy.level(l).size() > 0);
  });
  maker.join();
  reader.join();
  EXPECT_EQ(read.load(), m.level_count());
  for (int l = 0; l < m.level_count(); ++l) EXPECT_TRUE(deferred.level_ready(l)) << l;
  expect_same_levels(deferred, sync, "deferred against deformed");
  ASSERT_EQ(deferred.resynthesis().size(), sync.resynthesis().size());
  for (std::size_t l = 0; l < sync.resynthesis().size(); ++l) {
    EXPECT_EQ(deferred.resynthesis()[l].origin, sync.resynthesis()[l].origin) << l;
    EXPECT_EQ(deferred.resynthesis()[l].synthesized, sync.resynthesis()[l].synthesized) << l;
  }
  expect_full_synthesis(deferred, "deferred region edit");
}

// Edits of a deferred model before it is made (the next Edit while the finer levels of the last
// are still being synthesized): a chain of deferred models, each made on its own thread, ends
// as the chain of deformed() does, and as a full synthesis.
TEST_P(Incremental, ChainedDeferredEditsMatchTheSynchronousChain) {
  const Model m = fresh();
  Model sync = m, deferred = m;
  std::vector<std::thread> makers;
  std::vector<Model> versions;
  versions.reserve(3);
  for (std::size_t i = 0; i < 3; ++i) {
    const PointSet edited = region_edit(sync, 0, 11 + 37 * i, 0.04);
    sync = sync.deformed(0, edited);
    deferred = deferred.deformed_deferred(0, edited);
    versions.push_back(deferred);
    makers.emplace_back([model = versions.back()] { model.finish(); });
  }
  for (std::thread& t : makers) t.join();
  expect_same_levels(deferred, sync, "three chained deferred edits");
  expect_full_synthesis(deferred, "three chained deferred edits");
}

// What a deferred model's check throws at a level goes to the readers of that level and the
// finer ones; the coarser ones read as usual, and an edit of that model still comes out right
// (it synthesizes in full what it cannot take from the failed levels).
TEST_P(Incremental, ADeferredCheckFailureGoesToTheReadersOfThatLevelAndFiner) {
  const Model m = fresh();
  const PointSet edited = region_edit(m, 0, 5, 0.05);
  const int bad = 2;
  const Model deferred = m.deformed_deferred(0, edited, [&](int level, const PointSet&) {
    if (level == bad) throw InvalidInput("level 2 refused");
  });
  deferred.finish();  // never throws
  EXPECT_NO_THROW(deferred.level(bad - 1));
  for (int l = bad; l < deferred.level_count(); ++l) {
    EXPECT_TRUE(deferred.level_ready(l)) << l;  // ready to answer, with the error
    EXPECT_THROW(deferred.level(l), InvalidInput) << l;
  }
  const PointSet again = region_edit(m, 0, 40, 0.05);
  const Model next = deferred.deformed(0, again);
  expect_full_synthesis(next, "an edit of a model whose deferred levels failed");
}

INSTANTIATE_TEST_SUITE_P(Variants, Incremental,
                         ::testing::Values(SynthesisVariant::kExact, SynthesisVariant::kFast),
                         [](const auto& info) {
                           return info.param == SynthesisVariant::kExact ? "Exact" : "Fast";
                         });

// A scan (noisy, open, multi-layered parts): the dependency holds where Eq. 15 needs its
// bracketed fallback too.
TEST(IncrementalScan, BunnyRegionEditsMatchFullSynthesis) {
  MPS_SHARED_DATA_FILE_OR_SKIP(path, "bunny.ply");
  const auto hierarchy = std::make_shared<const Hierarchy>(analyze(read_point_set(path)).hierarchy);
  for (const SynthesisVariant variant : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    SynthesisOptions options;
    options.variant = variant;
    const Model m(hierarchy, options);
    const Model a = m.deformed(0, region_edit(m, 0, 100, 0.05, 0.3));
    expect_full_synthesis(a, "bunny, level 0");
    EXPECT_EQ(a.resynthesis()[1].origin, LevelOrigin::kIncremental);
    const int middle = a.level_count() / 2;
    const Model b = a.deformed(middle, region_edit(a, middle, 500, 0.03, -0.2));
    expect_full_synthesis(b, "bunny, middle level");
    const Model c = b.deformed(middle, region_edit(b, middle, 500, 0.03, 0.2));
    expect_full_synthesis(c, "bunny, middle level again");
  }
}

}  // namespace
}  // namespace mps
