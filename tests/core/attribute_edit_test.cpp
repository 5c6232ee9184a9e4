// Attribute edits (issue 26): Model::with_attributes and the selection and value rules. An edit
// changes only what it names: every position and normal of every level, every other channel and
// every unselected value stay bit for bit; an edit of a coarser level carries to the finer ones
// through the stored residuals exactly as a synthesis from the edited level would.

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <vector>

#include "mps/attribute_details.h"
#include "mps/attribute_edit.h"
#include "mps/editing.h"
#include "mps/error.h"
#include "mps/hierarchy.h"
#include "shapes.h"

namespace mps {
namespace {

std::shared_ptr<const Hierarchy> coloured_hierarchy() {
  static const std::shared_ptr<const Hierarchy> h = [] {
    PointSet s = test::bumpy_sphere(4000, 0.05, 6);
    test::add_test_attributes(s);
    AnalysisOptions options;
    options.levels = 3;
    return std::make_shared<const Hierarchy>(analyze(s, options).hierarchy);
  }();
  return h;
}

bool same_bits(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(Vec3)) == 0;
}
bool same_bits(const std::vector<double>& a, const std::vector<double>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(double)) == 0;
}

void expect_same_geometry(const Model& a, const Model& b) {
  ASSERT_EQ(a.level_count(), b.level_count());
  for (int l = 0; l < a.level_count(); ++l) {
    EXPECT_TRUE(same_bits(a.level(l).positions, b.level(l).positions)) << "level " << l;
    EXPECT_TRUE(same_bits(a.level(l).normals, b.level(l).normals)) << "level " << l;
  }
}

PointSelection indices(std::vector<Index> list) {
  PointSelection s;
  s.indices = std::move(list);
  return s;
}

TEST(AttributeEdit, AFinestEditChangesOnlyTheNamedValues) {
  const Model model(coloured_hierarchy());
  const int finest = model.level_count() - 1;
  const PointSet& before = model.level(finest);
  PointSelection box;
  box.kind = PointSelection::Kind::kRegion;
  box.region.box = {Vec3(0, -2, -2), Vec3(2, 2, 2)};  // the half x >= 0
  const std::vector<Index> chosen = selected_points(before.positions, box, "edit");
  ASSERT_GT(chosen.size(), before.size() / 4);
  ASSERT_LT(chosen.size(), 3 * before.size() / 4);
  for (const Index i : chosen) ASSERT_GE(before.positions[i].x(), 0);
  const AttributeValuesChange change =
      set_attribute_values(before.attributes, "color", chosen, {255, 0, 7}, "edit");
  ASSERT_GT(change.changed, 0u);
  const Model edited = model.with_attributes(finest, change.attributes);
  EXPECT_EQ(edited.anchor_level(), finest);
  expect_same_geometry(model, edited);
  for (int l = 0; l < finest; ++l) {
    for (std::size_t k = 0; k < 2; ++k) {
      EXPECT_TRUE(same_bits(edited.level(l).attributes[k].values,
                            model.level(l).attributes[k].values));
    }
  }
  const PointSet& after = edited.level(finest);
  EXPECT_TRUE(same_bits(after.attributes[1].values, before.attributes[1].values));  // intensity
  std::vector<std::uint8_t> selected(before.size(), 0);
  for (const Index i : chosen) selected[i] = 1;
  for (std::size_t i = 0; i < before.size(); ++i) {
    for (std::size_t c = 0; c < 3; ++c) {
      const double want = selected[i] ? std::array<double, 3>{255, 0, 7}[c]
                                      : before.attributes[0].values[3 * i + c];
      ASSERT_EQ(after.attributes[0].values[3 * i + c], want) << i;
    }
  }
  // The model it came from is untouched.
  EXPECT_TRUE(same_bits(model.level(finest).attributes[0].values, before.attributes[0].values));
}

