// Issue 28: after a region edit of level 0, each finer level's incremental step synthesizes
// again only the edit's dependants. The brute force: a full synthesis of the edited level 0 and
// a compare, bit for bit, of every point of every level with the version before; a point whose
// position (or, where its normal was computed, normal) differs is a dependant. The step must
// redo every dependant (else it could not come out bit for bit as the full synthesis) and
// little more: a wider closure (a whole level's points, or radii grown past a neighbourhood)
// would redo many points that come out unchanged. It also prints the shares, to show how an
// edit of 5 % of level 0 reaches a larger share of each finer level.
#include <gtest/gtest.h>

#include <cstdio>
#include <cstring>
#include <memory>

#include "mps/editing.h"
#include "region_edit.h"
#include "shapes.h"

namespace mps {
namespace {

bool same_bits(const Vec3& a, const Vec3& b) { return std::memcmp(&a, &b, sizeof(Vec3)) == 0; }

struct Dependants {
  std::size_t positions = 0;  ///< points whose position differs
  std::size_t points = 0;     ///< whose position or normal differs
};

Dependants brute_force(const PointSet& before, const PointSet& after) {
  Dependants out;
  for (std::size_t i = 0; i < before.size(); ++i) {
    const bool moved = !same_bits(before.positions[i], after.positions[i]);
    out.positions += moved ? 1 : 0;
    out.points += moved || !same_bits(before.normals[i], after.normals[i]) ? 1 : 0;
  }
  return out;
}

/// Level 0 with the region around point `at` holding about `share` of it lifted along the
/// normal there (the service bench's region edit).
PointSet region_edit(const Model& model, std::size_t at, double share, std::size_t* moved) {
  return test::lifted_region(model, 0, at, share, 0.1, moved);
}

class EditDependants : public ::testing::TestWithParam<bool> {};

TEST_P(EditDependants, TheIncrementalStepRedoesTheDependantsAndLittleMore) {
  const bool lazy = GetParam();
  const auto hierarchy =
      std::make_shared<const Hierarchy>(analyze(test::bumpy_sphere(30000, 0.05, 6)).hierarchy);
  SynthesisOptions options;
  options.lazy_normals = lazy;
  const Model model(hierarchy, options);
  ASSERT_GE(model.level_count(), 4);
  for (const std::size_t at : {17u, 211u}) {
    std::size_t moved = 0;
    const PointSet edited = region_edit(model, at, 0.05, &moved);
    ASSERT_GT(moved, 0u);
    ASSERT_LE(moved * 20, model.point_count(0));  // at most 5 % of level 0
    const Model step = model.deformed(0, edited);
    // From the level the edit made (its changed normals normalized), as the stored version is.
    const Model full = Model::restored(hierarchy, options, {step.level(0)});
    for (int l = 1; l < model.level_count(); ++l) {
      SCOPED_TRACE("edit at " + std::to_string(at) + ", level " + std::to_string(l));
      const LevelResynthesis& r = step.resynthesis()[std::size_t(l)];
      ASSERT_EQ(r.origin, LevelOrigin::kIncremental);
      const Dependants d = brute_force(model.level(l), full.level(l));
      std::printf("edit at %zu (%.1f %% of level 0 moved), level %d: %zu points, %zu redone, "
                  "%zu dependants by position, %zu by position or normal\n",
                  at, 100.0 * double(moved) / double(model.point_count(0)), l, r.points,
                  r.synthesized, d.positions, d.points);
      // Every dependant redone (the levels agree bit for bit), and at most a quarter more (a
      // point whose reach holds a changed point can still come out the same: 3 % of the points
      // redone on the Igea stand-in, up to 11 % here).
      EXPECT_GE(r.synthesized, d.positions);
      EXPECT_LE(r.synthesized * 4, d.positions * 5 + 100);
      const bool lazy_level = lazy && l + 1 == model.level_count();
      if (lazy_level) {
        EXPECT_EQ(r.normals, 0u);  // made when asked (lazy_normals_test counts them)
      } else {
        EXPECT_GE(r.normals, d.points);
        EXPECT_LE(r.normals * 4, d.points * 5 + 100);
      }
      EXPECT_EQ(std::memcmp(step.level(l).positions.data(), full.level(l).positions.data(),
                            full.level(l).size() * sizeof(Vec3)),
                0);
      EXPECT_EQ(std::memcmp(step.level(l).normals.data(), full.level(l).normals.data(),
                            full.level(l).size() * sizeof(Vec3)),
                0);
    }
  }
}

INSTANTIATE_TEST_SUITE_P(Normals, EditDependants, ::testing::Values(false, true),
                         [](const auto& info) { return info.param ? "Lazy" : "Eager"; });

}  // namespace
}  // namespace mps
