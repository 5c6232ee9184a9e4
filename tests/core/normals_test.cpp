// Normal estimation against analytic normals, a brute-force oracle of the MLS kernel, and thread
// count invariance.

#include <gtest/gtest.h>
#include <omp.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <limits>
#include <utility>

#include "mps/error.h"
#include "mps/mls.h"
#include "mps/normals.h"
#include "shapes.h"

namespace mps {
namespace {

/// Rigid motion applied to positions and normals.
PointSet moved(PointSet s, const Mat3& rotation, const Vec3& translation) {
  for (Vec3& p : s.positions) p = rotation * p + translation;
  for (Vec3& n : s.normals) n = rotation * n;
  return s;
}

Mat3 some_rotation() {
  return (Eigen::AngleAxis<Scalar>(0.7, Vec3(1, 2, -0.5).normalized())).toRotationMatrix();
}

/// Worst |n . analytic| and the count of normals pointing against the analytic (outward) normal.
std::pair<Scalar, std::size_t> compare(const std::vector<Vec3>& estimated,
                                       const std::vector<Vec3>& analytic) {
  Scalar worst = 1;
  std::size_t flipped = 0;
  for (std::size_t i = 0; i < estimated.size(); ++i) {
    const Scalar d = estimated[i].dot(analytic[i]);
    worst = std::min(worst, std::abs(d));
    if (d < 0) ++flipped;
  }
  return {worst, flipped};
}

TEST(EstimateNormals, SphereAndTorusMatchAnalyticOutwardNormals) {
  for (const PointSet& shape :
       {test::sphere(4000), moved(test::sphere(3000, 2.0), some_rotation(), Vec3(10, -5, 3)),
        test::torus(80, 30),
        moved(test::torus(100, 32, 2, 0.6), some_rotation(), Vec3(-4, 1, 0))}) {
    PointSet p = shape;
    p.normals.clear();
    estimate_normals(p);
    ASSERT_EQ(p.normals.size(), p.size());
    const auto [worst, flipped] = compare(p.normals, shape.normals);
    EXPECT_GT(worst, 0.99) << p.size() << " points";
    EXPECT_EQ(flipped, 0u);
    for (const Vec3& n : p.normals) ASSERT_NEAR(n.norm(), 1, 1e-12);
  }
}

TEST(EstimateNormals, NoisySphereStaysOutward) {
  const PointSet shape = test::sphere(6000, 1, Vec3::Zero(), 0.002, 5);
  PointSet p = shape;
  estimate_normals(p, {.k = 16});
  const auto [worst, flipped] = compare(p.normals, shape.normals);
  EXPECT_GT(worst, 0.95);
  EXPECT_EQ(flipped, 0u);
}

TEST(EstimateNormals, EachComponentIsOrientedOnItsOwn) {
  PointSet a = test::sphere(1500, 1, Vec3(0, 0, 0));
  const PointSet b = test::sphere(1500, 0.5, Vec3(5, 0, 0));
  a.positions.insert(a.positions.end(), b.positions.begin(), b.positions.end());
  a.normals.insert(a.normals.end(), b.normals.begin(), b.normals.end());
  PointSet p = a;
  estimate_normals(p);
  const auto [worst, flipped] = compare(p.normals, a.normals);
  EXPECT_GT(worst, 0.99);
  EXPECT_EQ(flipped, 0u);
}

TEST(EstimateNormals, OpenHeightFieldIsConsistent) {
  const PointSet shape = test::height_field(60);
  PointSet p = shape;
  estimate_normals(p);
  const auto [worst, flipped] = compare(p.normals, shape.normals);
  EXPECT_GT(worst, 0.98);
  // One orientation for the whole sheet, whichever it is.
  EXPECT_TRUE(flipped == 0 || flipped == p.size()) << flipped;
}

TEST(EstimateNormals, RejectsBadInput) {
  PointSet two;
  two.positions = {Vec3(0, 0, 0), Vec3(1, 0, 0)};
  EXPECT_THROW(estimate_normals(two), InvalidInput);
  PointSet nan = test::sphere(50);
  nan.positions[7].y() = std::numeric_limits<Scalar>::quiet_NaN();
  EXPECT_THROW(estimate_normals(nan), InvalidInput);
  // Collinear points: a normal exists (any perpendicular), finite and unit, no crash.
  PointSet line;
  for (int i = 0; i < 30; ++i) line.positions.emplace_back(Scalar(i), 0, 0);
  estimate_normals(line);
  for (const Vec3& n : line.normals) {
    ASSERT_TRUE(n.allFinite());
    EXPECT_NEAR(n.norm(), 1, 1e-12);
  }
}

/// Brute-force oracle of the MLS covariance normal at p_i: k nearest by sorting all points,
/// phi(d) = exp(-d^2/h^2) - exp(-R^2/h^2) with h = R/3, covariance about the weighted centroid,
/// eigenvectors by the iterative solver.
Vec3 oracle_normal(const std::vector<Vec3>& p, std::size_t i, std::size_t k) {
  std::vector<std::pair<Scalar, std::size_t>> all;
  for (std::size_t j = 0; j < p.size(); ++j) all.emplace_back((p[j] - p[i]).squaredNorm(), j);
  std::partial_sort(all.begin(), all.begin() + std::ptrdiff_t(k), all.end());
  const Scalar r2 = all[k - 1].first;
  const Scalar h2 = r2 / 9;
  Scalar wsum = 0;
  Vec3 c = Vec3::Zero();
  std::vector<Scalar> w(k);
  for (std::size_t m = 0; m < k; ++m) {
    w[m] = std::exp(-all[m].first / h2) - std::exp(-r2 / h2);
    wsum += w[m];
    c += w[m] * p[all[m].second];
  }
  c /= wsum;
  Mat3 cov = Mat3::Zero();
  for (std::size_t m = 0; m < k; ++m) {
    const Vec3 y = p[all[m].second] - c;
    cov += w[m] * y * y.transpose();
  }
  Eigen::SelfAdjointEigenSolver<Mat3> eig(cov / wsum);
  return eig.eigenvectors().col(0);
}

TEST(CovarianceNormals, MatchTheBruteForceKernelOracle) {
  // A torus has two curvatures and a noisy sphere has rough neighbourhoods: both test the
  // closed-form eigen solver against the iterative one.
  for (const PointSet& shape : {test::torus(50, 20), test::sphere(2000, 1, Vec3(3, 3, 3), 0.01)}) {
    const KnnIndex index(shape.positions);
    for (const std::size_t k : {6u, 12u, 20u}) {
      const std::vector<Vec3> n = covariance_normals(shape.positions, index, shape.normals, k);
      Scalar worst = 1;
      for (std::size_t i = 0; i < shape.size(); i += 7) {
        worst = std::min(worst, std::abs(n[i].dot(oracle_normal(shape.positions, i, k))));
        ASSERT_GE(n[i].dot(shape.normals[i]), 0) << "not oriented by the reference";
      }
      EXPECT_GT(worst, 1 - 1e-9) << "k = " << k;
    }
  }
}

TEST(CovarianceNormals, EqualTheMlsCovarianceNormalAtThePoints) {
  // Synthesis computes a level's normals with covariance_normals; the MLS of that level must see
  // the same normals, so the kernels must agree to rounding.
  const PointSet shape = test::torus(40, 16);
  PointSet bare;
  bare.positions = shape.positions;
  const MlsSurface mls(bare, {.k = 12, .normal_mode = NormalMode::kCovariance});
  const std::vector<Vec3> n = covariance_normals(shape.positions, mls.index(), shape.normals, 12);
  Scalar worst = 0;
  for (std::size_t i = 0; i < shape.size(); ++i) {
    const Vec3 m = mls.frame(shape.positions[i], false, shape.normals[i]).normal;
    worst = std::max(worst, (m - n[i]).norm());
  }
  EXPECT_LT(worst, 1e-14);
}

TEST(CovarianceNormals, IdenticalForAnyThreadCount) {
  const PointSet shape = test::sphere(20000, 1, Vec3::Zero(), 0.01, 3);
  const KnnIndex index(shape.positions);
  const int before = omp_get_max_threads();
  omp_set_num_threads(1);
  const std::vector<Vec3> one = covariance_normals(shape.positions, index, shape.normals, 12);
  PointSet est1 = shape;
  estimate_normals(est1);
  for (const int threads : {2, 3, 8}) {
    omp_set_num_threads(threads);
    const std::vector<Vec3> many = covariance_normals(shape.positions, index, shape.normals, 12);
    PointSet est = shape;
    estimate_normals(est);
    ASSERT_EQ(one.size(), many.size());
    for (std::size_t i = 0; i < one.size(); ++i) {
      ASSERT_EQ(one[i], many[i]) << "point " << i << ", " << threads << " threads";
      ASSERT_EQ(est1.normals[i], est.normals[i]) << "point " << i << ", " << threads << " threads";
    }
  }
  omp_set_num_threads(before);
}

TEST(CovarianceNormals, RejectsMismatchedSizes) {
  const PointSet shape = test::sphere(100);
  const KnnIndex index(shape.positions);
  std::vector<Vec3> short_reference(shape.normals.begin(), shape.normals.begin() + 10);
  EXPECT_THROW(covariance_normals(shape.positions, index, short_reference, 12), InvalidInput);
  const std::vector<Vec3> other(50, Vec3::Zero());
  EXPECT_THROW(covariance_normals(other, index, {}, 12), InvalidInput);
}

}  // namespace
}  // namespace mps
