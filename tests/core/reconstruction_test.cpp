// Full analysis and synthesis (Sections 4 and 5): exact reconstruction, level sizes, invariance
// under rigid motions (and uniform scaling with DetailScaling::kLength), band scaling, edge cases,
// thread-count independence, and the real scans of ../shared/data when present.
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <string>

#include "mps/editing.h"
#include "mps/error.h"
#include "mps/hierarchy.h"
#include "mps/io.h"
#include "mps/mls.h"
#include "shapes.h"
#include "shared_data.h"

namespace mps {
namespace {

/// The bar: RMS error <= 1e-6 of the bounding box's largest side. The floor for the scans
/// and for comparisons of two analyses.
constexpr Scalar kExact = 1e-6;
/// What reconstruction achieves on the generated shapes, x2. Measured at e6f365f: RMS 3.2e-10 ..
/// 8.5e-10 on the finest levels (sphere, torus, height field, bumpy sphere, duplicates, coplanar),
/// 1.22e-9 on the sphere's level 1, in both variants.
constexpr Scalar kExactGenerated = 2.5e-9;

Scalar unit_of(const PointSet& p) { return bounding_box(p.positions).largest_side(); }

/// Prints a measured RMS (the values kExactGenerated is derived from) and returns it.
Scalar logged(const std::string& what, Scalar rms) {
  std::printf("%s: RMS %.3g\n", what.c_str(), rms);
  return rms;
}

bool all_finite(const std::vector<Vec3>& v) {
  for (const Vec3& x : v) {
    if (!x.allFinite()) return false;
  }
  return true;
}

SynthesisOptions variant(SynthesisVariant v) {
  SynthesisOptions o;
  o.variant = v;
  return o;
}

struct ShapeCase {
  std::string name;
  PointSet points;
};

std::vector<ShapeCase> shapes() {
  return {
      {"sphere", test::sphere(20000)},
      {"torus", test::torus(220, 80)},
      {"height_field", test::height_field(130)},             // open: boundary all round
      {"bumpy_sphere", test::bumpy_sphere(20000, 0.05, 6)},  // no normals: estimated
  };
}

// The input level keeps the input's normals by default; on request it gets the covariance
// normals synthesis computes for it. The hierarchy is the same either way.
TEST(Reconstruction, InputNormalsOnRequestAreTheSynthesizedOnes) {
  const PointSet input = test::torus(120, 50);  // analytic normals
  ASSERT_TRUE(input.has_normals());
  AnalysisOptions options;
  const AnalysisResult kept = analyze(input, options);
  options.synthesize_input_normals = true;
  const AnalysisResult synthesized_normals = analyze(input, options);
  const int finest = kept.hierarchy.finest_level();
  const auto uf = static_cast<std::size_t>(finest);
  PointSet normalized = input;
  normalize_normals(normalized);
  for (std::size_t i = 0; i < input.size(); ++i) {
    ASSERT_EQ(kept.levels[uf].normals[i], normalized.normals[i]) << i;
    ASSERT_LT((normalized.normals[i] - input.normals[i].normalized()).norm(), 1e-15) << i;
  }
  const std::vector<PointSet> levels = synthesize(synthesized_normals.hierarchy);
  for (std::size_t i = 0; i < input.size(); ++i) {
    ASSERT_GT(levels[uf].normals[i].dot(synthesized_normals.levels[uf].normals[i]), 0.99) << i;
  }
  ASSERT_EQ(kept.hierarchy.details[uf].delta, synthesized_normals.hierarchy.details[uf].delta);
  ASSERT_EQ(kept.hierarchy.details[uf].triangles, synthesized_normals.hierarchy.details[uf].triangles);
}

class Reconstruction : public ::testing::TestWithParam<std::size_t> {};

TEST_P(Reconstruction, BothVariantsReproduceTheInput) {
  const ShapeCase shape = shapes()[GetParam()];
  const AnalysisResult a = analyze(shape.points);
  const Hierarchy& h = a.hierarchy;
  ASSERT_GE(h.level_count(), 3) << shape.name;
  ASSERT_EQ(h.point_count(h.finest_level()), shape.points.size());
  const Scalar unit = unit_of(shape.points);
  for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    SynthesisStats stats;
    const std::vector<PointSet> levels = synthesize(h, variant(v), -1, &stats);
    ASSERT_EQ(static_cast<int>(levels.size()), h.level_count());
    ASSERT_TRUE(all_finite(levels.back().positions));
    const PointError err = point_error(levels.back().positions, shape.points.positions, unit);
    std::printf("%s variant %d: RMS %.3g, max %.3g\n", shape.name.c_str(), int(v), err.rms,
                err.max);
    EXPECT_LE(err.rms, kExactGenerated) << shape.name << " variant " << int(v) << " max " << err.max;
    // Every intermediate level is the one analysis used, normals included (the finest level's
    // normals are the input's: see InputNormalsOnRequestAreTheSynthesizedOnes).
    for (int l = 1; l < h.level_count(); ++l) {
      const auto ul = static_cast<std::size_t>(l);
      EXPECT_LE(logged(shape.name + " level " + std::to_string(l),
                       point_error(levels[ul].positions, a.levels[ul].positions, unit).rms),
                kExactGenerated)
          << shape.name << " level " << l;
      if (l == h.finest_level()) continue;
      std::size_t flipped = 0;
      for (std::size_t i = 0; i < levels[ul].size(); ++i) {
        flipped += levels[ul].normals[i].dot(a.levels[ul].normals[i]) < 0.99 ? 1 : 0;
      }
      EXPECT_EQ(flipped, 0u) << shape.name << " level " << l;
    }
    EXPECT_EQ(stats.points, [&] {
      std::size_t n = 0;
      for (const PointSet& p : levels) n += p.size();
      return n;
    }());
  }
}

TEST_P(Reconstruction, EachCoarserLevelHasAThirdToAFifthOfThePoints) {
  const ShapeCase shape = shapes()[GetParam()];
  const AnalysisResult a = analyze(shape.points);
  const Hierarchy& h = a.hierarchy;
  for (int l = 1; l < h.level_count(); ++l) {
    const Scalar ratio = Scalar(h.point_count(l)) / Scalar(h.point_count(l - 1));
    // "About 1/3 to 1/5" (issue 2): ratios of 2.5 .. 5.5 between consecutive levels.
    EXPECT_GE(ratio, 2.5) << shape.name << " level " << l;
    EXPECT_LE(ratio, 5.5) << shape.name << " level " << l;
  }
  EXPECT_GE(h.point_count(0), AnalysisOptions{}.min_level_points);
  ASSERT_EQ(a.stats.levels.size(), static_cast<std::size_t>(h.level_count()));
  for (int l = 0; l < h.level_count(); ++l) {
    EXPECT_EQ(a.stats.levels[static_cast<std::size_t>(l)].points, h.point_count(l));
  }
}

INSTANTIATE_TEST_SUITE_P(Shapes, Reconstruction, ::testing::Range<std::size_t>(0, 4),
                         [](const auto& info) { return shapes()[info.param].name; });

Affine3x4 rigid_motion() {
  Affine3x4 m;
  const Mat3 rotation = (Eigen::AngleAxis<Scalar>(0.7, Vec3(1, 2, -0.5).normalized()) *
                         Eigen::AngleAxis<Scalar>(-1.9, Vec3::UnitZ()))
                            .toRotationMatrix();
  m.leftCols<3>() = rotation;
  m.col(3) = Vec3(3.5, -1.25, 0.8);
  return m;
}

std::vector<Vec3> undo(const std::vector<Vec3>& points, const Affine3x4& m) {
  const Mat3 inverse = m.leftCols<3>().inverse();
  std::vector<Vec3> out;
  out.reserve(points.size());
  for (const Vec3& p : points) out.push_back(inverse * (p - m.col(3)));
  return out;
}

/// Share of the points of level l whose r fell outside T (Section 4.2.3).
Scalar outside_share(const AnalysisResult& a, int l) {
  return Scalar(a.stats.levels[static_cast<std::size_t>(l)].outcomes.outside_triangle) /
         Scalar(a.hierarchy.point_count(l));
}

// Section 4.2.3's "no more than 2 % of all cases" on open surfaces, level by level, and what
// each of the two boundary measures does: with plain centroids the coarse level ends half a
// cluster inside the finer one's boundary (6.8 % outside T on the height field's first detail
// level at the time of writing, 0.3 % with them); at a sharp fold the 12 nearest coarse points
// lie on one side (the wide retry lowers the count of r outside T over all levels).
TEST(OpenSurfaces, ROutsideTStaysWithinTwoPercentOnEveryLevel) {
  const PointSet field = test::height_field(200);
  const PointSet ridge = test::sharp_ridge(150, 1.7);
  for (const PointSet* shape : {&field, &ridge}) {
    const AnalysisResult a = analyze(*shape);
    ASSERT_GE(a.hierarchy.level_count(), 3);
    for (int l = 1; l < a.hierarchy.level_count(); ++l) {
      EXPECT_LE(outside_share(a, l), 0.02) << "level " << l;
    }
    const std::vector<PointSet> levels = synthesize(a.hierarchy);
    EXPECT_LE(logged("open surface",
                     point_error(levels.back().positions, shape->positions, unit_of(*shape)).rms),
              kExactGenerated);
  }
  AnalysisOptions plain_centroids;
  plain_centroids.coarsening.clustering.boundary_gap = 0;
  EXPECT_GT(outside_share(analyze(field, plain_centroids), 1), 0.04);
  AnalysisOptions no_wide_retry;
  no_wide_retry.details.wide_neighbourhood_k = 0;
  const AnalysisResult without = analyze(ridge, no_wide_retry);
  const AnalysisResult with = analyze(ridge);
  std::size_t outside_without = 0, outside_with = 0;
  for (int l = 1; l < with.hierarchy.level_count(); ++l) {
    outside_with += with.stats.levels[std::size_t(l)].outcomes.outside_triangle;
  }
  for (int l = 1; l < without.hierarchy.level_count(); ++l) {
    outside_without += without.stats.levels[std::size_t(l)].outcomes.outside_triangle;
  }
  EXPECT_LT(outside_with, outside_without);
}

// Exact by construction: analysis keeps each inner level as synthesis rebuilds it, bit for bit,
// so that the details of the next level are taken over the very surface synthesis will see.
TEST(Exactness, InnerLevelsAreWhatSynthesisRebuildsBitForBit) {
  const PointSet input = test::torus(160, 60);
  const AnalysisResult a = analyze(input);
  ASSERT_GE(a.hierarchy.level_count(), 3);
  const std::vector<PointSet> levels = synthesize(a.hierarchy);
  for (int l = 0; l + 1 < a.hierarchy.level_count(); ++l) {
    EXPECT_EQ(levels[std::size_t(l)].positions, a.levels[std::size_t(l)].positions) << l;
    EXPECT_EQ(levels[std::size_t(l)].normals, a.levels[std::size_t(l)].normals) << l;
  }
}

// The correction decision itself: at the default tolerance the generated shapes need none, so a
// tiny tolerance makes analysis store them, and the finest level then misses the input by no more
// than what they leave (measured on torus(160, 60): 11,944 corrections, max 4.5e-11 of the box;
// the probe of a tolerance 1000x the request: none stored, a miss of 4.9e-9).
TEST(Exactness, ATinyCorrectionToleranceStoresCorrectionsAndHoldsTheError) {
  const PointSet input = test::torus(160, 60);
  AnalysisOptions options;
  options.details.correction_tolerance = 1e-9;
  const AnalysisResult a = analyze(input, options);
  const std::size_t corrected = a.stats.totals().corrected;
  std::printf("torus, correction tolerance 1e-9: %zu corrections\n", corrected);
  EXPECT_GT(corrected, 1000u);
  const std::vector<PointSet> levels = synthesize(a.hierarchy);
  const PointError err =
      point_error(levels.back().positions, input.positions, unit_of(input));
  std::printf("torus, correction tolerance 1e-9: max %.3g, RMS %.3g\n", err.max, err.rms);
  EXPECT_LE(err.max, 1e-9);
}

// A stored correction is the residual in its base triangle's frame: synthesis adds it, scaled by
// the band factor, and it rides on a rigid motion of the coarser level like the rest of the detail.
TEST(Exactness, CorrectionsAreAddedInTheTrianglesFrameAndFollowItsMotion) {
  const PointSet input = test::torus(120, 50);
  AnalysisOptions two;
  two.levels = 2;
  Hierarchy h = analyze(input, two).hierarchy;
  const std::vector<PointSet> plain = synthesize(h);
  DetailLevel& d = h.details[1];
  const Index i = Index(d.size() / 2);
  const auto at = std::lower_bound(d.corrected.begin(), d.corrected.end(), i);
  ASSERT_TRUE(at == d.corrected.end() || *at != i);
  const std::size_t slot = std::size_t(at - d.corrected.begin());
  d.corrected.insert(at, i);
  d.correction.insert(d.correction.begin() + std::ptrdiff_t(slot), {0.5f, -0.25f, 0.125f});
  d.fast_correction.insert(d.fast_correction.begin() + std::ptrdiff_t(slot), {0.5f, -0.25f, 0.125f});
  const auto& t = d.triangles[i];
  const Vec3 a = h.base.positions[t[0]], b = h.base.positions[t[1]], c = h.base.positions[t[2]];
  const Vec3 e1 = (b - a).normalized(), n = (b - a).cross(c - a).normalized();
  const Scalar edge = ((b - a).norm() + (c - a).norm() + (c - b).norm()) / 3;
  const Vec3 offset = edge * (0.5 * e1 - 0.25 * n.cross(e1) + 0.125 * n);
  const std::vector<PointSet> corrected = synthesize(h);
  EXPECT_LE((corrected[1].positions[i] - (plain[1].positions[i] + offset)).norm(), 1e-12);
  for (std::size_t j = 0; j < d.size(); ++j) {
    if (j != i) {
      ASSERT_EQ(corrected[1].positions[j], plain[1].positions[j]) << j;
    }
  }
  SynthesisOptions zero;
  zero.band_factors = {0};
  const std::vector<PointSet> flat = synthesize(h, zero);
  SynthesisOptions zero_plain = zero;
  Hierarchy without = h;
  without.details[1].corrected.clear();
  without.details[1].correction.clear();
  without.details[1].fast_correction.clear();
  EXPECT_EQ(flat[1].positions[i], synthesize(without, zero_plain)[1].positions[i]);
  // A rigid motion of level 0 moves the corrected point rigidly.
  const Affine3x4 motion = rigid_motion();
  PointSet moved = h.base;
  transform_points(moved, motion);
  const std::vector<PointSet> after = synthesize_levels(h, 0, moved);
  const Vec3 expected = motion.leftCols<3>() * corrected[1].positions[i] + motion.col(3);
  EXPECT_LE((after[0].positions[i] - expected).norm(), 1e-7 * unit_of(input));
}

// The depth a client asks for: exactly `levels`, or coarsest_points; both at once, or a count
// the shape cannot have, is refused with the reason.
TEST(Depth, RequestedLevelsAndCoarsestAreHonouredOrRefused) {
  const PointSet input = test::bumpy_sphere(12000);
  AnalysisOptions four;
  four.levels = 4;
  EXPECT_EQ(analyze(input, four).hierarchy.level_count(), 4);
  AnalysisOptions small;
  small.coarsest_points = 500;
  const AnalysisResult s = analyze(input, small);
  EXPECT_LE(s.hierarchy.base.size(), 500u);
  EXPECT_GT(s.hierarchy.details[1].size(), 500u);
  EXPECT_FALSE(s.stats.depth.empty());
  AnalysisOptions both = four;
  both.coarsest_points = 500;
  EXPECT_THROW(analyze(input, both), InvalidInput);
  AnalysisOptions too_deep;
  too_deep.levels = 12;
  try {
    analyze(input, too_deep);
    ADD_FAILURE() << "12 levels of 12,000 points were accepted";
  } catch (const InvalidInput& e) {
    EXPECT_NE(std::string(e.what()).find("fewer than the minimum"), std::string::npos) << e.what();
  }
  // The automatic depth: at most 2,000 points in the coarsest level, 2x to 6x per level.
  const AnalysisResult automatic = analyze(input);
  EXPECT_LE(automatic.hierarchy.base.size(), 2000u);
  for (int l = 1; l < automatic.hierarchy.level_count(); ++l) {
    const Scalar factor = Scalar(automatic.hierarchy.point_count(l)) /
                          Scalar(automatic.hierarchy.point_count(l - 1));
    EXPECT_GE(factor, 2.0) << l;
    EXPECT_LE(factor, 6.0) << l;
  }
}

// The paper's algorithm alone (no refinement budget, no boundary measures, no fallbacks, no
// corrections) still reconstructs a smooth closed shape to the bar, and the switch really switches:
// no detail carries a correction, and no fallback is counted.
TEST(PaperAlone, ReconstructsASmoothShapeWithoutAnythingBeyondThePaper) {
  const PointSet input = test::torus(160, 60);
  const AnalysisResult a = analyze(input, paper_analysis_options());
  ASSERT_GE(a.hierarchy.level_count(), 2);
  const DetailOutcomeCounts t = a.stats.totals();
  EXPECT_EQ(t.corrected, 0u);
  EXPECT_EQ(t.robust_solve + t.alternative_triangle + t.projection_rescued, 0u);
  for (int l = 1; l < a.hierarchy.level_count(); ++l) {
    EXPECT_TRUE(a.hierarchy.details[std::size_t(l)].corrected.empty());
  }
  const std::vector<PointSet> levels = synthesize(a.hierarchy);
  EXPECT_LE(point_error(levels.back().positions, input.positions, unit_of(input)).rms, 1e-6);
}

TEST(Invariance, RigidMotionOfLevelZeroMovesTheFinestLevelAlike) {
  const PointSet input = test::torus(200, 70);
  const AnalysisResult a = analyze(input);
  const Affine3x4 motion = rigid_motion();
  PointSet moved = a.hierarchy.base;
  transform_points(moved, motion);
  const Scalar unit = unit_of(input);
  for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    const std::vector<PointSet> levels = synthesize_levels(a.hierarchy, 0, moved, variant(v));
    const std::vector<Vec3> back = undo(levels.back().positions, motion);
    EXPECT_LE(logged("moved level 0", point_error(back, input.positions, unit).rms),
              kExactGenerated)
        << int(v);
  }
}

