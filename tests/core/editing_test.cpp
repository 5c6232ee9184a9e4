// Editing helpers and the immutable Model (editing.h): transforms, region fall-off, explicit
// positions, deformations carried up the hierarchy, band factors, sharing between snapshots.
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <cmath>

#include "mps/editing.h"
#include "mps/error.h"
#include "mps/mls.h"
#include "shapes.h"

namespace mps {
namespace {

/// Reconstruction error on generated shapes, relative to the bounding box: what is achieved, x2
/// (as in reconstruction_test.cpp; RMS 8.0e-10 on this bumpy sphere at e6f365f).
constexpr Scalar kExactGenerated = 2.5e-9;

Affine3x4 rotation_about_z(Scalar angle, const Vec3& translation = Vec3::Zero()) {
  Affine3x4 m;
  m.leftCols<3>() = Eigen::AngleAxis<Scalar>(angle, Vec3::UnitZ()).toRotationMatrix();
  m.col(3) = translation;
  return m;
}

TEST(TransformPoints, MovesPositionsAndNormals) {
  PointSet s = test::sphere(500, 2, Vec3(1, 0, 0));
  const PointSet before = s;
  const Affine3x4 m = rotation_about_z(0.5, Vec3(0, 1, 2));
  transform_points(s, m);
  for (std::size_t i = 0; i < s.size(); ++i) {
    EXPECT_LE((s.positions[i] - (m.leftCols<3>() * before.positions[i] + m.col(3))).norm(), 1e-12);
    EXPECT_LE((s.normals[i] - m.leftCols<3>() * before.normals[i]).norm(), 1e-12);
  }
  // A non-uniform scaling maps normals by the inverse transpose: still normal to the surface.
  PointSet e = test::sphere(500);
  Affine3x4 stretch = identity_affine();
  stretch(0, 0) = 3;
  transform_points(e, stretch);
  for (std::size_t i = 0; i < e.size(); ++i) {
    const Vec3& p = e.positions[i];
    const Vec3 gradient(p.x() / 9, p.y(), p.z());  // of x^2/9 + y^2 + z^2
    EXPECT_GT(e.normals[i].dot(gradient.normalized()), 1 - 1e-12) << i;
    EXPECT_NEAR(e.normals[i].norm(), 1, 1e-12);
  }
}

TEST(TransformPoints, RejectsSingularAndNonFinite) {
  PointSet s = test::sphere(100);
  Affine3x4 flat = identity_affine();
  flat(2, 2) = 0;
  EXPECT_THROW(transform_points(s, flat), InvalidInput);
  Affine3x4 nan = identity_affine();
  nan(0, 3) = std::nan("");
  EXPECT_THROW(transform_points(s, nan), InvalidInput);
}

TEST(TransformRegion, FallsOffSmoothlyAndLeavesTheRestAlone) {
  PointSet s = test::height_field(60, 0.0);
  const PointSet before = s;
  Affine3x4 lift = identity_affine();
  lift.col(3) = Vec3(0, 0, 0.3);
  const Vec3 center(0.2, -0.1, 0);
  const Scalar radius = 0.5;
  const std::size_t moved = transform_region(s, lift, center, radius);
  std::size_t inside = 0;
  for (std::size_t i = 0; i < s.size(); ++i) {
    const Scalar d = (before.positions[i] - center).norm();
    const Scalar w = d < radius ? std::pow(1 - (d / radius) * (d / radius), 3) : 0;
    EXPECT_NEAR(s.positions[i].z(), 0.3 * w, 1e-12) << i;
    EXPECT_EQ(s.positions[i].head<2>(), before.positions[i].head<2>());
    inside += w > 0 ? 1 : 0;
    // Normals: unchanged far away, still unit and upward everywhere (the bump is gentle).
    EXPECT_NEAR(s.normals[i].norm(), 1, 1e-9);
    EXPECT_GT(s.normals[i].z(), 0.5) << i;
    if (d > radius + 0.2) {
      EXPECT_EQ(s.normals[i], before.normals[i]) << i;
    }
  }
  EXPECT_EQ(moved, inside);
  EXPECT_GT(moved, 100u);
  EXPECT_THROW(transform_region(s, lift, center, -1), InvalidInput);
}

TEST(SetPositions, ValidatesIndicesAndPositions) {
  PointSet s = test::sphere(300);
  EXPECT_THROW(set_positions(s, {1, 2}, {Vec3::Zero()}), InvalidInput);
  EXPECT_THROW(set_positions(s, {300}, {Vec3::Zero()}), InvalidInput);
  EXPECT_THROW(set_positions(s, {4, 4}, {Vec3::Zero(), Vec3::Zero()}), InvalidInput);
  EXPECT_THROW(set_positions(s, {4}, {Vec3(std::nan(""), 0, 0)}), InvalidInput);
  const Vec3 target = 1.05 * s.positions[7];
  set_positions(s, {7}, {target});
  EXPECT_EQ(s.positions[7], target);
  EXPECT_GT(s.normals[7].dot(target.normalized()), 0.9);
}

class ModelTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    input_ = new PointSet(test::bumpy_sphere(12000, 0.05, 6));
    analysis_ = new AnalysisResult(analyze(*input_));
  }
  static void TearDownTestSuite() {
    delete analysis_;
    delete input_;
  }
  static std::shared_ptr<const Hierarchy> hierarchy() {
    return std::make_shared<const Hierarchy>(analysis_->hierarchy);
  }
  static Scalar unit() { return bounding_box(input_->positions).largest_side(); }
  static PointSet* input_;
  static AnalysisResult* analysis_;
};
PointSet* ModelTest::input_ = nullptr;
AnalysisResult* ModelTest::analysis_ = nullptr;

