// MLS surface (Section 3) against analytic answers on spheres and planes.
#include <gtest/gtest.h>

#include <Eigen/Geometry>

#include <cmath>
#include <random>

#include "mps/error.h"
#include "knn_internal.h"
#include "mps/mls.h"
#include "mps/normals.h"
#include "shapes.h"

namespace mps {
namespace {

Scalar rms_radial_error(const std::vector<Vec3>& points, Scalar radius) {
  Scalar sum = 0;
  for (const Vec3& p : points) sum += std::pow(p.norm() - radius, 2);
  return std::sqrt(sum / Scalar(points.size()));
}

TEST(MlsSurface, NoisySphereProjectsOntoSphere) {
  const Scalar noise = 0.01;
  PointSet noisy = test::sphere(20000, 1, Vec3::Zero(), noise, 11);
  const PointSet clean = test::sphere(20000);
  noisy.normals = clean.normals;  // analytic normals: Eq. 2
  // h = R/3 weighs mostly the nearest few samples; a larger k is the smoothing kernel of Phi.
  const MlsSurface surface(noisy, MlsOptions{.k = 48});
  ASSERT_TRUE(surface.uses_weighted_average());
  std::vector<Vec3> projected;
  Scalar worst_normal = 1;
  for (std::size_t i = 0; i < noisy.size(); i += 10) {
    const ProjectionResult r = surface.project(noisy.positions[i]);
    ASSERT_TRUE(r.converged) << i;
    projected.push_back(r.point);
    worst_normal = std::min(worst_normal, r.normal.dot(r.point.normalized()));
  }
  const Scalar input_error = rms_radial_error(noisy.positions, 1);
  const Scalar output_error = rms_radial_error(projected, 1);
  EXPECT_NEAR(input_error, noise, 0.1 * noise);
  // The kernel averages ~k noisy samples: the projection must remove most of the noise.
  EXPECT_LT(output_error, 0.5 * input_error);
  EXPECT_GT(worst_normal, std::cos(2.0 * M_PI / 180));
}

TEST(MlsSurface, CovarianceNormalsMatchSphere) {
  const PointSet s = test::sphere(10000, 2, Vec3(1, -2, 3), 0.0005, 12);
  PointSet positions_only;
  positions_only.positions = s.positions;
  const MlsSurface surface(positions_only);
  ASSERT_FALSE(surface.uses_weighted_average());
  for (std::size_t i = 0; i < s.size(); i += 37) {
    const Vec3 radial = (s.positions[i] - Vec3(1, -2, 3)).normalized();
    const LocalFrame f = surface.frame(s.positions[i], false, radial);
    EXPECT_GT(f.normal.dot(radial), std::cos(3.0 * M_PI / 180)) << i;
    EXPECT_LE(f.lambda0, f.lambda1);
  }
}

TEST(MlsSurface, AlmostOrthogonalProjectionIsAlongTheNormal) {
  PointSet s = test::torus(120, 60);
  const MlsSurface surface(s);
  std::mt19937_64 rng(13);
  std::normal_distribution<Scalar> g(0, 0.02);
  for (std::size_t i = 0; i < s.size(); i += 53) {
    const Vec3 p = s.positions[i] + Vec3(g(rng), g(rng), g(rng));
    const ProjectionResult r = surface.project(p, ProjectionKind::kAlmostOrthogonal);
    ASSERT_TRUE(r.converged);
    // q on the surface ...
    const LocalFrame f = surface.frame(r.point);
    EXPECT_LT(std::abs(f.implicit), 1e-9 * f.h);
    // ... its reported normal is n(q) exactly (cached and fresh evaluations agree) ...
    EXPECT_EQ(f.normal, r.normal);
    // ... and p - q is parallel to n(q): p = q + delta n(q).
    const Vec3 d = p - r.point;
    EXPECT_LT((d - d.dot(r.normal) * r.normal).norm(), 1e-9 * f.h);
  }
}

TEST(MlsSurface, LineIntersectionInvertsProjection) {
  const PointSet s = test::sphere(8000);
  const MlsSurface surface(s);
  for (std::size_t i = 0; i < s.size(); i += 101) {
    const ProjectionResult q = surface.project(1.03 * s.positions[i]);
    ASSERT_TRUE(q.converged);
    // Start from a point off the surface on the line through q along n(q).
    const Vec3 origin = q.point + 0.02 * q.normal;
    const IntersectionResult hit = surface.intersect_line(origin, q.normal);
    ASSERT_TRUE(hit.converged);
    EXPECT_LT((hit.point - q.point).norm(), 1e-9);
    EXPECT_NEAR(hit.t, -0.02, 1e-9);
  }
}

TEST(MlsSurface, SurfaceIsContinuousWhereNeighbourhoodsChange) {
  // Walk in tiny steps across an irregular planar sample (spacing ~0.2). Where the
  // k-neighbourhood changes, the paper's plain Gaussian jumps by ~exp(-9) of a spacing (~1e-5
  // here); the tail-subtracted Gaussian moves the centroid smoothly, by O(step).
  PointSet plane = test::height_field(11, 0.0, 1.0, 14);
  const MlsSurface surface(plane);
  const int steps = 400000;
  const Vec3 from(-0.3, 0.1, 0.05), to(0.3, 0.25, 0.05);
  const Scalar step = (to - from).norm() / steps;
  Vec3 last = surface.frame(from).centroid;
  Scalar max_move = 0;
  for (int i = 1; i <= steps; ++i) {
    const Vec3 c = surface.frame(from + (to - from) * (Scalar(i) / steps)).centroid;
    max_move = std::max(max_move, (c - last).norm());
    last = c;
  }
  EXPECT_LT(max_move, 4 * step);
}

TEST(MlsSurface, DuplicatesAndTinySets) {
  PointSet dup;
  for (int i = 0; i < 20; ++i) dup.positions.push_back(Vec3(1, 2, 3));
  const MlsSurface surface(dup);
  const LocalFrame f = surface.frame(Vec3(1, 2, 3));
  EXPECT_TRUE(f.centroid.allFinite());
  EXPECT_TRUE(f.normal.allFinite());
  EXPECT_NEAR(f.normal.norm(), 1, 1e-12);
  const ProjectionResult r = surface.project(Vec3(1, 2, 4));
  EXPECT_TRUE(r.point.allFinite());
  PointSet empty;
  const MlsSurface none(empty);
  EXPECT_TRUE(none.project(Vec3(0, 0, 0)).point.allFinite());
}

TEST(MlsSurface, MeanKnnRadiusOfRegularGrid) {
  std::vector<Vec3> grid;
  for (int i = 0; i < 30; ++i)
    for (int j = 0; j < 30; ++j) grid.emplace_back(i, j, 0);
  const KnnIndex index(grid);
  // The 5 nearest of an interior grid point (itself and its 4 axis neighbours) span radius 1.
  const Scalar r = mean_knn_radius(index, 5);
  EXPECT_GT(r, 0.99);
  EXPECT_LT(r, 1.1);
}

TEST(MlsSurface, SharedIndexGivesTheSameSurface) {
  const PointSet s = test::torus(60, 30);
  const MlsSurface own(s);
  const auto index = std::make_shared<const KnnIndex>(s.positions);
  const MlsSurface shared(s, index);
  std::mt19937_64 rng(5);
  std::normal_distribution<Scalar> g(0, 0.05);
  for (std::size_t i = 0; i < s.size(); i += 17) {
    const Vec3 p = s.positions[i] + Vec3(g(rng), g(rng), g(rng));
    const ProjectionResult a = own.project(p);
    const ProjectionResult b = shared.project(p);
    EXPECT_EQ(a.point, b.point);
    EXPECT_EQ(a.normal, b.normal);
  }
  const PointSet other = s;
  EXPECT_THROW(MlsSurface(other, index), InvalidInput);
  EXPECT_THROW(MlsSurface(s, nullptr), InvalidInput);
}

// Anderson acceleration of Psi reaches the same fixed point as the plain iteration, in fewer
// iterations.
TEST(MlsSurface, AcceleratedProjectionHasTheSameFixedPoint) {
  const PointSet shape = test::bumpy_sphere(5000, 0.08, 7);
  MlsOptions plain_options;
  plain_options.accelerate_projection = false;
  const MlsSurface accelerated(shape), plain(shape, plain_options);
  std::mt19937 rng(3);
  std::normal_distribution<Scalar> offset(0, 0.03);
  int accelerated_iterations = 0, plain_iterations = 0;
  for (std::size_t i = 0; i < shape.size(); i += 23) {
    const Vec3 p = shape.positions[i] + Vec3(offset(rng), offset(rng), offset(rng));
    const ProjectionResult a = accelerated.project(p);
    const ProjectionResult b = plain.project(p);
    if (!b.converged) continue;  // a point too far off the bumps for Psi; rescued elsewhere
    ASSERT_TRUE(a.converged) << i;
    EXPECT_LT((a.point - b.point).norm(), 1e-9) << i;
    // p - q parallel to n(q): the property exact reconstruction needs.
    EXPECT_LT((p - a.point).cross(a.normal).norm(), 1e-9) << i;
    accelerated_iterations += a.iterations;
    plain_iterations += b.iterations;
  }
  EXPECT_LT(accelerated_iterations, plain_iterations);
}

// N(x) from the neighbour cache (right after a projection, or cold) is the kd-tree's k-nearest
// set, in the same order: the base-triangle selection takes it instead of a query.
TEST(MlsSurface, NeighbourhoodMatchesTheKdTree) {
  const PointSet shape = test::bumpy_sphere(5000);
  const MlsSurface surface(shape);
  std::mt19937 rng(7);
  std::normal_distribution<Scalar> offset(0, 0.02);
  std::vector<Index> from_cache, from_tree;
  std::vector<Scalar> d2_cache, d2_tree;
  for (std::size_t i = 0; i < shape.size(); i += 37) {
    const Vec3 p = shape.positions[i] + Vec3(offset(rng), offset(rng), offset(rng));
    const ProjectionResult q = surface.project(p);
    for (const Vec3& x : {q.point, p, Vec3(p + Vec3::Constant(0.3))}) {
      surface.neighbourhood(x, from_cache, d2_cache);
      surface.index().knn(x, surface.options().k, from_tree, d2_tree);
      ASSERT_EQ(from_cache, from_tree) << i;
      ASSERT_EQ(d2_cache.size(), d2_tree.size());
      for (std::size_t j = 0; j < d2_tree.size(); ++j) {
        EXPECT_NEAR(d2_cache[j], d2_tree[j], 1e-15 * (1 + d2_tree[j])) << i;
      }
    }
  }
}

TEST(MlsSurface, MeanKnnRadiusIsRememberedExactly) {
  const PointSet s = test::sphere(3000, 1, Vec3::Zero(), 0.01, 4);
  const KnnIndex fresh(s.positions);
  const Scalar expected = mean_knn_radius(fresh, 12);
  // covariance_normals runs the same queries and records the mean in its index.
  const KnnIndex index(s.positions);
  covariance_normals(s.positions, index, s.normals, 12);
  // (The process-wide count: nothing else queries during this test.)
  const std::size_t before = detail::total_knn_query_count();
  EXPECT_EQ(mean_knn_radius(index, 12), expected);
  EXPECT_EQ(detail::total_knn_query_count(), before);
  // Another k is computed, not recalled.
  const Scalar at_8 = mean_knn_radius(index, 8);
  EXPECT_EQ(detail::total_knn_query_count(), before + s.size());
  EXPECT_EQ(at_8, mean_knn_radius(fresh, 8));
}

}  // namespace
}  // namespace mps