// The whole pipeline commutes with a rigid motion: analysing R P + t reconstructs R P + t. The test
// above moves level 0 after analysis; this one moves the input before it, with normals (torus) and
// without (bumpy sphere: estimated). The hierarchy is the same up to rounding, not point for point:
// the clusters' order follows the coordinates, and a few near-ties of the clustering go the other
// way (the bumpy sphere's level 0 had 1025 points against 1027 unmoved, at the time of writing).
TEST(Invariance, AnalysisOfAMovedInputReconstructsTheMovedInput) {
  const Affine3x4 motion = rigid_motion();
  for (const PointSet& input : {test::torus(200, 70), test::bumpy_sphere(15000, 0.05, 6)}) {
    PointSet moved = input;
    transform_points(moved, motion);
    const AnalysisResult a = analyze(input);
    const AnalysisResult b = analyze(moved);
    ASSERT_EQ(b.hierarchy.level_count(), a.hierarchy.level_count());
    for (int l = 0; l < a.hierarchy.level_count(); ++l) {
      const auto na = static_cast<Scalar>(a.hierarchy.point_count(l));
      const auto nb = static_cast<Scalar>(b.hierarchy.point_count(l));
      EXPECT_LE(std::abs(nb - na), 0.01 * na) << "level " << l;
    }
    const Scalar unit = unit_of(input);
    for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
      const std::vector<PointSet> levels = synthesize(b.hierarchy, variant(v));
      const Scalar rms = point_error(levels.back().positions, moved.positions, unit).rms;
      EXPECT_LE(logged("moved input, variant " + std::to_string(int(v)), rms), kExactGenerated)
          << int(v);
    }
  }
}

