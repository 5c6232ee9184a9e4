// Detail extraction (Section 4.2) on analytic shapes: the tuple must decompose each point
// exactly (p = q + delta n(q), q = r + delta_tilde n(r)), and the base triangles must behave as
// Section 4.2.2 says (enclosing, boundary case only near a boundary).
#include <gtest/gtest.h>

#include <Eigen/Geometry>

#include <algorithm>
#include <cmath>

#include "mps/details.h"
#include "mps/error.h"
#include "mps/mls.h"
#include "shapes.h"

namespace mps {
namespace {

Vec3 base_point(const DetailLevel& d, std::size_t i, const std::vector<Vec3>& coarse) {
  const auto& t = d.triangles[i];
  const Scalar b1 = d.beta1[i], b2 = d.beta2[i];
  return (1 - b1 - b2) * coarse[t[0]] + b1 * coarse[t[1]] + b2 * coarse[t[2]];
}

Scalar triangle_area(const DetailLevel& d, std::size_t i, const std::vector<Vec3>& coarse) {
  const auto& t = d.triangles[i];
  return 0.5 * (coarse[t[1]] - coarse[t[0]]).cross(coarse[t[2]] - coarse[t[0]]).norm();
}

struct SphereCase {
  PointSet coarse = test::sphere(2000);
  std::vector<Vec3> fine = test::bumpy_sphere(10000, 0.02, 5).positions;
  Scalar spacing = std::sqrt(4 * M_PI / 2000);  // mean coarse spacing on the unit sphere
};

TEST(Details, SphereTuplesDecomposeEachPointExactly) {
  const SphereCase c;
  const MlsSurface surface(c.coarse);
  const DetailExtraction e = extract_details(c.fine, surface);
  const std::size_t n = c.fine.size();
  ASSERT_EQ(e.details.size(), n);
  ASSERT_TRUE(e.details.has_delta_tilde());
  Scalar worst_split = 0, worst_surface = 0, worst_base = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const Vec3& q = e.projected[i];
    const Vec3& nq = e.projected_normals[i];
    // Section 4.2.1: p = q + delta n(q) (the almost-orthogonal Psi makes p - q parallel to n(q)).
    worst_split = std::max(worst_split, (c.fine[i] - (q + Scalar(e.details.delta[i]) * nq)).norm());
    const LocalFrame f = surface.frame(q);
    worst_surface = std::max(worst_surface, std::abs(f.implicit) / f.h);
    // Eq. 8 with the stored, float-rounded tuple: q = r + delta_tilde n(r).
    const Vec3 r = base_point(e.details, i, c.coarse.positions);
    const Vec3 q_again = r + Scalar(e.details.delta_tilde[i]) * surface.normal(r);
    worst_base = std::max(worst_base, (q_again - q).norm());
  }
  // delta is float: 2^-24 of |delta| <= 0.02.
  // Within DetailOptions::correction_tolerance (1e-6) of the base triangle's mean edge, which is
  // at most about two spacings here.
  EXPECT_LT(worst_split, 2e-6 * c.spacing);
  EXPECT_LT(worst_surface, 1e-8);
  // Float betas move r by ~1e-7 of an edge.
  EXPECT_LT(worst_base, 1e-6 * c.spacing);