TEST(AttributeEdit, ACoarseEditCarriesToTheFinerLevelsThroughTheResiduals) {
  const Model model(coloured_hierarchy());
  const PointAttributes& coarse = model.level(1).attributes;
  const AttributeValuesChange change =
      set_attribute_values(coarse, "intensity", {3, 10, 40}, {0.25, -1, 7.5}, "edit");
  EXPECT_EQ(change.changed, 3u);
  const Model edited = model.with_attributes(1, change.attributes);
  EXPECT_EQ(edited.anchor_level(), 1);
  expect_same_geometry(model, edited);
  EXPECT_TRUE(same_bits(edited.level(0).attributes[1].values, model.level(0).attributes[1].values));
  EXPECT_EQ(edited.level(1).attributes[1].values[10], -1);
  // Every finer level is what the residuals make of the edited one: what a store that keeps
  // levels 0..1 brings back.
  std::vector<PointSet> kept = {edited.level(0), edited.level(1)};
  const Model restored =
      Model::restored(coloured_hierarchy(), model.synthesis_options(), std::move(kept));
  int changed_finer = 0;
  for (int l = 2; l < model.level_count(); ++l) {
    for (std::size_t k = 0; k < 2; ++k) {
      EXPECT_TRUE(same_bits(edited.level(l).attributes[k].values,
                            restored.level(l).attributes[k].values))
          << "level " << l;
    }
    // Colour was not edited: it stays; intensity follows where a base triangle reads an edited
    // point.
    EXPECT_TRUE(same_bits(edited.level(l).attributes[0].values, model.level(l).attributes[0].values));
    changed_finer += !same_bits(edited.level(l).attributes[1].values,
                                model.level(l).attributes[1].values);
  }
  EXPECT_EQ(changed_finer, model.level_count() - 2);
}

TEST(AttributeEdit, FinerLevelsWhoseValuesStayAreShared) {
  const Model model(coloured_hierarchy());
  const int finest = model.level_count() - 1;
  // Level 1 given its own values: the finer levels come out as they were, and are shared.
  const Model edited = model.with_attributes(1, model.level(1).attributes);
  EXPECT_EQ(edited.level_ptr(finest).get(), model.level_ptr(finest).get());
  // An edit of the finest level shares every coarser level.
  PointAttributes fine = model.level(finest).attributes;
  fine[0].values[0] = fine[0].values[0] == 0 ? 1 : 0;
  const Model painted = model.with_attributes(finest, fine);
  for (int l = 0; l < finest; ++l) {
    EXPECT_EQ(painted.level_ptr(l).get(), model.level_ptr(l).get()) << l;
  }
  EXPECT_NE(painted.level_ptr(finest).get(), model.level_ptr(finest).get());
}

TEST(AttributeEdit, EditingBackGivesTheOriginalBitForBit) {
  const Model model(coloured_hierarchy());
  const int finest = model.level_count() - 1;
  const PointAttributes original = model.level(finest).attributes;
  const AttributeValuesChange change =
      set_attribute_values(original, "color", {5, 6}, {1, 2, 3, 4, 5, 6}, "edit");
  const Model edited = model.with_attributes(finest, change.attributes);
  const Model back = edited.with_attributes(finest, original);
  for (std::size_t k = 0; k < original.size(); ++k) {
    EXPECT_TRUE(same_bits(back.level(finest).attributes[k].values, original[k].values));
  }
  expect_same_geometry(model, back);
}

TEST(AttributeEdit, ALazyFinestLevelKeepsItsNormalsUnmade) {
  SynthesisOptions lazy;
  lazy.lazy_normals = true;
  const Model model(coloured_hierarchy(), lazy);
  const int finest = model.level_count() - 1;
  const std::size_t made = Model::lazy_normals_made();
  const AttributeValuesChange change =
      set_attribute_values(*model.attributes_ptr(finest), "intensity", {0}, {2}, "edit");
  const Model edited = model.with_attributes(finest, change.attributes);
  EXPECT_EQ(Model::lazy_normals_made(), made);
  EXPECT_FALSE(edited.normals_ready(finest));
  const Model eager(coloured_hierarchy());
  EXPECT_TRUE(same_bits(edited.level(finest).normals, eager.level(finest).normals));
  EXPECT_TRUE(same_bits(edited.level(finest).positions, eager.level(finest).positions));
}