TEST(Invariance, UniformScalingWithLengthScalingScalesTheFinestLevel) {
  const PointSet input = test::bumpy_sphere(15000, 0.05, 6);
  const Scalar s = 3;
  const Scalar unit = unit_of(input);
  std::vector<Vec3> expected;
  for (const Vec3& p : input.positions) expected.push_back(s * p);
  for (const DetailScaling mode : {DetailScaling::kLength, DetailScaling::kNone}) {
    AnalysisOptions options;
    options.details.scaling = mode;
    const AnalysisResult a = analyze(input, options);
    PointSet scaled = a.hierarchy.base;
    Affine3x4 m = identity_affine();
    m.leftCols<3>() *= s;
    transform_points(scaled, m);
    const std::vector<PointSet> levels = synthesize_levels(a.hierarchy, 0, scaled);
    const Scalar rms = point_error(levels.back().positions, expected, s * unit).rms;
    if (mode == DetailScaling::kLength) {
      EXPECT_LE(logged("scaled level 0, length scaling", rms), kExactGenerated);
    } else {
      // Details that keep their length do not follow the scaling: the check above can fail.
      EXPECT_GT(rms, 100 * kExact);
    }
  }
}

// Analytic signs (issue 15 section 0): the normals of every level, analysed and synthesized, point
// out of a closed shape. A flipped normal leaves the round trip exact (delta flips with it).
TEST(AnalyticSigns, EveryLevelOfASphereAndATorusHasOutwardNormals) {
  const Vec3 center(0.4, -0.3, 0.2);
  const PointSet ball = test::sphere(20000, 1, center);
  const PointSet ring = test::torus(220, 80);
  // Outward unit normals of the analytic shapes at x (the torus: R = 1 around z).
  const auto ball_normal = [&](const Vec3& x) { return Vec3((x - center).normalized()); };
  const auto ring_normal = [](const Vec3& x) {
    const Vec3 around = Vec3(x.x(), x.y(), 0).normalized();
    return Vec3((x - around).normalized());
  };
  const auto check = [](const std::vector<PointSet>& levels, const auto& outward,
                        const std::string& what) {
    for (std::size_t l = 0; l < levels.size(); ++l) {
      ASSERT_TRUE(levels[l].has_normals()) << what << " level " << l;
      Scalar worst = 1;
      for (std::size_t i = 0; i < levels[l].size(); ++i) {
        worst = std::min(worst, levels[l].normals[i].dot(outward(levels[l].positions[i])));
      }
      // Coarse levels are smoothed samples of the same shape: within 25 degrees of the analytic
      // normal everywhere, and never inward.
      EXPECT_GT(worst, std::cos(25.0 * M_PI / 180)) << what << " level " << l;
    }
  };
  for (const bool with_normals : {true, false}) {
    PointSet b = ball, r = ring;
    if (!with_normals) {
      b.normals.clear();
      r.normals.clear();
    }
    const std::string tag = with_normals ? " (given normals)" : " (estimated normals)";
    const AnalysisResult ab = analyze(b);
    const AnalysisResult ar = analyze(r);
    ASSERT_GE(ab.hierarchy.level_count(), 3);
    ASSERT_GE(ar.hierarchy.level_count(), 3);
    check(ab.levels, ball_normal, "analysed sphere" + tag);
    check(synthesize(ab.hierarchy), ball_normal, "synthesized sphere" + tag);
    check(ar.levels, ring_normal, "analysed torus" + tag);
    check(synthesize(ar.hierarchy), ring_normal, "synthesized torus" + tag);
    // The MLS surface of each coarser level, as synthesis evaluates it: outward n(q) at the
    // finer level's points.
    for (int l = 0; l + 1 < ab.hierarchy.level_count(); ++l) {
      const auto ul = static_cast<std::size_t>(l);
      const MlsSurface surface(ab.levels[ul], ab.hierarchy.mls);
      Scalar worst = 1;
      for (const Vec3& p : ab.levels[ul + 1].positions) {
        worst = std::min(worst, surface.normal(p).dot(ball_normal(p)));
      }
      EXPECT_GT(worst, std::cos(25.0 * M_PI / 180)) << "MLS of sphere level " << l << tag;
    }
  }
}

