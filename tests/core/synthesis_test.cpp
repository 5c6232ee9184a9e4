// Synthesis of one level (Section 5) from details extracted on the same coarse surface: it must
// give the fine points back (both variants), apply band factors to delta exactly, and follow a
// scaling of the coarse level as each DetailScaling says.
#include <gtest/gtest.h>

#include <Eigen/Geometry>

#include <cmath>

#include "mps/details.h"
#include "mps/error.h"
#include "mps/synthesis.h"
#include "shapes.h"

namespace mps {
namespace {

struct Extracted {
  PointSet coarse = test::sphere(2000, 1, Vec3(0.3, -0.2, 0.1));
  std::vector<Vec3> fine;
  DetailExtraction details;
  Scalar unit = 0;

  explicit Extracted(DetailScaling scaling = DetailScaling::kNone) {
    for (const Vec3& p : test::bumpy_sphere(10000, 0.02, 5).positions) {
      fine.push_back(p + Vec3(0.3, -0.2, 0.1));
    }
    const MlsSurface surface(coarse);
    DetailOptions options;
    options.scaling = scaling;
    details = extract_details(fine, surface, options);
    unit = bounding_box(fine).largest_side();
  }
};

LevelSynthesis synthesize(const PointSet& coarse, const DetailLevel& details,
                          SynthesisVariant variant, Scalar band = 1,
                          DetailScaling scaling = DetailScaling::kNone) {
  const MlsSurface surface(coarse);
  LevelSynthesisOptions options;
  options.variant = variant;
  options.band_factor = band;
  options.scaling = scaling;
  return synthesize_level(surface, details, options);
}

TEST(Synthesis, BothVariantsGiveTheFinePointsBack) {
  const Extracted e;
  for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    const LevelSynthesis s = synthesize(e.coarse, e.details.details, v);
    ASSERT_EQ(s.points.size(), e.fine.size());
    const PointError err = point_error(s.points.positions, e.fine, e.unit);
    EXPECT_LE(err.rms, 1e-7) << int(v);
    EXPECT_LE(err.max, 1e-6) << int(v);
    const PointError base = point_error(s.base_points, e.details.projected, e.unit);
    EXPECT_LE(base.max, 1e-6) << int(v);
    EXPECT_EQ(s.intersection_failures, 0u);
  }
}

TEST(Synthesis, NoisyCoarseSurfaceBothVariantsGiveThePointsBack) {
  // Covariance normals of a coarse level a quarter of its spacing off the sphere turn fast: Eq. 11
  // needs the fallbacks of details.cpp for some points, and Eq. 15 its bracketed fallback for
  // some lines that are nearly tangent to the surface.
  PointSet coarse = test::sphere(2000, 1, Vec3::Zero(), 0.02, 11);
  coarse.normals.clear();
  const std::vector<Vec3> fine = test::sphere(10000, 1, Vec3::Zero(), 0.02, 12).positions;
  const MlsSurface surface(coarse);
  const DetailExtraction e = extract_details(fine, surface);
  const Scalar unit = bounding_box(fine).largest_side();
  for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    LevelSynthesisOptions options;
    options.variant = v;
    const LevelSynthesis s = synthesize_level(surface, e.details, options);
    const PointError err = point_error(s.points.positions, fine, unit);
    EXPECT_LE(err.rms, 1e-7) << int(v);
    EXPECT_LE(err.max, 1e-6) << int(v);
    EXPECT_EQ(s.intersection_failures, 0u) << int(v);
  }
}

TEST(Synthesis, NormalsAreUnitCovarianceNormalsOrientedOutward) {
  const Extracted e;
  const LevelSynthesis s = synthesize(e.coarse, e.details.details, SynthesisVariant::kExact);
  ASSERT_TRUE(s.points.has_normals());
  for (std::size_t i = 0; i < s.points.size(); ++i) {
    EXPECT_NEAR(s.points.normals[i].norm(), 1, 1e-12);
    const Vec3 radial = (s.points.positions[i] - Vec3(0.3, -0.2, 0.1)).normalized();
    // Bumps of amplitude 0.02 and frequency 5 tilt the normal by well under 30 degrees.
    EXPECT_GT(s.points.normals[i].dot(radial), std::cos(M_PI / 6)) << i;
  }
}