TEST(AttributeEdit, HostileValuesAndSelectionsAreRefused) {
  const Model model(coloured_hierarchy());
  const PointAttributes& a = model.level(0).attributes;
  const std::size_t n = model.point_count(0);
  const auto refused = [&](std::string_view name, std::vector<Index> at, std::vector<double> v) {
    EXPECT_THROW(set_attribute_values(a, name, at, v, "edit"), InvalidInput) << name;
  };
  const double nan = std::numeric_limits<double>::quiet_NaN();
  refused("class", {0}, {1});                  // no such channel
  refused("color", {0}, {1, 2});               // neither one tuple nor one per point
  refused("color", {0, 1}, {1, 2, 3, 4});      // (2 points need 3 or 6 values)
  refused("color", {0}, {256, 0, 0});          // beyond uint8
  refused("color", {0}, {-1, 0, 0});
  refused("color", {0}, {2.5, 0, 0});          // not an integer
  refused("color", {0}, {nan, 0, 0});
  refused("intensity", {0}, {nan});
  refused("intensity", {0}, {std::numeric_limits<double>::infinity()});
  refused("intensity", {0}, {1e39});           // beyond float32
  EXPECT_THROW(selected_points(model.level(0).positions, indices({Index(n)}), "edit"),
               InvalidInput);
  EXPECT_THROW(selected_points(model.level(0).positions, indices({1, 2, 1}), "edit"),
               InvalidInput);
  PointSelection empty_box;
  empty_box.kind = PointSelection::Kind::kRegion;
  empty_box.region.box = {Vec3(1, 0, 0), Vec3(0, 1, 1)};
  EXPECT_THROW(selected_points(model.level(0).positions, empty_box, "edit"), InvalidInput);
  PointSelection sphere;
  sphere.kind = PointSelection::Kind::kRegion;
  sphere.region.shape = EraseRegion::Shape::kSphere;
  sphere.region.radius = nan;
  EXPECT_THROW(selected_points(model.level(0).positions, sphere, "edit"), InvalidInput);
  // Layouts other than the level's.
  PointAttributes fewer = a;
  fewer.pop_back();
  EXPECT_THROW(model.with_attributes(0, fewer), InvalidInput);
  PointAttributes bad = a;
  bad[0].values[0] = 300;
  EXPECT_THROW(model.with_attributes(0, bad), InvalidInput);
  EXPECT_THROW(model.with_attributes(model.level_count(), a), InvalidInput);
}

TEST(AttributeEdit, NothingSelectedOrTheSameValuesChangeNothing) {
  const Model model(coloured_hierarchy());
  const PointAttributes& a = model.level(0).attributes;
  PointSelection far;
  far.kind = PointSelection::Kind::kRegion;
  far.region.box = {Vec3(50, 50, 50), Vec3(51, 51, 51)};
  const std::vector<Index> none = selected_points(model.level(0).positions, far, "edit");
  EXPECT_TRUE(none.empty());
  EXPECT_EQ(set_attribute_values(a, "color", none, {1, 2, 3}, "edit").changed, 0u);
  const std::vector<double> own(a[0].values.begin() + 3, a[0].values.begin() + 6);
  EXPECT_EQ(set_attribute_values(a, "color", {1}, own, "edit").changed, 0u);
  // -0 in an integer channel is 0 as stored.
  PointAttributes zeroed = set_attribute_values(a, "color", {1}, {0, 0, 0}, "edit").attributes;
  EXPECT_EQ(set_attribute_values(zeroed, "color", {1}, {-0.0, 0, 0}, "edit").changed, 0u);
}

// Issue 26, band scaling of attribute details: without scale_attributes the colours stay bit for
// bit whatever the factors; with it the residuals of each band scale by its factor (a band of
// factor 1 stays); positions are the same either way.
TEST(AttributeBandScaling, TheFactorsScaleAttributeResidualsOnlyWhenAsked) {
  const Model model(coloured_hierarchy());
  ASSERT_EQ(model.level_count(), 3);
  const Model plain = model.with_band_scaling({1, 2}, false);
  const Model scaled = model.with_band_scaling({1, 2}, true);
  EXPECT_TRUE(scaled.synthesis_options().scale_attributes);
  expect_same_geometry(plain, scaled);
  for (int l = 0; l < 3; ++l) {
    for (std::size_t k = 0; k < 2; ++k) {
      EXPECT_TRUE(same_bits(plain.level(l).attributes[k].values,
                            model.level(l).attributes[k].values));
    }
  }
  EXPECT_TRUE(same_bits(scaled.level(1).attributes[0].values, model.level(1).attributes[0].values));
  const PointAttributes want =
      synthesize_attributes(scaled.level(1).attributes, coloured_hierarchy()->details[2], 2);
  for (std::size_t k = 0; k < 2; ++k) {
    EXPECT_TRUE(same_bits(scaled.level(2).attributes[k].values, want[k].values));
    EXPECT_FALSE(same_bits(scaled.level(2).attributes[k].values,
                           model.level(2).attributes[k].values));
  }
  // Turning it off again rebuilds the colours exactly; a model derived by an edit keeps it.
  const Model back = scaled.with_band_scaling({1, 2}, false);
  EXPECT_TRUE(same_bits(back.level(2).attributes[0].values, model.level(2).attributes[0].values));
  EXPECT_TRUE(scaled.with_band_factors({1, 2}).synthesis_options().scale_attributes);
}

}  // namespace
}  // namespace mps
