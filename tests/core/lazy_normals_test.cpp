// Lazy normals (issue 28): under SynthesisOptions::lazy_normals a Model computes its finest
// level's normals when someone first asks for them. A reader of positions alone computes none
// (counted, not timed), and the normals, made in full or from the previous version's, are bit
// for bit those of an eager model.
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <cstring>
#include <memory>

#include "mps/editing.h"
#include "region_edit.h"
#include "shapes.h"

namespace mps {
namespace {

bool same_bits(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  return a.size() == b.size() &&
         (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(Vec3)) == 0);
}

/// Level 0 with the region around point `at` holding about `share` of it lifted along the
/// normal there.
PointSet region_edit(const Model& model, std::size_t at, double share) {
  return test::lifted_region(model, 0, at, share, 0.15);
}

class LazyNormals : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    hierarchy_ = new std::shared_ptr<const Hierarchy>(
        std::make_shared<const Hierarchy>(analyze(test::bumpy_sphere(30000, 0.05, 6)).hierarchy));
  }
  static void TearDownTestSuite() { delete hierarchy_; }
  static Model model(bool lazy) {
    SynthesisOptions options;
    options.lazy_normals = lazy;
    return Model(*hierarchy_, options);
  }
  static std::shared_ptr<const Hierarchy>* hierarchy_;
};
std::shared_ptr<const Hierarchy>* LazyNormals::hierarchy_ = nullptr;

TEST_F(LazyNormals, PositionsAloneComputeNoNormals) {
  const Model lazy = model(true);
  const Model eager = model(false);
  const int finest = lazy.level_count() - 1;
  ASSERT_GE(finest, 3);
  const std::size_t before = Model::lazy_normals_made();
  EXPECT_FALSE(lazy.normals_ready(finest));
  EXPECT_TRUE(lazy.normals_ready(finest - 1));  // the finest level's MLS input
  EXPECT_TRUE(same_bits(*lazy.positions_ptr(finest), eager.level(finest).positions));
  EXPECT_EQ(Model::lazy_normals_made(), before);
  EXPECT_FALSE(lazy.normals_ready(finest));
  // Asking for the level makes them, once.
  EXPECT_TRUE(same_bits(lazy.level(finest).normals, eager.level(finest).normals));
  EXPECT_EQ(Model::lazy_normals_made(), before + lazy.point_count(finest));
  EXPECT_TRUE(lazy.normals_ready(finest));
  (void)lazy.level(finest);
  EXPECT_EQ(Model::lazy_normals_made(), before + lazy.point_count(finest));
}

TEST_F(LazyNormals, EditedModelsMatchEagerOnesBitForBit) {
  const Model lazy = model(true);
  const Model eager = model(false);
  const int finest = lazy.level_count() - 1;
  for (const bool previous_made : {false, true}) {
    if (previous_made) (void)lazy.level(finest);
    const PointSet edited = region_edit(lazy, 17, 0.05);
    const Model l = lazy.deformed(0, edited);
    const Model e = eager.deformed(0, edited);
    ASSERT_EQ(l.resynthesis()[std::size_t(finest)].origin, LevelOrigin::kIncremental);
    EXPECT_EQ(l.resynthesis()[std::size_t(finest)].normals, 0u);
    EXPECT_FALSE(l.normals_ready(finest));
    const std::size_t before = Model::lazy_normals_made();
    for (int level = 0; level <= finest; ++level) {
      EXPECT_TRUE(same_bits(l.level(level).positions, e.level(level).positions)) << level;
      EXPECT_TRUE(same_bits(l.level(level).normals, e.level(level).normals)) << level;
    }
    // Made from the previous version's normals only where that one had made them: then just
    // the points the edit reaches, as the eager step computed.
    const std::size_t made = Model::lazy_normals_made() - before;
    if (previous_made) {
      EXPECT_EQ(made, e.resynthesis()[std::size_t(finest)].normals);
      EXPECT_LT(made, l.point_count(finest));
    } else {
      EXPECT_EQ(made, l.point_count(finest));
    }
  }
}

TEST_F(LazyNormals, ChainedEditsAndAnEditOfTheFinestLevel) {
  const Model lazy = model(true);
  const Model eager = model(false);
  const int finest = lazy.level_count() - 1;
  Model l = lazy, e = eager;
  for (std::size_t i = 0; i < 3; ++i) {
    const PointSet edited = region_edit(l, 5 + 40 * i, 0.03);
    l = l.deformed(0, edited);
    e = e.deformed(0, edited);
    if (i == 1) (void)l.level(finest);  // the third edit finds its previous version's normals
  }
  EXPECT_TRUE(same_bits(l.level(finest).normals, e.level(finest).normals));
  // Editing the finest level itself reads its normals.
  PointSet fine = l.level(finest);
  fine.positions[0] += Vec3(1e-3, 0, 0);
  const Model lf = l.deformed(finest, fine);
  const Model ef = e.deformed(finest, fine);
  EXPECT_TRUE(same_bits(lf.level(finest).normals, ef.level(finest).normals));
}

}  // namespace
}  // namespace mps