TEST(Synthesis, BandFactorZeroPutsPointsOnTheCoarseSurface) {
  const Extracted e;
  const MlsSurface surface(e.coarse);
  const LevelSynthesis s = synthesize(e.coarse, e.details.details, SynthesisVariant::kExact, 0);
  for (std::size_t i = 0; i < s.points.size(); ++i) {
    EXPECT_EQ(s.points.positions[i], s.base_points[i]);
    const LocalFrame f = surface.frame(s.points.positions[i]);
    EXPECT_LT(std::abs(f.implicit), 1e-8 * f.h) << i;
  }
}

TEST(Synthesis, BandFactorTwoDoublesDelta) {
  const Extracted e;
  for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    const LevelSynthesis one = synthesize(e.coarse, e.details.details, v, 1);
    const LevelSynthesis two = synthesize(e.coarse, e.details.details, v, 2);
    for (std::size_t i = 0; i < one.points.size(); ++i) {
      ASSERT_EQ(one.base_points[i], two.base_points[i]);
      const Vec3 d1 = one.points.positions[i] - one.base_points[i];
      const Vec3 d2 = two.points.positions[i] - two.base_points[i];
      EXPECT_LE((d2 - 2 * d1).norm(), 1e-12 * e.unit) << i;
      // ... and the original offset was n(q) delta of the input.
      EXPECT_LE((one.points.positions[i] - e.fine[i]).norm(), 1e-6 * e.unit);
    }
  }
}

/// The coarse level scaled by s about the origin; normals unchanged.
PointSet scaled(const PointSet& p, Scalar s) {
  PointSet out = p;
  for (Vec3& x : out.positions) x *= s;
  return out;
}

TEST(Synthesis, ScalingModesFollowAUniformScalingOfTheCoarseLevel) {
  const Scalar s = 2.5;
  // kLength: details scale like lengths, so the whole fine level scales by s.
  {
    const Extracted e(DetailScaling::kLength);
    const LevelSynthesis out = synthesize(scaled(e.coarse, s), e.details.details,
                                          SynthesisVariant::kExact, 1, DetailScaling::kLength);
    std::vector<Vec3> expected;
    for (const Vec3& p : e.fine) expected.push_back(s * p);
    EXPECT_LE(point_error(out.points.positions, expected, s * e.unit).rms, 1e-6);
  }
  // kArea: delta scales by s^2; kNone: delta keeps its length. q scales by s in both.
  for (const DetailScaling mode : {DetailScaling::kArea, DetailScaling::kNone}) {
    const Extracted e(mode);
    const LevelSynthesis out =
        synthesize(scaled(e.coarse, s), e.details.details, SynthesisVariant::kExact, 1, mode);
    const Scalar factor = mode == DetailScaling::kArea ? s * s : 1;
    for (std::size_t i = 0; i < e.fine.size(); i += 5) {
      const Vec3 q = e.details.projected[i];
      const Vec3 offset = e.fine[i] - q;
      EXPECT_LE((out.base_points[i] - s * q).norm(), 1e-6 * s * e.unit) << i;
      EXPECT_LE((out.points.positions[i] - out.base_points[i] - factor * offset).norm(),
                1e-6 * s * e.unit)
          << i;
    }
  }
}

TEST(Synthesis, InvalidDetailsAreRejected) {
  Extracted e;
  const MlsSurface surface(e.coarse);
  DetailLevel no_tilde = e.details.details;
  no_tilde.delta_tilde.clear();
  LevelSynthesisOptions fast;
  fast.variant = SynthesisVariant::kFast;
  EXPECT_THROW(synthesize_level(surface, no_tilde, fast), InvalidInput);
  EXPECT_NO_THROW(synthesize_level(surface, no_tilde));  // the exact variant needs no delta_tilde

  DetailLevel bad_index = e.details.details;
  bad_index.triangles[17][2] = static_cast<Index>(e.coarse.size());
  EXPECT_THROW(synthesize_level(surface, bad_index), InvalidInput);

  DetailLevel short_arrays = e.details.details;
  short_arrays.beta2.pop_back();
  EXPECT_THROW(synthesize_level(surface, short_arrays), InvalidInput);
}

}  // namespace
}  // namespace mps