  // A closed smooth surface: every projection converges, no boundary, q inside T almost always.
  EXPECT_EQ(e.counts.converged, n);
  EXPECT_EQ(e.counts.gave_up, 0u);
  EXPECT_EQ(e.counts.boundary_case, 0u);
  EXPECT_EQ(e.counts.projection_failed, 0u);
  EXPECT_LE(e.counts.outside_triangle, n / 100);
}

// Analytic signs (issue 15 section 0): delta is signed along outward normals, so points outside
// a sphere have delta > 0 and points inside delta < 0, with |delta| their distance to the
// surface. A round trip cannot see a flipped normal (delta and n(q) flip together); this can.
TEST(Details, DeltaIsPositiveOutsideTheSphereAndNegativeInside) {
  const PointSet coarse = test::sphere(2000);  // analytic outward normals: Eq. 2
  const MlsSurface surface(coarse);
  ASSERT_TRUE(surface.uses_weighted_average());
  const Scalar offset = 0.03;  // about 0.4 of the coarse spacing
  for (const Scalar side : {Scalar(1), Scalar(-1)}) {
    const std::vector<Vec3> fine = test::sphere(5000, 1 + side * offset, Vec3::Zero()).positions;
    const DetailExtraction e = extract_details(fine, surface);
    ASSERT_EQ(e.counts.converged, fine.size());
    Scalar worst_normal = 1, worst_radius = 0, worst_delta = 0;
    for (std::size_t i = 0; i < fine.size(); ++i) {
      const Vec3& q = e.projected[i];
      const Scalar delta = e.details.delta[i];
      ASSERT_GT(side * delta, 0) << "side " << side << " point " << i;
      worst_normal = std::min(worst_normal, e.projected_normals[i].dot(q.normalized()));
      worst_radius = std::max(worst_radius, std::abs(q.norm() - 1));
      // p - q is along n(q), nearly radial: delta = |p| - |q| to second order in n(q)'s tilt.
      worst_delta = std::max(worst_delta, std::abs(delta - (fine[i].norm() - q.norm())));
    }
    // Outward unit normals at q, and q on the unit sphere to within the kernel's bias.
    EXPECT_GT(worst_normal, std::cos(1.0 * M_PI / 180)) << side;
    EXPECT_LT(worst_radius, 0.1 * offset) << side;
    EXPECT_LT(worst_delta, 1e-3 * offset) << side;  // 1 degree: 1.5e-4
  }
}

TEST(Details, TrianglesAreSmallAndFollowTheSurface) {
  const SphereCase c;
  const MlsSurface surface(c.coarse);
  const DetailExtraction e = extract_details(c.fine, surface);
  for (std::size_t i = 0; i < c.fine.size(); ++i) {
    const auto& t = e.details.triangles[i];
    ASSERT_NE(t[0], t[1]);
    ASSERT_NE(t[1], t[2]);
    ASSERT_NE(t[0], t[2]);
    const std::vector<Vec3>& P = c.coarse.positions;
    for (const Index v : t) EXPECT_LT((P[v] - e.projected[i]).norm(), 3 * c.spacing) << i;
    const Vec3 nt = (P[t[1]] - P[t[0]]).cross(P[t[2]] - P[t[0]]).normalized();
    // Section 4.2.2: n_T close to n(q) (the sphere's normal); within 30 degrees.
    EXPECT_GT(std::abs(nt.dot(e.projected_normals[i])), std::cos(M_PI / 6)) << i;
    EXPECT_GT(triangle_area(e.details, i, P), 0.05 * c.spacing * c.spacing) << i;
  }
}

TEST(Details, OpenHeightFieldUsesTheBoundaryCaseOnlyNearTheBorder) {
  const PointSet coarse = test::height_field(30);
  const std::vector<Vec3> fine = test::height_field(90, 0.1, 3, 7).positions;
  const MlsSurface surface(coarse);
  const DetailExtraction e = extract_details(fine, surface);
  const Scalar spacing = 2.0 / 29;
  std::size_t interior_boundary_cases = 0;
  std::size_t outside_off_border = 0;
  for (std::size_t i = 0; i < fine.size(); ++i) {
    const Vec3& p = fine[i];
    const Scalar border_distance = 1 - std::max(std::abs(p.x()), std::abs(p.y()));
    if ((e.outcome[i] & kOutcomeBoundaryCase) && border_distance > 3 * spacing) {
      ++interior_boundary_cases;
    }
    // Points exactly on the border lines have q on a coarse boundary edge: which side r ends on
    // is rounding. The others follow the paper's bound.
    if ((e.outcome[i] & kOutcomeOutsideTriangle) && border_distance > 0) ++outside_off_border;
    // "When it happens, the point is never far outside" (Section 4.2.3).
    const Scalar b1 = e.details.beta1[i], b2 = e.details.beta2[i];
    EXPECT_GT(std::min({1 - b1 - b2, b1, b2}), -1) << i;
  }
  EXPECT_EQ(interior_boundary_cases, 0u);
  EXPECT_GT(e.counts.boundary_case, 0u);  // the border has them
  EXPECT_EQ(e.counts.gave_up, 0u);
  // The paper: r outside T for no more than 2% of the points.
  EXPECT_LE(outside_off_border, fine.size() / 50);
}

TEST(Details, ScaledDeltaDividesByAreaOrItsRoot) {
  const SphereCase c;
  const MlsSurface surface(c.coarse);
  const DetailExtraction plain = extract_details(c.fine, surface);
  DetailOptions area_options;
  area_options.scaling = DetailScaling::kArea;
  const DetailExtraction area = extract_details(c.fine, surface, area_options);
  DetailOptions length_options;
  length_options.scaling = DetailScaling::kLength;
  const DetailExtraction length = extract_details(c.fine, surface, length_options);
  for (std::size_t i = 0; i < c.fine.size(); i += 7) {
    const Scalar a = triangle_area(plain.details, i, c.coarse.positions);
    const Scalar delta = plain.details.delta[i];
    EXPECT_NEAR(area.details.delta[i] * a, delta, 1e-6 * std::abs(delta) + 1e-12) << i;
    EXPECT_NEAR(length.details.delta[i] * std::sqrt(a), delta, 1e-6 * std::abs(delta) + 1e-12);
    EXPECT_EQ(area.details.triangles[i], plain.details.triangles[i]);
  }
}

TEST(Details, BytesCountTheStoredScalars) {
  const SphereCase c;
  const MlsSurface surface(c.coarse);
  DetailOptions options;
  options.store_delta_tilde = false;
  const DetailExtraction e = extract_details(c.fine, surface, options);
  EXPECT_FALSE(e.details.has_delta_tilde());
  EXPECT_EQ(e.details.bytes(), c.fine.size() * (3 * sizeof(Index) + 3 * sizeof(DetailScalar)));
}

TEST(Details, PointsOnCoarsePointsAndOffTheSurfaceAreHandled) {
  // Fine points exactly at coarse points (q next to a vertex: the closeness filter) and far off
  // the surface (large delta): finite tuples, converged.
  const PointSet coarse = test::sphere(800);
  std::vector<Vec3> fine;
  for (std::size_t i = 0; i < coarse.size(); i += 3) fine.push_back(coarse.positions[i]);
  for (std::size_t i = 1; i < coarse.size(); i += 3) fine.push_back(1.3 * coarse.positions[i]);
  const MlsSurface surface(coarse);
  const DetailExtraction e = extract_details(fine, surface);
  for (std::size_t i = 0; i < fine.size(); ++i) {
    ASSERT_TRUE(std::isfinite(e.details.beta1[i]) && std::isfinite(e.details.beta2[i]) &&
                std::isfinite(e.details.delta[i]) && std::isfinite(e.details.delta_tilde[i]))
        << i;
  }
  EXPECT_EQ(e.counts.gave_up, 0u);
  EXPECT_EQ(e.counts.boundary_case, 0u);
}

/// A coarse level without normals whose points are off the sphere by a quarter of their spacing:
/// covariance normals that turn by tens of degrees between neighbours, as on a noisy scan. Eq. 11
/// fails for some points there, and the fallbacks of details.cpp have to keep the tuples exact.
struct NoisyCase {
  PointSet coarse = [] {
    PointSet p = test::sphere(2000, 1, Vec3::Zero(), 0.02, 11);
    p.normals.clear();
    return p;
  }();
  std::vector<Vec3> fine = test::sphere(10000, 1, Vec3::Zero(), 0.02, 12).positions;
  Scalar spacing = std::sqrt(4 * M_PI / 2000);
};

TEST(Details, NoisyCoarseSurfaceKeepsEveryTupleExact) {
  const NoisyCase c;
  const MlsSurface surface(c.coarse);
  const DetailExtraction e = extract_details(c.fine, surface);
  const std::size_t n = c.fine.size();
  EXPECT_EQ(e.counts.gave_up, 0u);
  EXPECT_EQ(e.counts.projection_failed, 0u);
  EXPECT_EQ(e.counts.converged, n);
  // The fallbacks ran (this case is here to exercise them), and stay the exception.
  const std::size_t fallbacks =
      e.counts.robust_solve + e.counts.alternative_triangle + e.counts.projection_rescued;
  EXPECT_GT(fallbacks, 0u);
  EXPECT_LE(fallbacks, n / 50);
  Scalar worst_split = 0, worst_surface = 0, worst_base = 0;
  std::size_t flagged = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const Vec3& q = e.projected[i];
    const Vec3& nq = e.projected_normals[i];
    // What synthesis rebuilds (the tuple, and its correction where it has one).
    const Scalar split = (c.fine[i] - e.synthesized[i]).norm();
    (void)nq;
    const LocalFrame f = surface.frame(q);
    const Vec3 r = base_point(e.details, i, c.coarse.positions);
    const Scalar base = (r + Scalar(e.details.delta_tilde[i]) * surface.normal(r) - q).norm();
    worst_split = std::max(worst_split, split);
    worst_surface = std::max(worst_surface, std::abs(f.implicit) / f.h);
    worst_base = std::max(worst_base, base);
    flagged += (e.outcome[i] & (kOutcomeRobustSolve | kOutcomeAlternativeTriangle |
                                kOutcomeProjectionRescued)) != 0;
  }
  // A point can carry several of the flags.
  EXPECT_GT(flagged, 0u);
  EXPECT_LE(flagged, fallbacks);
  // Within DetailOptions::correction_tolerance (1e-6) of the base triangle's mean edge, which is
  // at most about two spacings here.
  EXPECT_LT(worst_split, 2e-6 * c.spacing);
  EXPECT_LT(worst_surface, 1e-8);
  // Float betas move r by ~1e-7 of an edge; here n turns fast, so allow ten times more.
  EXPECT_LT(worst_base, 1e-5 * c.spacing);
}