TEST(BandScaling, FactorsOneZeroAndTwoOnTheFinestBand) {
  const PointSet input = test::bumpy_sphere(15000, 0.05, 6);
  const AnalysisResult a = analyze(input);
  const Hierarchy& h = a.hierarchy;
  const int finest = h.finest_level();
  SynthesisOptions ones, zero, two;
  ones.band_factors.assign(static_cast<std::size_t>(finest), 1);
  zero.band_factors = ones.band_factors;
  zero.band_factors.back() = 0;
  two.band_factors = ones.band_factors;
  two.band_factors.back() = 2;
  const std::vector<PointSet> p1 = synthesize(h, ones);
  const std::vector<PointSet> p0 = synthesize(h, zero);
  const std::vector<PointSet> p2 = synthesize(h, two);
  const Scalar unit = unit_of(input);
  EXPECT_LE(logged("band factors 1", point_error(p1.back().positions, input.positions, unit).rms),
            kExactGenerated);
  // Coarser levels do not see the finest band's factor.
  EXPECT_EQ(p0[static_cast<std::size_t>(finest - 1)].positions,
            p1[static_cast<std::size_t>(finest - 1)].positions);
  // Factor 0: the finest points are q, on the MLS surface of the level below.
  const MlsSurface below(p1[static_cast<std::size_t>(finest - 1)], h.mls);
  for (std::size_t i = 0; i < p0.back().size(); i += 3) {
    const LocalFrame f = below.frame(p0.back().positions[i]);
    ASSERT_LT(std::abs(f.implicit), 1e-8 * f.h) << i;
  }
  // Factor 2: p - q doubles, i.e. p2 - p1 = p1 - p0 for every point.
  Scalar worst = 0;
  for (std::size_t i = 0; i < p1.back().size(); ++i) {
    const Vec3 d1 = p1.back().positions[i] - p0.back().positions[i];
    const Vec3 d2 = p2.back().positions[i] - p0.back().positions[i];
    worst = std::max(worst, (d2 - 2 * d1).norm());
  }
  EXPECT_LE(worst, 1e-12 * unit);
}