TEST_F(ModelTest, FreshModelIsTheReconstruction) {
  const Model m(hierarchy());
  ASSERT_EQ(m.level_count(), analysis_->hierarchy.level_count());
  EXPECT_EQ(m.anchor_level(), 0);
  EXPECT_LE(point_error(m.level(m.level_count() - 1).positions, input_->positions, unit()).rms,
            kExactGenerated);
  EXPECT_THROW(m.level(m.level_count()), InvalidInput);
  EXPECT_THROW(m.level(-1), InvalidInput);
}

TEST_F(ModelTest, DeformationRidesUpAndSharesCoarserLevels) {
  const Model m(hierarchy());
  const int level = 1;
  PointSet rotated = m.level(level);
  const Affine3x4 motion = rotation_about_z(1.1, Vec3(0.5, 0, -0.25));
  transform_points(rotated, motion);
  const Model d = m.deformed(level, rotated);
  EXPECT_EQ(d.anchor_level(), level);
  EXPECT_EQ(d.level_ptr(0), m.level_ptr(0));  // shared, not copied
  EXPECT_NE(d.level_ptr(level), m.level_ptr(level));
  // A rigid motion of level 1 moves every finer level alike.
  const PointSet& finest = d.level(d.level_count() - 1);
  std::vector<Vec3> expected;
  for (const Vec3& p : input_->positions) expected.push_back(motion.leftCols<3>() * p + motion.col(3));
  EXPECT_LE(point_error(finest.positions, expected, unit()).rms, kExactGenerated);
  // The original snapshot is untouched.
  EXPECT_LE(point_error(m.level(m.level_count() - 1).positions, input_->positions, unit()).rms,
            kExactGenerated);

  // Deforming a coarser level afterwards replaces the earlier deformation's levels.
  const Model back = d.deformed(0, m.level(0));
  EXPECT_EQ(back.anchor_level(), 0);
  EXPECT_LE(
      point_error(back.level(back.level_count() - 1).positions, input_->positions, unit()).rms,
      kExactGenerated);

  PointSet wrong = m.level(level);
  wrong.positions.pop_back();
  wrong.normals.pop_back();
  EXPECT_THROW(m.deformed(level, wrong), InvalidInput);
  EXPECT_THROW(m.deformed(m.level_count(), m.level(0)), InvalidInput);
}

TEST_F(ModelTest, DeformedLevelWithoutNormalsGetsCovarianceNormals) {
  const Model m(hierarchy());
  PointSet bare;
  bare.positions = m.level(1).positions;
  const Model d = m.deformed(1, bare);
  ASSERT_TRUE(d.level(1).has_normals());
  for (std::size_t i = 0; i < bare.size(); ++i) {
    EXPECT_GT(d.level(1).normals[i].dot(m.level(1).normals[i]), 0) << i;
  }
}

TEST_F(ModelTest, BandFactorsResynthesizeAboveTheAnchor) {
  const Model m(hierarchy());
  std::vector<Scalar> factors(static_cast<std::size_t>(m.level_count() - 1), 1);
  factors.back() = 0;
  const Model smooth = m.with_band_factors(factors);
  EXPECT_EQ(smooth.synthesis_options().band_factors, factors);
  const int finest = m.level_count() - 1;
  EXPECT_EQ(smooth.level_ptr(finest - 1)->positions, m.level(finest - 1).positions);
  EXPECT_GT(point_error(smooth.level(finest).positions, input_->positions, unit()).rms, 1e-4);
  const Model again = smooth.with_band_factors({});
  EXPECT_LE(point_error(again.level(finest).positions, input_->positions, unit()).rms, kExactGenerated);
  EXPECT_THROW(m.with_band_factors({std::nan("")}), InvalidInput);
}