// DetailOptions::accelerate (Anderson steps of Eq. 11) changes how r is reached, not which r:
// with and without it every point converges, on the same triangle but where the iteration turns
// back to another one, and r agrees to the tolerance of Eq. 14 (stored as float32 betas).
TEST(Details, AcceleratedEq11ReachesTheSameR) {
  for (const bool noisy : {false, true}) {
    const SphereCase sphere;
    const NoisyCase rough;
    const PointSet& coarse = noisy ? rough.coarse : sphere.coarse;
    const std::vector<Vec3>& fine = noisy ? rough.fine : sphere.fine;
    const Scalar spacing = noisy ? rough.spacing : sphere.spacing;
    const MlsSurface surface(coarse);
    DetailOptions plain_options;
    plain_options.accelerate = false;
    const DetailExtraction plain = extract_details(fine, surface, plain_options);
    const DetailExtraction fast = extract_details(fine, surface);
    ASSERT_EQ(fast.counts.converged, plain.counts.converged) << "noisy " << noisy;
    std::size_t same_triangle = 0;
    Scalar worst = 0;
    for (std::size_t i = 0; i < fine.size(); ++i) {
      if (fast.details.triangles[i] != plain.details.triangles[i]) continue;
      ++same_triangle;
      worst = std::max(worst, (base_point(fast.details, i, coarse.positions) -
                               base_point(plain.details, i, coarse.positions))
                                  .norm());
      EXPECT_EQ(fast.details.delta[i], plain.details.delta[i]);  // delta comes from Psi alone
    }
    EXPECT_GE(same_triangle, fine.size() * 99 / 100) << "noisy " << noisy;
    EXPECT_LT(worst, 1e-6 * spacing) << "noisy " << noisy;
  }
}