TEST(Threads, OneAndTwoThreadsGiveBitIdenticalHierarchies) {
  const PointSet input = test::bumpy_sphere(12000, 0.05, 6);
  AnalysisOptions one, two;
  one.threads = 1;
  two.threads = 2;
  const AnalysisResult a1 = analyze(input, one);
  const AnalysisResult a2 = analyze(input, two);
  const Hierarchy& h1 = a1.hierarchy;
  const Hierarchy& h2 = a2.hierarchy;
  ASSERT_EQ(h1.level_count(), h2.level_count());
  EXPECT_EQ(h1.base.positions, h2.base.positions);
  EXPECT_EQ(h1.base.normals, h2.base.normals);
  for (int l = 1; l < h1.level_count(); ++l) {
    const DetailLevel& d1 = h1.details[static_cast<std::size_t>(l)];
    const DetailLevel& d2 = h2.details[static_cast<std::size_t>(l)];
    EXPECT_EQ(d1.triangles, d2.triangles) << l;
    EXPECT_EQ(d1.beta1, d2.beta1) << l;
    EXPECT_EQ(d1.beta2, d2.beta2) << l;
    EXPECT_EQ(d1.delta, d2.delta) << l;
    EXPECT_EQ(d1.delta_tilde, d2.delta_tilde) << l;
  }
  SynthesisOptions s1, s2;
  s1.threads = 1;
  s2.threads = 2;
  EXPECT_EQ(synthesize(h1, s1).back().positions, synthesize(h1, s2).back().positions);
}