// Band scaling above a deformed level >= 1 (issue 15 section 0). A round trip of analysis and
// synthesis cannot see which factor scales which band when every factor is 1, and with the anchor
// at level 0 a band index counted from the synthesis start is the right one by luck. Here the
// anchor is level 1 and only the band that builds level 2 is zeroed, coarsest band first
// ({1, 0, 1} on four levels): level 2 must lie on the MLS surface of the deformed level 1, the
// levels up to the anchor must stay as they were, and the finer bands (factor 1) must be what plain
// synthesis makes of the scaled level 2.
TEST(BandScalingOfADeformedLevel, ZeroedBandLiesOnTheSurfaceBelowAndTheOthersAreUnscaled) {
  // At least four levels: the zeroed band and one finer band above the anchor. 40,000 points give
  // four whether the depth stops at min_level_points (here) or at a coarsest level of at most
  // 2,000 points; max_levels caps it at four either way.
  const PointSet input = test::bumpy_sphere(40000, 0.05, 6);
  AnalysisOptions options;
  options.max_levels = 4;
  options.min_level_points = 100;
  const auto hierarchy = std::make_shared<const Hierarchy>(analyze(input, options).hierarchy);
  const Hierarchy& h = *hierarchy;
  const int levels = h.level_count();
  ASSERT_GE(levels, 4);
  const Scalar unit = bounding_box(input.positions).largest_side();

  const int anchor = 1;
  const Model original(hierarchy);
  PointSet edited = original.level(anchor);
  // A twist and a push of one cap: a deformation, not a rigid motion.
  Affine3x4 twist = rotation_about_z(0.4, Vec3(0.15, 0, 0.1));
  twist.leftCols<3>() *= 1.1;
  ASSERT_GT(transform_region(edited, twist, Vec3(0.6, 0.3, 0.7), 0.9, h.normal_k), 50u);
  const Model deformed = original.deformed(anchor, edited);
  ASSERT_EQ(deformed.anchor_level(), anchor);

  std::vector<Scalar> factors(static_cast<std::size_t>(levels - 1), 1);
  factors[static_cast<std::size_t>(anchor)] = 0;  // the band that builds level anchor + 1
  const Model scaled = deformed.with_band_factors(factors);
  ASSERT_EQ(scaled.level_count(), levels);

  // Up to the anchor nothing changes.
  for (int l = 0; l <= anchor; ++l) {
    EXPECT_EQ(point_error(scaled.level(l).positions, deformed.level(l).positions).max, 0)
        << "level " << l;
  }
  // The zeroed band: p = q, on S of the deformed anchor level. Eq. 15 stops at |n^T(q - a)| <=
  // 1e-8 h (MlsOptions::intersection_tolerance).
  const PointSet& zeroed = scaled.level(anchor + 1);
  const MlsSurface below(scaled.level(anchor), h.mls);
  Scalar worst = 0;
  for (const Vec3& p : zeroed.positions) {
    const LocalFrame f = below.frame(p);
    worst = std::max(worst, std::abs(f.implicit) / f.h);
  }
  EXPECT_LT(worst, 1e-8);
  // ... and it did remove a band: the bumps are 0.05 high.
  EXPECT_GT(point_error(zeroed.positions, deformed.level(anchor + 1).positions, unit).rms, 1e-3);
  // The finer bands, factor 1: plain synthesis from the scaled level.
  const std::vector<PointSet> plain = synthesize_levels(h, anchor + 1, zeroed);
  ASSERT_EQ(static_cast<int>(plain.size()), levels - anchor - 2);
  for (int l = anchor + 2; l < levels; ++l) {
    const PointSet& expected = plain[static_cast<std::size_t>(l - anchor - 2)];
    EXPECT_LE(point_error(scaled.level(l).positions, expected.positions, unit).max, 1e-12)
        << "level " << l;
  }
  // A factor of a band below the anchor has no effect while the anchor stays.
  std::vector<Scalar> below_anchor = factors;
  below_anchor[0] = 3;
  const Model ignored = deformed.with_band_factors(below_anchor);
  for (int l = anchor + 1; l < levels; ++l) {
    EXPECT_EQ(point_error(ignored.level(l).positions, scaled.level(l).positions).max, 0)
        << "level " << l;
  }
}

// Issue 17: level 0 translated by 1e300, then by 1e308 more. Synthesis then meets coordinates
// whose differences and squares overflow; through the server it read freed memory through stale
// kNN indices (an ASan heap-use-after-free in MlsSurface's cache). Whatever it computes, it must
// keep every level's point count. This path passes under MPS_SANITIZE with and without the kNN
// fix (the stale indices need a particular call history); KnnIndex.NonFiniteDistances... in
// knn_test is the reproducer that fails without it.
TEST_F(ModelTest, AbsurdTranslationsStayInBounds) {
  const Model m(hierarchy());
  PointSet far = m.level(0);
  Affine3x4 shift = identity_affine();
  shift(0, 3) = 1e300;
  transform_points(far, shift);
  const Model moved = m.deformed(0, far);
  shift(0, 3) = 1e308;
  transform_points(far, shift);
  const Model farther = moved.deformed(0, far);
  for (int l = 0; l < m.level_count(); ++l) EXPECT_EQ(farther.level(l).size(), m.level(l).size());
}

}  // namespace
}  // namespace mps
