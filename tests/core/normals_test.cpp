// Normal estimation against analytic normals, a brute-force oracle of the MLS kernel, and thread
// count invariance.

#include <gtest/gtest.h>
#include <omp.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <functional>
#include <limits>
#include <queue>
#include <tuple>
#include <utility>
#include <vector>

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

/// Brute-force oracle of the orientation (Hoppe et al. 1992), given unit normals of any sign:
/// the symmetric graph of each point's k nearest (by distance, then index; itself excluded), a
/// lazy Prim over it with edges ordered by (1 - |n_i . n_j|, lower end, higher end), from each
/// component's highest point (lowest index on ties) turned to +z, each normal flipped to agree
/// with its tree parent, then each component flipped if most of its normals point towards its
/// centroid.
std::vector<Vec3> oracle_orientation(const std::vector<Vec3>& p, std::vector<Vec3> normals,
                                     std::size_t k) {
  const std::size_t n = p.size();
  std::vector<std::vector<std::size_t>> adj(n);
  for (std::size_t i = 0; i < n; ++i) {
    std::vector<std::pair<Scalar, std::size_t>> all;
    for (std::size_t j = 0; j < n; ++j) all.emplace_back((p[j] - p[i]).squaredNorm(), j);
    std::partial_sort(all.begin(), all.begin() + std::ptrdiff_t(k), all.end());
    for (std::size_t m = 0; m < k; ++m) {
      const std::size_t j = all[m].second;
      if (j == i) continue;
      adj[i].push_back(j);
      adj[j].push_back(i);
    }
  }
  using Edge = std::tuple<Scalar, std::size_t, std::size_t, std::size_t, std::size_t>;
  const auto edge = [&](std::size_t from, std::size_t to) {
    return Edge{1 - std::abs(normals[from].dot(normals[to])), std::min(from, to),
                std::max(from, to), from, to};
  };
  std::vector<char> done(n, 0);
  for (;;) {
    // The next component's seed: its highest unvisited point. Components are found by Prim itself:
    // the highest point of all that remain belongs to one not yet grown.
    std::size_t seed = n;
    for (std::size_t i = 0; i < n; ++i) {
      if (!done[i] && (seed == n || p[i].z() > p[seed].z())) seed = i;
    }
    if (seed == n) break;
    if (normals[seed].z() < 0) normals[seed] = -normals[seed];
    std::vector<std::size_t> members{seed};
    done[seed] = 1;
    std::priority_queue<Edge, std::vector<Edge>, std::greater<>> frontier;
    for (const std::size_t j : adj[seed]) frontier.push(edge(seed, j));
    while (!frontier.empty()) {
      const auto [cost, low, high, from, to] = frontier.top();
      frontier.pop();
      if (done[to]) continue;
      done[to] = 1;
      members.push_back(to);
      if (normals[from].dot(normals[to]) < 0) normals[to] = -normals[to];
      for (const std::size_t j : adj[to]) {
        if (!done[j]) frontier.push(edge(to, j));
      }
    }
    Vec3 centroid = Vec3::Zero();
    for (const std::size_t i : members) centroid += p[i];
    centroid /= Scalar(members.size());
    std::size_t away = 0;
    for (const std::size_t i : members) away += (p[i] - centroid).dot(normals[i]) > 0;
    if (2 * away < members.size()) {
      for (const std::size_t i : members) normals[i] = -normals[i];
    }
  }
  return normals;
}

TEST(EstimateNormals, OrientationIsThatOfPrimsTreeOverTheKnnGraph) {
  // A noisy torus (normals turn fast across its tube), and beside it a noisy sphere: two
  // components, each grown from its own seed.
  PointSet shape = test::torus(60, 24, 1, 0.3);
  for (std::size_t i = 0; i < shape.size(); ++i) {
    shape.positions[i] += Scalar(0.01 * std::sin(37.0 * double(i))) * shape.normals[i];
  }
  const PointSet ball = test::sphere(800, 0.4, Vec3(3, 0, 0.5), 0.01, 9);
  shape.positions.insert(shape.positions.end(), ball.positions.begin(), ball.positions.end());
  shape.normals.clear();
  const int before = omp_get_max_threads();
  for (const int threads : {1, 2, 3}) {
    omp_set_num_threads(threads);
    PointSet p = shape;
    estimate_normals(p, {.k = 10});
    // The oracle starts from the estimate's own normals with every other one reversed: the
    // orientation may depend on the unsigned normals only.
    std::vector<Vec3> unsigned_normals = p.normals;
    for (std::size_t i = 0; i < unsigned_normals.size(); i += 2) {
      unsigned_normals[i] = -unsigned_normals[i];
    }
    const std::vector<Vec3> expected = oracle_orientation(p.positions, unsigned_normals, 10);
    std::size_t differ = 0;
    for (std::size_t i = 0; i < p.size(); ++i) differ += p.normals[i] != expected[i];
    EXPECT_EQ(differ, 0u) << threads << " threads";
  }
  omp_set_num_threads(before);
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
