// Lambda (Section 4.1): downsampling ratios, the neighbourhood condition after refinement, the
// collapse cases of Figure 2, and the partition invariants.

#include <gtest/gtest.h>
#include <omp.h>

#include <algorithm>
#include <array>
#include <cstring>
#include <set>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numbers>
#include <random>

#include "mps/clustering.h"
#include "mps/error.h"
#include "shapes.h"

namespace mps {
namespace {

/// Every point in exactly one cluster, no empty cluster, centroid normals the normalized average
/// normals of their members, and centroids the means of their members, except the
/// r.boundary_centroids ones moved from the mean in its tangent plane (normal to the centroid
/// normal), by no more than the cluster's radius (ClusteringOptions::boundary_gap).
void expect_partition(const PointSet& points, const ClusteringResult& r) {
  const std::size_t m = r.centroids.size();
  ASSERT_EQ(r.cluster_of.size(), points.size());
  ASSERT_EQ(r.centroids.normals.size(), m);
  std::vector<std::size_t> members(m, 0);
  std::vector<Vec3> sum(m, Vec3::Zero()), normal(m, Vec3::Zero());
  for (std::size_t i = 0; i < points.size(); ++i) {
    ASSERT_LT(r.cluster_of[i], m);
    ++members[r.cluster_of[i]];
    sum[r.cluster_of[i]] += points.positions[i];
    normal[r.cluster_of[i]] += points.normals[i];
  }
  const Scalar unit = bounding_box(points.positions).largest_side();
  const Scalar tolerance = 1e-12 * std::max(unit, Scalar(1));
  std::vector<Scalar> radius(m, 0);
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Index c = r.cluster_of[i];
    radius[c] = std::max(radius[c], (points.positions[i] - sum[c] / Scalar(members[c])).norm());
  }
  std::size_t moved = 0;
  for (std::size_t c = 0; c < m; ++c) {
    ASSERT_GT(members[c], 0u) << "empty cluster " << c;
    const Vec3 offset = r.centroids.positions[c] - sum[c] / Scalar(members[c]);
    ASSERT_LT((normal[c].normalized() - r.centroids.normals[c]).norm(), 1e-9);
    if (offset.norm() < tolerance) continue;
    ++moved;
    EXPECT_GT(members[c], 1u) << "moved singleton " << c;
    EXPECT_LT(std::abs(offset.dot(r.centroids.normals[c])), 1e-9 * offset.norm() + tolerance);
    EXPECT_LE(offset.norm(), radius[c] + tolerance);
  }
  EXPECT_EQ(moved, r.boundary_centroids);
}

/// Brute-force replica of the input test of ClusteringOptions::refine_only_where_input_holds:
/// the condition at cluster c's member nearest its centroid, over the members of the clusters of
/// c's k nearest centroids.
bool input_fails_there(const PointSet& points, const ClusteringResult& r,
                       const std::vector<std::vector<Index>>& members, std::size_t c,
                       const ClusteringOptions& o) {
  const Vec3& x = r.centroids.positions[c];
  std::vector<std::pair<Scalar, Index>> order;
  for (std::size_t j = 0; j < r.centroids.size(); ++j) {
    order.emplace_back((r.centroids.positions[j] - x).squaredNorm(), Index(j));
  }
  const std::size_t kk = std::min(o.k, order.size());
  std::partial_sort(order.begin(), order.begin() + std::ptrdiff_t(kk), order.end());
  std::vector<Index> ids;
  for (std::size_t m = 0; m < kk; ++m) {
    ids.insert(ids.end(), members[order[m].second].begin(), members[order[m].second].end());
  }
  std::sort(ids.begin(), ids.end());
  Index rep = members[c].front();
  for (const Index i : members[c]) {
    const Scalar d = (points.positions[i] - x).squaredNorm();
    const Scalar best = (points.positions[rep] - x).squaredNorm();
    if (d < best || (d == best && i < rep)) rep = i;
  }
  PointSet local;
  Index local_rep = 0;
  for (const Index i : ids) {
    if (i == rep) local_rep = Index(local.size());
    local.positions.push_back(points.positions[i]);
    local.normals.push_back(points.normals[i]);
  }
  return !neighbourhood_condition_holds(local, local_rep, o.k, o.normal_agreement, o.flatness);
}

/// Recounts the failing centroids by brute force and checks that each is a singleton cluster or
/// sits where the input fails the test too.
void expect_condition_everywhere(const PointSet& points, const ClusteringResult& r,
                                 const ClusteringOptions& o) {
  std::vector<std::vector<Index>> members(r.centroids.size());
  for (std::size_t i = 0; i < r.cluster_of.size(); ++i)
    members[r.cluster_of[i]].push_back(Index(i));
  std::size_t failing = 0;
  std::size_t failing_in_input = 0;
  for (std::size_t c = 0; c < r.centroids.size(); ++c) {
    if (neighbourhood_condition_holds(r.centroids, Index(c), o.k, o.normal_agreement, o.flatness)) {
      continue;
    }
    ++failing;
    if (members[c].size() == 1) continue;
    const bool input_fails =
        o.refine_only_where_input_holds && input_fails_there(points, r, members, c, o);
    failing_in_input += input_fails;
    EXPECT_TRUE(input_fails) << "centroid " << c << " fails but its cluster could split";
  }
  EXPECT_EQ(failing, r.failing_after_refinement);
  EXPECT_EQ(failing_in_input, r.failing_in_input);
  EXPECT_LT(r.refinement_rounds, o.max_refinement_rounds);
}

/// Two half-planes meeting along the y axis at an opening angle (a thin crease, Figure 2b), with
/// outward normals; spacing about 2 / n.
PointSet wedge(std::size_t n, Scalar opening, std::uint64_t seed = 9) {
  PointSet out;
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<Scalar> jitter(-0.3, 0.3);
  const Scalar step = 2 / Scalar(n - 1);
  for (const Scalar side : {Scalar(1), Scalar(-1)}) {
    const Scalar a = side * opening / 2;
    const Vec3 along(std::cos(a), 0, std::sin(a));
    const Vec3 normal(-std::sin(a) * side, 0, std::cos(a) * side);
    for (std::size_t i = 0; i < n / 2; ++i) {
      for (std::size_t j = 0; j < n; ++j) {
        const Scalar s = step * (Scalar(i) + 0.5 + jitter(rng));
        const Scalar y = -1 + step * (Scalar(j) + jitter(rng));
        out.positions.push_back(s * along + Vec3(0, y, 0));
        out.normals.push_back(normal);
      }
    }
  }
  return out;
}

TEST(Clustering, EachLevelKeepsAThirdToAFifthOnSmoothShapes) {
  const ClusteringOptions o;
  for (PointSet p : {test::sphere(30000), test::torus(240, 90), test::height_field(170)}) {
    for (int level = 0; p.size() >= 1000; ++level) {
      const ClusteringResult r = cluster_downsample(p, o);
      const Scalar ratio = Scalar(p.size()) / Scalar(r.centroids.size());
      EXPECT_GE(ratio, 3) << p.size() << " points, level " << level;
      EXPECT_LE(ratio, 5) << p.size() << " points, level " << level;
      expect_partition(p, r);
      expect_condition_everywhere(p, r, o);
      p = r.centroids;
    }
  }
}

TEST(Clustering, BoundaryClustersSitAtTheirOuterExtent) {
  // The height field over [-1, 1]^2 is open: its outermost clusters move outwards, towards the
  // square's sides; closed shapes have no boundary, and boundary_gap = 0 keeps plain centroids.
  const PointSet field = test::height_field(150);
  const ClusteringOptions o;
  const ClusteringResult r = cluster_downsample(field, o);
  expect_partition(field, r);
  expect_condition_everywhere(field, r, o);
  ClusteringOptions plain_options = o;
  plain_options.boundary_gap = 0;
  const ClusteringResult plain = cluster_downsample(field, plain_options);
  EXPECT_EQ(plain.boundary_centroids, 0u);
  expect_partition(field, plain);
  ASSERT_EQ(plain.centroids.size(), r.centroids.size());  // moves come after the clustering
  // About one centroid per cluster width along each of the four sides (clusters of 2.5 to 5
  // points are about 2 spacings wide: 4 * 150 / 2 = 300).
  EXPECT_GT(r.boundary_centroids, 200u);
  EXPECT_LT(r.boundary_centroids, 450u);
  const Scalar spacing = Scalar(2) / 149;
  const auto distance_to_side = [](const Vec3& p) {
    return 1 - std::max(std::abs(p.x()), std::abs(p.y()));
  };
  std::size_t moved = 0, beyond = 0;
  Scalar plain_reach = 0, moved_reach = 0;  // mean distance of the moved ones to the side
  for (std::size_t c = 0; c < r.centroids.size(); ++c) {
    const Vec3& p = r.centroids.positions[c];
    const Vec3& q = plain.centroids.positions[c];
    if ((p - q).norm() == 0) continue;
    ++moved;
    EXPECT_LT(distance_to_side(q), 3 * spacing) << "an interior centroid moved: " << q.transpose();
    EXPECT_LT(distance_to_side(p), distance_to_side(q)) << "moved inwards: " << q.transpose();
    // The bisector of the gap is not exactly the side's normal: the move can end slightly past
    // the outermost member, at a corner (diagonal bisector) by up to half a spacing.
    EXPECT_GE(distance_to_side(p), -0.6 * spacing) << "moved far beyond the sampled surface";
    beyond += distance_to_side(p) < -0.15 * spacing;
    plain_reach += distance_to_side(q);
    moved_reach += distance_to_side(p);
  }
  EXPECT_EQ(moved, r.boundary_centroids);
  EXPECT_LE(beyond, 8u);  // near the four corners
  // Plain centroids of the outer row sit about half a cluster inside the side; moved ones at
  // their outermost member, on average within a few percent of a spacing of the side (0.42 and
  // -0.03 spacings at the time of writing).
  EXPECT_GT(plain_reach / Scalar(moved), 0.3 * spacing);
  EXPECT_LT(std::abs(moved_reach / Scalar(moved)), 0.15 * spacing);
  std::printf("moved %zu: mean distance to the side %.3f spacings, %.3f unmoved\n", moved,
              moved_reach / Scalar(moved) / spacing, plain_reach / Scalar(moved) / spacing);
  for (const PointSet& closed : {test::sphere(20000), test::torus(200, 80)}) {
    EXPECT_EQ(cluster_downsample(closed, o).boundary_centroids, 0u);
  }
}

TEST(Clustering, ClustersRespectTheTargetSize) {
  const PointSet p = test::sphere(5000);
  for (const std::size_t size : {1u, 2u, 5u, 9u}) {
    ClusteringOptions o;
    o.max_cluster_size = size;
    o.max_refinement_rounds = 0;
    const ClusteringResult r = cluster_downsample(p, o);
    std::vector<std::size_t> members(r.centroids.size(), 0);
    for (const Index c : r.cluster_of) ++members[c];
    // At most the target, and exactly it somewhere: a cluster of the target size is not split
    // (the criterion is "more than", so `>=` would halve every cluster of that size).
    EXPECT_EQ(*std::max_element(members.begin(), members.end()), size);
    if (size == 1) {
      EXPECT_EQ(r.centroids.size(), p.size());
    }
  }
}

class ThinCrease : public ::testing::TestWithParam<bool> {};

TEST_P(ThinCrease, RefinementSplitsUntilTheConditionHolds) {
  const PointSet p = wedge(80, 0.35);  // 20 degrees
  ClusteringOptions o;
  o.refine_only_where_input_holds = GetParam();
  ClusteringOptions none = o;
  none.max_refinement_rounds = 0;
  const ClusteringResult before = cluster_downsample(p, none);
  std::size_t failing_before = 0;
  for (std::size_t c = 0; c < before.centroids.size(); ++c) {
    failing_before += !neighbourhood_condition_holds(before.centroids, Index(c), o.k,
                                                     o.normal_agreement, o.flatness);
  }
  ASSERT_GT(failing_before, 0u) << "the crease should trouble plain clustering";
  EXPECT_EQ(failing_before, before.failing_after_refinement);
  const ClusteringResult r = cluster_downsample(p, o);
  EXPECT_GT(r.clusters_split_by_refinement, 0u);
  EXPECT_GT(r.centroids.size(), before.centroids.size());
  expect_partition(p, r);
  expect_condition_everywhere(p, r, o);
  if (o.refine_only_where_input_holds) {
    // Splitting stops where the input fails too, instead of cutting the apex into singletons.
    EXPECT_LT(r.failing_after_refinement, failing_before);
  } else {
    EXPECT_EQ(r.failing_in_input, 0u);
  }
}

INSTANTIATE_TEST_SUITE_P(BothRules, ThinCrease, ::testing::Bool());

TEST(Clustering, NoiseThickerThanTheSpacingIsNotSplitToSingletons) {
  // A sheet whose points scatter across its plane by twice the spacing and whose normals are
  // random within 70 degrees: the input fails the test nearly everywhere, and splitting cannot
  // help. The paper's rule then shrinks the level towards singletons; the input-aware rule keeps
  // the downsampling factor.
  PointSet p = test::height_field(100, 0);
  std::mt19937_64 rng(21);
  std::normal_distribution<Scalar> gauss(0, 1);
  for (std::size_t i = 0; i < p.size(); ++i) {
    p.positions[i].z() += 0.04 * gauss(rng);
    p.normals[i] = (Vec3(0, 0, 1) + 0.7 * Vec3(gauss(rng), gauss(rng), 0)).normalized();
  }
  ClusteringOptions paper;
  paper.refine_only_where_input_holds = false;
  const ClusteringResult plain = cluster_downsample(p, paper);
  const ClusteringResult aware = cluster_downsample(p, ClusteringOptions{});
  expect_partition(p, aware);
  expect_condition_everywhere(p, aware, ClusteringOptions{});
  EXPECT_GT(aware.failing_in_input, 0u);
  const Scalar ratio_aware = Scalar(p.size()) / Scalar(aware.centroids.size());
  const Scalar ratio_plain = Scalar(p.size()) / Scalar(plain.centroids.size());
  EXPECT_GT(ratio_aware, 2.5);
  EXPECT_LT(ratio_plain, ratio_aware);
}

TEST(Clustering, CloseFacingSheetsDoNotCollapse) {
  // Spacing 2/39 ~ 0.05; gap 0.005 is a tenth of the spacing and far below spacing * k.
  const Scalar gap = 0.005;
  const PointSet p = test::facing_sheets(40, gap);
  const ClusteringOptions o;
  const ClusteringResult r = cluster_downsample(p, o);
  expect_partition(p, r);
  expect_condition_everywhere(p, r, o);
  // No cluster mixes the sheets: every centroid sits on one sheet, with that sheet's normal, and
  // agrees with every member of its cluster.
  std::size_t up = 0;
  for (std::size_t c = 0; c < r.centroids.size(); ++c) {
    const Vec3& x = r.centroids.positions[c];
    const Vec3& n = r.centroids.normals[c];
    ASSERT_NEAR(std::abs(x.z()), gap / 2, 1e-12) << "centroid " << c << " between the sheets";
    ASSERT_GT(n.dot(Vec3(0, 0, x.z() > 0 ? 1 : -1)), 1 - 1e-12) << "centroid " << c;
    up += x.z() > 0;
  }
  for (std::size_t i = 0; i < p.size(); ++i) {
    ASSERT_GT(p.normals[i].dot(r.centroids.normals[r.cluster_of[i]]), 0.99) << "point " << i;
  }
  // Both sheets keep their share of the points.
  const Scalar share = Scalar(up) / Scalar(r.centroids.size());
  EXPECT_GT(share, 0.4);
  EXPECT_LT(share, 0.6);
  // And each centroid's own-sheet neighbours agree with it: the k nearest centroids on its side.
  for (std::size_t c = 0; c < r.centroids.size(); c += 5) {
    const Vec3& x = r.centroids.positions[c];
    for (std::size_t j = 0; j < r.centroids.size(); ++j) {
      const Vec3& y = r.centroids.positions[j];
      if ((x - y).norm() < 0.2 && (x.z() > 0) == (y.z() > 0)) {
        ASSERT_GT(r.centroids.normals[j].dot(r.centroids.normals[c]), 0.99);
      }
    }
  }
}

TEST(Clustering, MaxCentroidsBoundsRefinement) {
  // The crease makes refinement split: with a budget at or above the final count the result is
  // the unlimited one, to the bit; below it refinement makes exactly the budget's centroids.
  const PointSet p = wedge(80, 0.35);
  const ClusteringOptions unlimited;
  const ClusteringResult full = cluster_downsample(p, unlimited);
  ASSERT_GT(full.clusters_split_by_refinement, 0u);
  EXPECT_FALSE(full.refinement_budget_reached);
  ClusteringOptions at = unlimited;
  at.max_centroids = full.centroids.size();
  const ClusteringResult same = cluster_downsample(p, at);
  EXPECT_FALSE(same.refinement_budget_reached);
  EXPECT_EQ(same.cluster_of, full.cluster_of);
  EXPECT_EQ(same.centroids.positions, full.centroids.positions);
  EXPECT_EQ(same.boundary_centroids, full.boundary_centroids);

  ClusteringOptions none = unlimited;
  none.max_refinement_rounds = 0;
  const std::size_t unrefined = cluster_downsample(p, none).centroids.size();
  ASSERT_GT(full.centroids.size(), unrefined + 3);
  ClusteringOptions below = unlimited;
  below.max_centroids = unrefined + 3;
  const ClusteringResult cut = cluster_downsample(p, below);
  EXPECT_TRUE(cut.refinement_budget_reached);
  EXPECT_EQ(cut.centroids.size(), unrefined + 3);
  EXPECT_EQ(cut.clusters_split_by_refinement, 3u);
  EXPECT_GT(cut.failing_after_refinement, 0u);
  expect_partition(p, cut);
}

TEST(Clustering, DeterministicForAnyThreadCount) {
  const PointSet p = wedge(120, 0.3);
  const int before = omp_get_max_threads();
  omp_set_num_threads(1);
  const ClusteringResult one = cluster_downsample(p);
  for (const int threads : {2, 5}) {
    omp_set_num_threads(threads);
    const ClusteringResult many = cluster_downsample(p);
    ASSERT_EQ(one.cluster_of, many.cluster_of);
    ASSERT_EQ(one.centroids.positions, many.centroids.positions);
    ASSERT_EQ(one.centroids.normals, many.centroids.normals);
    EXPECT_EQ(one.refinement_rounds, many.refinement_rounds);
    EXPECT_EQ(one.failing_after_refinement, many.failing_after_refinement);
  }
  omp_set_num_threads(before);
}

TEST(Clustering, DuplicatesAndTinySets) {
  PointSet same;
  same.positions.assign(37, Vec3(1, 2, 3));
  same.normals.assign(37, Vec3(0, 1, 0));
  const ClusteringResult r = cluster_downsample(same);
  expect_partition(same, r);
  std::vector<std::size_t> members(r.centroids.size(), 0);
  for (const Index c : r.cluster_of) ++members[c];
  EXPECT_LE(*std::max_element(members.begin(), members.end()),
            ClusteringOptions{}.max_cluster_size);
  PointSet one;
  one.positions = {Vec3(0, 0, 0)};
  one.normals = {Vec3(0, 0, 1)};
  EXPECT_EQ(cluster_downsample(one).centroids.size(), 1u);
}

TEST(Clustering, RejectsBadInput) {
  EXPECT_THROW(cluster_downsample(PointSet{}), InvalidInput);
  PointSet bare = test::sphere(100);
  bare.normals.clear();
  EXPECT_THROW(cluster_downsample(bare), InvalidInput);
  const PointSet p = test::sphere(100);
  EXPECT_THROW(neighbourhood_condition_holds(p, 100, 12, 0.5, 0.05), InvalidInput);
  PointSet nan = p;
  nan.positions[3].x() = std::numeric_limits<Scalar>::quiet_NaN();
  EXPECT_THROW(cluster_downsample(nan), InvalidInput);
  ClusteringOptions zero;
  zero.max_cluster_size = 0;
  EXPECT_THROW(cluster_downsample(p, zero), InvalidInput);
}

TEST(NeighbourhoodCondition, FlatPassesOpposedCurvedFails) {
  // A flat patch with one flipped normal still passes (lambda0 / lambda1 ~ 0); the same patch bent
  // into a tight ridge fails once a normal disagrees.
  const PointSet flat = test::height_field(10, 0);
  PointSet flipped = flat;
  flipped.normals[45] = -flipped.normals[45];
  EXPECT_TRUE(neighbourhood_condition_holds(flipped, 44, 12, 0.5, 0.05));
  PointSet ridge = test::height_field(10, 0.6, 4);
  EXPECT_TRUE(neighbourhood_condition_holds(ridge, 44, 12, -1, 0.0));  // tau = -1: always agrees
  ridge.normals[45] = -ridge.normals[45];
  EXPECT_FALSE(neighbourhood_condition_holds(ridge, 44, 12, 0.5, 0.0));
}

/// ClusteringOptions::grid_cell: a patch added in one corner moves only the clusters of the cells
/// it touches and their neighbours' (refinement reads k-neighbourhoods across cell faces); the
/// centroids farther than two cells from it are the same, bit for bit.
TEST(Clustering, AGridKeepsAChangeWithinTheCellsItTouches) {
  const PointSet before = test::height_field(150);
  PointSet after = before;
  const Vec3 patch(-0.9, -0.9, 0);
  for (int i = 0; i < 10; ++i) {
    for (int j = 0; j < 10; ++j) {
      after.positions.emplace_back(patch.x() + 0.004 * i + 0.001, patch.y() + 0.004 * j + 0.001, 0.0);
      after.normals.emplace_back(0, 0, 1);
    }
  }
  ClusteringOptions options;
  options.grid_cell = 0.25;
  const Scalar cell = options.grid_cell;
  const ClusteringResult a = cluster_downsample(before, options);
  const ClusteringResult b = cluster_downsample(after, options);
  std::set<std::array<std::uint64_t, 3>> theirs;
  for (const Vec3& p : a.centroids.positions) {
    std::array<std::uint64_t, 3> key{};
    std::memcpy(key.data(), p.data(), sizeof(key));
    theirs.insert(key);
  }
  std::size_t far = 0, same = 0;
  for (const Vec3& p : b.centroids.positions) {
    if ((p - patch).head<2>().norm() < 4 * cell) continue;
    ++far;
    std::array<std::uint64_t, 3> key{};
    std::memcpy(key.data(), p.data(), sizeof(key));
    same += theirs.count(key);
  }
  std::printf("%zu centroids far from the patch, %zu unchanged\n", far, same);
  EXPECT_GT(far, a.centroids.size() / 2);
  EXPECT_EQ(same, far);
}

}  // namespace
}  // namespace mps