TEST(EdgeCases, ManyExactDuplicatesReconstruct) {
  // Every fourth point of a sphere repeated four times: clusters and neighbourhoods full of
  // coincident points. Duplicates get identical details and are rebuilt where they were.
  const PointSet sphere = test::sphere(6000);
  PointSet input;
  for (std::size_t i = 0; i < sphere.size(); ++i) {
    const int copies = i % 4 == 0 ? 4 : 1;
    for (int c = 0; c < copies; ++c) input.positions.push_back(sphere.positions[i]);
  }
  const AnalysisResult a = analyze(input);
  const std::vector<PointSet> levels = synthesize(a.hierarchy);
  ASSERT_TRUE(all_finite(levels.back().positions));
  ASSERT_TRUE(all_finite(levels.back().normals));
  EXPECT_LE(logged("duplicates",
                   point_error(levels.back().positions, input.positions, unit_of(input)).rms),
            kExactGenerated);
}

TEST(EdgeCases, CoplanarSetReconstructs) {
  const PointSet flat = test::height_field(100, 0.0);
  const AnalysisResult a = analyze(flat);
  for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    const std::vector<PointSet> levels = synthesize(a.hierarchy, variant(v));
    EXPECT_LE(logged("coplanar",
                     point_error(levels.back().positions, flat.positions, unit_of(flat)).rms),
              kExactGenerated);
  }
}

TEST(EdgeCases, DegenerateAndInvalidInputsAreRejected) {
  PointSet collinear;
  for (int i = 0; i < 500; ++i) collinear.positions.emplace_back(0.01 * i, 2 * 0.01 * i, -1);
  EXPECT_THROW(analyze(collinear), InvalidInput);

  PointSet coincident;
  coincident.positions.assign(100, Vec3(1, 2, 3));
  EXPECT_THROW(analyze(coincident), InvalidInput);

  const PointSet few = test::sphere(10);
  EXPECT_THROW(analyze(few), InvalidInput);

  PointSet with_nan = test::sphere(1000);
  with_nan.positions[123].y() = std::nan("");
  EXPECT_THROW(analyze(with_nan), InvalidInput);

  PointSet bad_normals = test::sphere(1000);
  bad_normals.normals.pop_back();
  EXPECT_THROW(analyze(bad_normals), InvalidInput);
}

TEST(EdgeCases, SmallInputIsASingleLevel) {
  // Too small to coarsen above min_level_points: the hierarchy is the input itself.
  const PointSet small = test::sphere(200);
  const AnalysisResult a = analyze(small);
  ASSERT_EQ(a.hierarchy.level_count(), 1);
  const std::vector<PointSet> levels = synthesize(a.hierarchy);
  ASSERT_EQ(levels.size(), 1u);
  EXPECT_EQ(levels[0].positions, small.positions);
}

TEST(EdgeCases, SynthesisRejectsBadRanges) {
  const AnalysisResult a = analyze(test::sphere(5000));
  const Hierarchy& h = a.hierarchy;
  EXPECT_THROW(synthesize_levels(h, -1, h.base), InvalidInput);
  EXPECT_THROW(synthesize_levels(h, h.level_count(), h.base), InvalidInput);
  EXPECT_THROW(synthesize_levels(h, 1, h.base), InvalidInput);  // wrong point count
  EXPECT_THROW(synthesize_levels(h, 0, h.base, {}, h.level_count()), InvalidInput);
  PointSet no_normals = h.base;
  no_normals.normals.clear();
  EXPECT_THROW(synthesize_levels(h, 0, no_normals), InvalidInput);
  // Up to a requested level, and early stop from the callback.
  EXPECT_EQ(synthesize(h, {}, 1).size(), 2u);
  int seen = 0;
  const auto out = synthesize_levels(h, 0, h.base, {}, -1, [&](int, const PointSet&) {
    ++seen;
    return false;
  });
  EXPECT_EQ(seen, 1);
  EXPECT_EQ(out.size(), 1u);
}

TEST(Analysis, ProgressIsMonotoneAndCancelThrows) {
  const PointSet input = test::sphere(8000);
  double last = -1;
  bool monotone = true;
  std::size_t calls = 0;
  const AnalysisResult a = analyze(input, {}, [&](const Progress& p) {
    monotone = monotone && p.fraction >= last;
    last = p.fraction;
    ++calls;
    return true;
  });
  EXPECT_TRUE(monotone);
  EXPECT_EQ(last, 1.0);
  EXPECT_GE(calls, static_cast<std::size_t>(2 * a.hierarchy.level_count()));
  std::size_t until_cancel = 0;
  EXPECT_THROW(analyze(input, {}, [&](const Progress&) { return ++until_cancel < 3; }), Cancelled);

  // Statistics: sizes and the structure's bytes.
  EXPECT_EQ(a.stats.input_points, input.size());
  EXPECT_EQ(a.stats.input_bytes, input.size() * 24);
  EXPECT_EQ(a.stats.structure_bytes, a.hierarchy.structure_bytes());
  EXPECT_GT(a.stats.total_seconds, 0);
  EXPECT_FALSE(a.stats.stages.empty());
}

// --- Real scans (skipped when ../shared/data is absent) ------------------------------------

