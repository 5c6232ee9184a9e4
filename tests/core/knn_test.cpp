// KnnIndex against a brute-force oracle, including exact ties.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <random>

#include "mps/error.h"
#include "knn_internal.h"
#include "mps/knn.h"

namespace mps {
namespace {

std::vector<Vec3> random_points(std::size_t n, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<Scalar> u(-1, 1);
  std::vector<Vec3> p(n);
  for (auto& x : p) x = Vec3(u(rng), u(rng), u(rng));
  return p;
}

std::vector<std::pair<Scalar, Index>> brute_force(const std::vector<Vec3>& p, const Vec3& q) {
  std::vector<std::pair<Scalar, Index>> all;
  for (Index i = 0; i < p.size(); ++i) all.emplace_back((p[i] - q).squaredNorm(), i);
  std::sort(all.begin(), all.end());
  return all;
}

TEST(KnnIndex, MatchesBruteForceKnn) {
  const auto points = random_points(3000, 7);
  const KnnIndex index(points);
  const auto queries = random_points(200, 8);
  std::vector<Index> idx;
  std::vector<Scalar> d2;
  const std::size_t queries_before = detail::total_knn_query_count();
  for (const Vec3& q : queries) {
    for (std::size_t k : {1, 5, 12, 40}) {
      index.knn(q, k, idx, d2);
      const auto oracle = brute_force(points, q);
      ASSERT_EQ(idx.size(), k);
      for (std::size_t j = 0; j < k; ++j) {
        EXPECT_EQ(idx[j], oracle[j].second);
        EXPECT_NEAR(d2[j], oracle[j].first, 1e-12);
      }
    }
  }
  EXPECT_EQ(detail::total_knn_query_count() - queries_before, 800u);
}

TEST(KnnIndex, TiesResolvedByLowestIndex) {
  // Eight duplicates of each corner of a cube: every query has exact ties.
  std::vector<Vec3> points;
  for (int copy = 0; copy < 8; ++copy)
    for (int c = 0; c < 8; ++c) points.emplace_back(c & 1, (c >> 1) & 1, (c >> 2) & 1);
  const KnnIndex index(points);
  std::vector<Index> idx;
  std::vector<Scalar> d2;
  index.knn(Vec3(0.1, 0.1, 0.1), 5, idx, d2);
  // Corner 0 appears at indices 0, 8, 16, ... : the five lowest must come back in order.
  EXPECT_EQ(idx, (std::vector<Index>{0, 8, 16, 24, 32}));
}

TEST(KnnIndex, TiesAtTheKthDistanceResolvedByLowestIndex) {
  // Many copies of a few points in shuffled order, spread over the kd-tree's leaves: the k-th
  // distance is shared by several points, and the k lexicographically smallest (d2, index) must
  // come back whatever the traversal meets first.
  std::vector<Vec3> points;
  std::mt19937_64 rng(3);
  std::uniform_int_distribution<int> corner(0, 7);
  for (int i = 0; i < 400; ++i) {
    const int c = corner(rng);
    points.emplace_back(c & 1, (c >> 1) & 1, (c >> 2) & 1);
  }
  for (const std::size_t leaf : {1u, 4u, 10u, 64u}) {
    const KnnIndex index(points, KnnOptions{leaf});
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    for (const Vec3& q : random_points(50, 4)) {
      for (const std::size_t k : {3u, 30u, 77u}) {
        index.knn(q, k, idx, d2);
        const auto oracle = brute_force(points, q);
        ASSERT_EQ(idx.size(), k);
        for (std::size_t j = 0; j < k; ++j) ASSERT_EQ(idx[j], oracle[j].second) << "leaf " << leaf;
      }
    }
  }
}

// knn_within answers as knn does: with a bound that holds exactly k points (ties at it included),
// with a loose one, and with a wrong one (fewer than k within it), which falls back.
TEST(KnnIndex, BoundedKnnMatchesKnn) {
  std::vector<Vec3> points = random_points(5000, 17);
  for (int c = 0; c < 200; ++c) points.push_back(points[std::size_t(c) * 7]);  // exact ties
  const KnnIndex index(points, KnnOptions{8});
  std::vector<Index> idx, bounded_idx;
  std::vector<Scalar> d2, bounded_d2;
  for (const Vec3& q : random_points(100, 18)) {
    for (const std::size_t k : {1u, 12u, 20u, 64u}) {
      index.knn(q, k, idx, d2);
      const auto oracle = brute_force(points, q);
      for (const Scalar factor : {1.0, 1.3, 4.0, 0.5, 0.0}) {
        index.knn_within(q, k, oracle[k - 1].first * factor, bounded_idx, bounded_d2);
        ASSERT_EQ(bounded_idx, idx) << "k " << k << " factor " << factor;
        ASSERT_EQ(bounded_d2, d2);
      }
      index.knn_within(q, k, std::numeric_limits<Scalar>::quiet_NaN(), bounded_idx, bounded_d2);
      ASSERT_EQ(bounded_idx, idx);
    }
  }
  // A bound on a query at an indexed point: the point itself at distance 0, its duplicate too.
  index.knn(points[7], 2, idx, d2);
  index.knn_within(points[7], 2, 0, bounded_idx, bounded_d2);
  EXPECT_EQ(bounded_idx, idx);
  EXPECT_EQ(idx, (std::vector<Index>{7, 5001}));
}

// Above 16k points the tree is built by parallel tasks; it must answer as the brute force does,
// duplicates and coplanar points included (half the points on one spot, a coplanar grid).
TEST(KnnIndex, ParallelBuildMatchesBruteForce) {
  std::vector<Vec3> half_duplicates = random_points(40000, 31);
  for (std::size_t i = 0; i < half_duplicates.size(); i += 2) half_duplicates[i] = Vec3(0.1, 0.2, 0.3);
  std::vector<Vec3> grid = random_points(40000, 32);
  for (Vec3& p : grid) p = Vec3(std::round(20 * p.x()), std::round(20 * p.y()), 0);
  for (const auto& points : {half_duplicates, grid}) {
    const KnnIndex index(points);
    const auto queries = random_points(100, 33);
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    for (std::size_t q = 0; q < queries.size(); ++q) {
      const Vec3 x = q % 2 ? points[q * 397] : Vec3(20 * queries[q]);
      index.knn(x, 12, idx, d2);
      const auto all = brute_force(points, x);
      ASSERT_EQ(idx.size(), 12u);
      for (std::size_t j = 0; j < 12; ++j) {
        EXPECT_EQ(idx[j], all[j].second) << "query " << q << " rank " << j;
      }
    }
  }
}

TEST(KnnIndex, RadiusMatchesBruteForce) {
  const auto points = random_points(2000, 9);
  const KnnIndex index(points);
  std::vector<Index> idx;
  std::vector<Scalar> d2;
  for (const Vec3& q : random_points(50, 10)) {
    index.radius(q, 0.3, idx, d2);
    const auto oracle = brute_force(points, q);
    std::size_t expected = 0;
    while (expected < oracle.size() && oracle[expected].first <= 0.09) ++expected;
    ASSERT_EQ(idx.size(), expected);
    for (std::size_t j = 0; j < expected; ++j) EXPECT_EQ(idx[j], oracle[j].second);
  }
}

TEST(KnnIndex, UnorderedRadiusFindsTheSamePoints) {
  const auto points = random_points(2000, 11);
  const KnnIndex index(points);
  std::vector<Index> sorted_idx, idx;
  std::vector<Scalar> sorted_d2, d2;
  for (const Vec3& q : random_points(50, 12)) {
    index.radius(q, 0.3, sorted_idx, sorted_d2);
    index.radius_unordered(q, 0.3, idx, d2);
    ASSERT_EQ(idx.size(), sorted_idx.size());
    ASSERT_FALSE(idx.empty());
    for (std::size_t j = 0; j < idx.size(); ++j) {
      EXPECT_DOUBLE_EQ(d2[j], (points[idx[j]] - q).squaredNorm());  // with its own point
    }
    std::vector<std::pair<Scalar, Index>> pairs;
    for (std::size_t j = 0; j < idx.size(); ++j) pairs.emplace_back(d2[j], idx[j]);
    std::sort(pairs.begin(), pairs.end());
    for (std::size_t j = 0; j < pairs.size(); ++j) {
      EXPECT_EQ(pairs[j].second, sorted_idx[j]);
      EXPECT_EQ(pairs[j].first, sorted_d2[j]);
    }
  }
  const std::vector<Vec3> none;
  const KnnIndex empty(none);
  empty.radius_unordered(Vec3::Zero(), 1, idx, d2);
  EXPECT_TRUE(idx.empty() && d2.empty());
}

TEST(KnnIndex, FewerPointsThanKAndEmpty) {
  const std::vector<Vec3> three = {Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(0, 1, 0)};
  const KnnIndex index(three);
  std::vector<Index> idx;
  std::vector<Scalar> d2;
  index.knn(Vec3(0, 0, 0), 10, idx, d2);
  EXPECT_EQ(idx.size(), 3u);
  const std::vector<Vec3> none;
  const KnnIndex empty(none);
  empty.knn(Vec3::Zero(), 4, idx, d2);
  EXPECT_TRUE(idx.empty());
}


// Squared distances that overflow (coordinates near 1e300) or are NaN (a non-finite query) never
// pass the search's `d2 < worst`. The result must still be k valid indices, not whatever an
// earlier query left in the caller's vectors: MlsSurface read positions through such stale
// indices (issue 17, a heap-use-after-free under ASan).
TEST(KnnIndex, NonFiniteDistancesStillGiveKValidIndices) {
  const auto points = random_points(500, 11);
  const KnnIndex index(points);
  const Scalar inf = std::numeric_limits<Scalar>::infinity();
  const Scalar nan = std::numeric_limits<Scalar>::quiet_NaN();
  for (const Vec3& q : {Vec3(1e300, 0, 0), Vec3(-1e200, 1e200, 1e200), Vec3(nan, 0, 0),
                        Vec3(inf, -inf, 0)}) {
    for (std::size_t k : {1, 12, 40}) {
      // What a query over a larger point set leaves behind.
      std::vector<Index> idx(64, Index(1'000'000));
      std::vector<Scalar> d2(64, 0);
      index.knn(q, k, idx, d2);
      ASSERT_EQ(idx.size(), k);
      ASSERT_EQ(d2.size(), k);
      for (std::size_t j = 0; j < k; ++j) {
        ASSERT_LT(idx[j], points.size());
        EXPECT_FALSE(std::isnan(d2[j]));
        if (j > 0) {
          EXPECT_TRUE(d2[j - 1] < d2[j] || (d2[j - 1] == d2[j] && idx[j - 1] < idx[j]));
        }
      }
      std::vector<Index> bounded(64, Index(1'000'000));
      index.knn_within(q, k, 1.0, bounded, d2);
      EXPECT_EQ(bounded, idx);
    }
  }
  // Finite but overflowing: every distance is +inf, so the result is the k smallest indices.
  std::vector<Index> idx;
  std::vector<Scalar> d2;
  index.knn(Vec3(1e300, 1e300, 1e300), 5, idx, d2);
  EXPECT_EQ(idx, (std::vector<Index>{0, 1, 2, 3, 4}));
}

// Points whose coordinates overflow each other's distances: a level translated by 1e300 and
// queried from near the origin, or the reverse.
TEST(KnnIndex, HugeCoordinatesGiveKValidIndices) {
  auto points = random_points(300, 12);
  for (std::size_t i = 0; i < points.size(); i += 2) points[i] *= 1e300;
  const KnnIndex index(points);
  std::vector<Index> idx(64, Index(1'000'000));
  std::vector<Scalar> d2(64, 0);
  for (const Vec3& q : {Vec3(0, 0, 0), Vec3(1e308, 1e308, -1e308), points[0]}) {
    index.knn(q, 24, idx, d2);
    ASSERT_EQ(idx.size(), 24u);
    for (Index i : idx) ASSERT_LT(i, points.size());
  }
}

// An updated index (issue 16: incremental synthesis) answers every query as a fresh tree over the
// edited positions, through successive updates, with moved points landing on exact ties (onto
// other points) and far away; past an eighth of the points stale it builds a tree of its own.
TEST(KnnIndex, UpdatedIndexAnswersAsAFreshOne) {
  std::vector<Vec3> before = random_points(6000, 21);
  auto original = std::make_unique<KnnIndex>(before);
  std::mt19937_64 rng(22);
  std::uniform_int_distribution<Index> pick(0, Index(before.size() - 1));
  std::uniform_real_distribution<Scalar> small(-0.05, 0.05);
  const auto edit = [&](std::vector<Vec3> p, std::size_t moves) {
    for (std::size_t m = 0; m < moves; ++m) {
      const Index i = pick(rng);
      switch (m % 3) {
        case 0: p[i] += Vec3(small(rng), small(rng), small(rng)); break;
        case 1: p[i] = p[pick(rng)]; break;  // a tie with another point
        default: p[i] = Vec3(3, 3, 3) + Vec3(small(rng), 0, 0); break;  // far off
      }
    }
    return p;
  };
  const auto changed = [](const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
    std::vector<Index> out;
    for (Index i = 0; i < a.size(); ++i) {
      if (a[i] != b[i]) out.push_back(i);
    }
    return out;
  };
  const auto queries = random_points(150, 23);
  const auto same_answers = [&](const KnnIndex& updated, const std::vector<Vec3>& p) {
    const KnnIndex fresh(p);
    ASSERT_EQ(updated.size(), p.size());
    EXPECT_EQ(&updated.positions(), &p);
    std::vector<Index> a, b;
    std::vector<Scalar> da, db;
    std::vector<Vec3> probes(queries.begin(), queries.end());
    probes.push_back(Vec3(3, 3, 3));
    probes.push_back(p[17]);
    for (const Vec3& q : probes) {
      for (const std::size_t k : {1u, 12u, 45u}) {
        updated.knn(q, k, a, da);
        fresh.knn(q, k, b, db);
        ASSERT_EQ(a, b);
        ASSERT_EQ(da, db);
        updated.knn_within(q, k, db.back() * 0.5, a, da);  // a bound too tight: retried
        ASSERT_EQ(a, b);
        updated.knn_within(q, k, db.back(), a, da);
        ASSERT_EQ(a, b);
      }
      updated.radius(q, 0.2, a, da);
      fresh.radius(q, 0.2, b, db);
      ASSERT_EQ(a, b);
      ASSERT_EQ(da, db);
    }
    std::vector<Index> order = updated.tree_order();
    std::sort(order.begin(), order.end());
    for (Index i = 0; i < order.size(); ++i) ASSERT_EQ(order[i], i);
  };

  std::vector<Vec3> first = edit(before, 300);
  auto updated = std::make_unique<KnnIndex>(first, *original, changed(before, first));
  EXPECT_GT(updated->stale_count(), 200u);
  same_answers(*updated, first);
  // The original may go: the update holds what it shares.
  original.reset();
  const std::vector<Vec3> second = edit(first, 300);
  const KnnIndex again(second, *updated, changed(first, second));
  EXPECT_GE(again.stale_count(), updated->stale_count());
  updated.reset();
  same_answers(again, second);
  // Unchanged: the same tree, nothing stale.
  const KnnIndex same(second, again, {});
  EXPECT_EQ(same.stale_count(), again.stale_count());
  same_answers(same, second);
  // Most points moved: a tree of its own.
  const std::vector<Vec3> most = edit(second, 4000);
  const KnnIndex rebuilt(most, again, changed(second, most));
  EXPECT_EQ(rebuilt.stale_count(), 0u);
  same_answers(rebuilt, most);

  std::vector<Vec3> wrong(10);
  EXPECT_THROW(KnnIndex(wrong, again, {}), InvalidInput);
  EXPECT_THROW(KnnIndex(second, again, {5, 3}), InvalidInput);
}

}  // namespace
}  // namespace mps