TEST(Details, AlternativeTrianglesPassNearQ) {
  const NoisyCase c;
  const MlsSurface surface(c.coarse);
  const DetailExtraction e = extract_details(c.fine, surface);
  std::size_t checked = 0;
  for (std::size_t i = 0; i < c.fine.size(); ++i) {
    if (!(e.outcome[i] & kOutcomeAlternativeTriangle)) continue;
    ++checked;
    const auto& t = e.details.triangles[i];
    const std::vector<Vec3>& P = c.coarse.positions;
    ASSERT_NE(t[0], t[1]);
    ASSERT_NE(t[1], t[2]);
    ASSERT_NE(t[0], t[2]);
    const Vec3& q = e.projected[i];
    const Vec3 nt = (P[t[1]] - P[t[0]]).cross(P[t[2]] - P[t[0]]).normalized();
    // Within 60 degrees of n(q), near q, and r near q too.
    EXPECT_GE(std::abs(nt.dot(e.projected_normals[i])), 0.5) << i;
    for (const Index v : t) EXPECT_LT((P[v] - q).norm(), 3 * c.spacing) << i;
    EXPECT_LT((base_point(e.details, i, P) - q).norm(), c.spacing) << i;
  }
  EXPECT_EQ(checked, e.counts.alternative_triangle);
}

TEST(Details, EmptyCoarseLevelIsInvalid) {
  const PointSet empty;
  const MlsSurface surface(empty);
  EXPECT_THROW(extract_details({Vec3::Zero()}, surface), InvalidInput);
}

}  // namespace
}  // namespace mps