/// Every point reconstructed to 1e-5 of the bounding box: ten times below the paper's RMS
/// errors (9.5e-5 .. 4.9e-4). The few points above 1e-7 sit where the line (r, n(r)) is nearly
/// tangent to the coarse surface, which amplifies the 1e-9 differences between the analysed and
/// the synthesized coarser levels.
constexpr Scalar kExactMax = 1e-5;

struct ScanCase {
  std::string file;
  /// Keep every `every`-th point (a deterministic subset of the big scans, for a fast suite).
  std::size_t every = 1;
  /// Section 4.2.3's bound on r outside T, on every level, or a negative number where it does
  /// not apply.
  Scalar max_outside_fraction = 0.02;
  /// Also analyse on one thread and compare the hierarchies bit for bit (the fallbacks included).
  bool compare_threads = false;
};

PointSet every_nth(const PointSet& full, std::size_t every) {
  if (every <= 1) return full;
  PointSet out;
  for (std::size_t i = 0; i < full.size(); i += every) {
    out.positions.push_back(full.positions[i]);
    if (full.has_normals()) out.normals.push_back(full.normals[i]);
  }
  return out;
}

void reconstruct_scan(const ScanCase& scan) {
  const std::string& name = scan.file;
  MPS_SHARED_DATA_FILE_OR_SKIP(path, name);
  const PointSet input = every_nth(read_point_set(path), scan.every);
  const AnalysisResult a = analyze(input);
  const Scalar unit = unit_of(input);
  // The automatic depth: a coarsest level of at most 2,000 points (1 % above 200,000), every level
  // 2x to 6x smaller than the next finer one, and a geometric mean of at least 2.8.
  EXPECT_LE(a.hierarchy.base.size(), automatic_coarsest_points(input.size())) << name;
  Scalar log_factors = 0;
  for (int l = 1; l < a.hierarchy.level_count(); ++l) {
    const Scalar factor = Scalar(a.hierarchy.point_count(l)) / Scalar(a.hierarchy.point_count(l - 1));
    EXPECT_GE(factor, 2.0) << name << " level " << l;
    EXPECT_LE(factor, 6.0) << name << " level " << l;
    log_factors += std::log(factor);
  }
  ASSERT_GE(a.hierarchy.level_count(), 2) << name;
  EXPECT_GE(std::exp(log_factors / Scalar(a.hierarchy.level_count() - 1)), 2.8) << name;
  for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    SynthesisStats stats;
    const std::vector<PointSet> levels = synthesize(a.hierarchy, variant(v), -1, &stats);
    ASSERT_TRUE(all_finite(levels.back().positions)) << name;
    const PointError err = point_error(levels.back().positions, input.positions, unit);
    std::printf("%s variant %d: RMS %.3g, max %.3g\n", name.c_str(), int(v), err.rms, err.max);
    EXPECT_LE(err.rms, kExact) << name << " variant " << int(v) << " max " << err.max;
    EXPECT_LE(err.max, kExactMax) << name << " variant " << int(v);
    // Where Eq. 15 fails, it failed the same way in analysis, and the detail carries a correction.
    EXPECT_LE(stats.intersection_failures, a.stats.totals().corrected) << name << " variant " << int(v);
  }
  // Section 4.2.3's bound, on every level. It holds on open scans because Lambda represents a
  // boundary cluster at its outer extent (ClusteringOptions::boundary_gap) and the base triangle
  // has a wider retry before the boundary rule (DetailOptions::wide_neighbourhood_k); without them
  // camelhead had 6.9% and bunny-scan-000 7.0% on its coarsest level.
  // On a coarser level of fewer than kSmallLevel points an open scan's boundary holds a larger
  // share of the points, and its chords cut off more of the finer points beyond it: there the
  // bound is doubled (face.ply's first detail level, over 749 points: 3.3 % at the time of
  // writing; its other levels 0.4-0.8 %).
  constexpr std::size_t kSmallLevel = 2000;
  for (int l = 1; l < a.hierarchy.level_count(); ++l) {
    const std::size_t points = a.hierarchy.point_count(l);
    const DetailOutcomeCounts& c = a.stats.levels[static_cast<std::size_t>(l)].outcomes;
    const Scalar allowed = a.hierarchy.point_count(l - 1) < kSmallLevel
                               ? 2 * scan.max_outside_fraction
                               : scan.max_outside_fraction;
    if (scan.max_outside_fraction >= 0) {
      EXPECT_LE(Scalar(c.outside_triangle), allowed * Scalar(points)) << name << " level " << l;
    }
  }
  const int finest = a.hierarchy.finest_level();
  const DetailOutcomeCounts& own = a.stats.levels[static_cast<std::size_t>(finest)].outcomes;
  // Wherever the scan's boundary is: r is outside T almost only where the boundary rule chose T
  // (q beyond the coarse hull). Elsewhere "the point is never far outside" and rarely outside.
  // (fandisk at the new depth, over a coarser level that refinement's budget keeps at a third:
  // 125 outside against 61 boundary cases, 1 % of its points.)
  EXPECT_LE(Scalar(own.outside_triangle), Scalar(own.boundary_case) + 0.015 * Scalar(input.size()))
      << name;
  // Every tuple is exact, and the beyond-the-paper fallbacks (Newton, triangles whose plane passes
  // near q, rescued projections) and the corrections stay the exception: the paper's iterations
  // do the work. A point whose iterations gave up carries a correction.
  const DetailOutcomeCounts totals = a.stats.totals();
  std::size_t details = 0;
  for (int l = 1; l < a.hierarchy.level_count(); ++l) details += a.hierarchy.point_count(l);
  EXPECT_LE(totals.gave_up, totals.corrected) << name;
  EXPECT_EQ(totals.converged + totals.gave_up, details) << name;
  // (happy-1m in full: 10,525 of 1.64 million details corrected, 0.64 %.)
  EXPECT_LE(Scalar(totals.corrected), 0.013 * Scalar(details)) << name;
  EXPECT_LE(Scalar(totals.projection_failed), 0.001 * Scalar(details)) << name;
  EXPECT_LE(Scalar(totals.robust_solve + totals.alternative_triangle + totals.projection_rescued),
            0.02 * Scalar(details))
      << name;
  if (scan.compare_threads) {
    AnalysisOptions one;
    one.threads = 1;
    const Hierarchy h1 = analyze(input, one).hierarchy;
    const Hierarchy& h = a.hierarchy;
    ASSERT_EQ(h1.level_count(), h.level_count()) << name;
    EXPECT_EQ(h1.base.positions, h.base.positions) << name;
    for (int l = 1; l < h.level_count(); ++l) {
      const DetailLevel& d1 = h1.details[static_cast<std::size_t>(l)];
      const DetailLevel& d = h.details[static_cast<std::size_t>(l)];
      EXPECT_EQ(d1.triangles, d.triangles) << name << " level " << l;
      EXPECT_EQ(d1.beta1, d.beta1) << name << " level " << l;
      EXPECT_EQ(d1.beta2, d.beta2) << name << " level " << l;
      EXPECT_EQ(d1.delta, d.delta) << name << " level " << l;
      EXPECT_EQ(d1.delta_tilde, d.delta_tilde) << name << " level " << l;
      EXPECT_EQ(d1.corrected, d.corrected) << name << " level " << l;
      EXPECT_EQ(d1.correction, d.correction) << name << " level " << l;
      EXPECT_EQ(d1.fast_correction, d.fast_correction) << name << " level " << l;
    }
  }
}

