// coarsen (Eq. 4): smoothing onto the MLS of the downsampled set, then downsampling the smoothed
// set.

#include <gtest/gtest.h>
#include <omp.h>

#include <cmath>

#include "mps/error.h"
#include "mps/clustering.h"
#include "mps/levels.h"
#include "shapes.h"

namespace mps {
namespace {

/// RMS of |p - c| - radius.
Scalar rms_radial_error(const std::vector<Vec3>& points, const Vec3& center, Scalar radius) {
  Scalar sum = 0;
  for (const Vec3& p : points) {
    const Scalar e = (p - center).norm() - radius;
    sum += e * e;
  }
  return std::sqrt(sum / Scalar(points.size()));
}

TEST(Coarsen, SmoothsANoisySphereTowardsTheSphere) {
  const Vec3 center(0.5, -2, 1);
  const Scalar radius = 2;
  const Scalar noise = 0.01;  // relative to the radius
  const PointSet noisy = test::sphere(20000, radius, center, noise, 17);
  const Scalar input_error = rms_radial_error(noisy.positions, center, radius);
  ASSERT_NEAR(input_error, noise * radius, 0.1 * noise * radius);

  const CoarseningResult r = coarsen(noisy);
  ASSERT_EQ(r.smoothed.size(), noisy.size());
  ASSERT_EQ(r.smoothed.normals.size(), noisy.size());
  // Lambda averages clusters of 3 to 5 points (noise / sqrt(3) at worst) and the MLS then averages
  // several centroids: the smoothed points must beat half the input noise.
  const Scalar smoothed_error = rms_radial_error(r.smoothed.positions, center, radius);
  EXPECT_LT(smoothed_error, 0.5 * input_error);
  const Scalar coarse_error = rms_radial_error(r.coarse.centroids.positions, center, radius);
  EXPECT_LT(coarse_error, 0.5 * input_error);

  // MLS normals at the projections: outward, close to the analytic normal.
  for (std::size_t i = 0; i < noisy.size(); ++i) {
    const Vec3 analytic = (r.smoothed.positions[i] - center).normalized();
    ASSERT_GT(r.smoothed.normals[i].dot(analytic), 0.98) << "point " << i;
    ASSERT_NEAR(r.smoothed.normals[i].norm(), 1, 1e-12);
  }
  // The coarser level keeps a third to a fifth of the points.
  const Scalar ratio = Scalar(noisy.size()) / Scalar(r.coarse.centroids.size());
  EXPECT_GE(ratio, 3);
  EXPECT_LE(ratio, 5);
  EXPECT_EQ(r.coarse.cluster_of.size(), noisy.size());
}

TEST(Coarsen, RepeatedLevelsShrinkByAThirdToAFifth) {
  PointSet level = test::torus(300, 100);
  for (int l = 0; l < 3; ++l) {
    const CoarseningResult r = coarsen(level);
    const Scalar ratio = Scalar(level.size()) / Scalar(r.coarse.centroids.size());
    EXPECT_GE(ratio, 3) << "level " << l << ", " << level.size() << " points";
    EXPECT_LE(ratio, 5) << "level " << l << ", " << level.size() << " points";
    // Smoothing moves points by much less than the spacing on a clean torus.
    const Scalar spacing = 2 * 3.14159 * 0.35 / 100 * std::pow(3.5, l / 2.0);
    Scalar worst = 0;
    for (std::size_t i = 0; i < level.size(); ++i) {
      worst = std::max(worst, (r.smoothed.positions[i] - level.positions[i]).norm());
    }
    EXPECT_LT(worst, 2 * spacing) << "level " << l;
    level = r.coarse.centroids;
  }
}

TEST(Coarsen, IdenticalForAnyThreadCount) {
  const PointSet noisy = test::sphere(8000, 1, Vec3::Zero(), 0.01, 4);
  const int before = omp_get_max_threads();
  omp_set_num_threads(1);
  const CoarseningResult one = coarsen(noisy);
  omp_set_num_threads(2);
  const CoarseningResult two = coarsen(noisy);
  omp_set_num_threads(before);
  ASSERT_EQ(one.smoothed.positions, two.smoothed.positions);
  ASSERT_EQ(one.smoothed.normals, two.smoothed.normals);
  ASSERT_EQ(one.coarse.centroids.positions, two.coarse.centroids.positions);
  ASSERT_EQ(one.coarse.cluster_of, two.coarse.cluster_of);
}

TEST(Coarsen, RefinementStaysWithinItsBudget) {
  // Two facing sheets closer than the cluster size: the condition of Section 4.1 fails at many
  // centroids. Refinement may add centroids up to a third of the points (min_reduction = 3) and
  // no further; without a budget (the paper's refinement) the level keeps at least as many.
  const PointSet level = test::facing_sheets(60, 0.02);
  ClusteringOptions unrefined_options;
  unrefined_options.max_refinement_rounds = 0;
  unrefined_options.boundary_gap = 0;
  const CoarseningResult budgeted = coarsen(level);
  const std::size_t budget = level.size() / 3;
  const std::size_t unrefined = cluster_downsample(budgeted.smoothed, unrefined_options).centroids.size();
  EXPECT_LE(budgeted.coarse.centroids.size(), std::max(budget, unrefined));
  CoarseningOptions unbounded;
  unbounded.min_reduction = 0;
  const CoarseningResult paper = coarsen(level, unbounded);
  EXPECT_GE(paper.coarse.centroids.size(), budgeted.coarse.centroids.size());
  EXPECT_FALSE(paper.coarse.refinement_budget_reached);
}

TEST(Coarsen, RejectsInputWithoutNormals) {
  PointSet bare = test::sphere(500);
  bare.normals.clear();
  EXPECT_THROW(coarsen(bare), InvalidInput);
  EXPECT_THROW(coarsen(PointSet{}), InvalidInput);
}

}  // namespace
}  // namespace mps