TEST(Scans, Bunny) { reconstruct_scan({"bunny.ply"}); }
TEST(Scans, OpenBunnyScan) { reconstruct_scan({"bunny-scan-000.ply"}); }
// Thin fingers and ears; the scan's own normals (Eq. 2 on the finest level).
TEST(Scans, Armadillo) { reconstruct_scan({"armadillo-38k.ply"}); }
TEST(Scans, OpenFaceScan) { reconstruct_scan({"face.ply"}); }
// Open, with a boundary loop that is long for its 11k points, thin ears and rows sampled far
// denser along than across. Small, and it needs the fallbacks more than most: the thread-count
// check runs on it.
TEST(Scans, OpenCamelHead) { reconstruct_scan({"camelhead.ply", 1, 0.02, true}); }
// Sharp creases: the coarse normals turn by 90 degrees within a kernel width, and the (1 + eps)
// filter empties the far side of a crease, which looks like a boundary. The wide retry looks past
// many of them, not all: 3.2% of its points have r outside T (5.5% before the retry). Closed, so
// the 2% for open scans does not apply; the boundary-case bound below does.
TEST(Scans, FandiskCreases) { reconstruct_scan({"fandisk.ply", 1, -1}); }
// 15 registered range scans: noisy, multi-layered, thin parts, many holes. Every 8th point
// (137,376, about the paper's Igea), held to every bound of reconstruct_scan() but that one.
// At the automatic depth its coarser levels, built where fifteen layers overlap, have r outside T
// for up to 2.1 % of their points (level 2 at the time of writing): the bound is 3 % here.
TEST(Scans, HappyBuddhaEvery8th) { reconstruct_scan({"happy-1m.ply", 8, 0.03}); }

// The full 1.1M points (about 20 s here): the RMS bar of 1e-6. At full density a handful
// of points have no q with p - q parallel to n(q) near them at all (three at some
// point, each reconstructed to within 1e-3 of the bounding box; one, at 1.72e-5, at e6f365f), so
// the per-point bounds of reconstruct_scan() are replaced by a count of such points.
TEST(Scans, HappyBuddhaFullMeetsTheRmsBar) {
  MPS_SHARED_DATA_FILE_OR_SKIP(path, "happy-1m.ply");
  const PointSet input = read_point_set(path);
  const AnalysisResult a = analyze(input);
  const Scalar unit = unit_of(input);
  for (const SynthesisVariant v : {SynthesisVariant::kExact, SynthesisVariant::kFast}) {
    const std::vector<PointSet> levels = synthesize(a.hierarchy, variant(v));
    ASSERT_TRUE(all_finite(levels.back().positions));
    const PointError err = point_error(levels.back().positions, input.positions, unit);
    EXPECT_LE(err.rms, kExact) << "variant " << int(v) << " max " << err.max;
    std::size_t above = 0;
    for (std::size_t i = 0; i < input.size(); ++i) {
      above += (levels.back().positions[i] - input.positions[i]).norm() > kExactMax * unit;
    }
    std::printf("happy-1m variant %d: RMS %.3g, max %.3g, %zu points above %.0e\n", int(v),
                err.rms, err.max, above, kExactMax);
    // Exact by construction: no point above the bar (the worst, 7.7e-9 exact and 9.7e-9 fast).
    EXPECT_EQ(above, 0u) << "variant " << int(v);
  }
  // The automatic depth: at most 1 % of the input in the coarsest level, 3x per level.
  EXPECT_LE(a.hierarchy.base.size(), input.size() / 100);
  EXPECT_LE(a.stats.totals().gave_up, a.stats.totals().corrected);
}

}  // namespace
}  // namespace mps
