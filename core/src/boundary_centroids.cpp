// Beyond the paper (ClusteringOptions::boundary_gap): a cluster on the boundary of the sampled
// surface is represented at its outermost extent instead of its centroid. With plain centroids the
// coarse level ends about half a cluster inside the finer one's boundary, and every finer point
// beyond it has its r outside T (Section 4.2.3). The fallback's counters: the centroids moved
// (ClusteringResult::boundary_centroids) and the moves undone because they would have broken the
// neighbourhood condition (ClusteringResult::boundary_moves_undone).

#include <algorithm>
#include <array>
#include <cmath>
#include <numbers>
#include <vector>

#include "clustering_internal.h"
#include "tangent_basis.h"

namespace mps::detail {
namespace {

constexpr Scalar kTwoPi = 2 * std::numbers::pi_v<Scalar>;

/// A monotone stand-in for the angle of (x, y) in [0, 2 pi): the "diamond angle" in [0, 4).
inline Scalar diamond_angle(Scalar x, Scalar y) {
  const Scalar t = y / (std::abs(x) + std::abs(y));
  if (x >= 0) return y >= 0 ? t : 4 + t;
  return 2 - t;
}

/// diamond_angle(cos(2 pi / 3), sin(2 pi / 3)) = 2 - sin / (|cos| + sin), rounded down.
constexpr Scalar kTwoThirdsPiKey = Scalar(1.3660254037844);

}  // namespace

BoundaryGap::BoundaryGap(Scalar gap) {
  const Scalar g = std::min(gap, kTwoPi);
  key = diamond_angle(std::cos(g), std::sin(g)) + (g >= kTwoPi ? 4 : 0);
}

// No trigonometry: the neighbours are sorted by diamond angle and the gaps compared by the diamond
// angle of their (cos, sin), both monotone in the true angle.
Vec3 boundary_direction(const Vec3& x, const Vec3& n_x, const std::vector<Vec3>& positions,
                        const std::vector<Neighbour>& nb, const BoundaryGap& gap,
                        std::vector<std::array<Scalar, 3>>& fan) {
  const Scalar min_gap_key = gap.key;
  Vec3 u, v;
  tangent_basis(n_x, u, v);
  const Scalar reach2 = nb.empty() ? 0 : nb.back().d2;
  // Most centroids are inside the surface: a neighbour in each of the six 60-degree sectors
  // around x bounds every gap below 2 pi / 3, with no sorting.
  if (min_gap_key >= kTwoThirdsPiKey) {
    constexpr Scalar kSqrt3 = Scalar(1.7320508075688772);
    unsigned sectors = 0;
    for (const Neighbour& m : nb) {
      const Vec3 d = positions[m.index] - x;
      const Scalar dx = d.dot(u), dy = d.dot(v);
      if (!(dx * dx + dy * dy > Scalar(1e-18) * reach2)) continue;  // as the fan below
      const Scalar ay = std::abs(dy);
      const unsigned half = ay < kSqrt3 * dx ? 0 : (ay >= kSqrt3 * std::abs(dx) ? 1 : 2);
      sectors |= 1u << (dy >= 0 ? half : 5 - half);
    }
    if (sectors == 0x3f) return Vec3::Zero();
  }
  fan.clear();
  for (const Neighbour& m : nb) {
    const Vec3 d = positions[m.index] - x;
    const Scalar dx = d.dot(u), dy = d.dot(v);
    const Scalar rho = std::sqrt(dx * dx + dy * dy);
    if (!(rho > Scalar(1e-9) * std::sqrt(reach2))) continue;  // x itself, a duplicate, or above x
    fan.push_back({diamond_angle(dx, dy), dx / rho, dy / rho});
  }
  if (fan.size() < 2) return Vec3::Zero();
  std::sort(
      fan.begin(), fan.end(),
      [](const std::array<Scalar, 3>& a, const std::array<Scalar, 3>& b) { return a[0] < b[0]; });
  // The gap from fan[i] counter-clockwise to the next one, as (cos, sin) of its angle.
  Scalar best_key = -1;
  std::size_t best = 0;
  for (std::size_t i = 0; i < fan.size(); ++i) {
    const auto& a = fan[i];
    const auto& b = fan[(i + 1) % fan.size()];
    const Scalar c = a[1] * b[1] + a[2] * b[2];
    // D(alpha + pi) = D(alpha) + 2, so the sorted keys' difference tells whether the gap is below
    // or above pi exactly; it fixes the side of a rounded sin near 0 (a gap of about 0 is not one
    // of about 2 pi; all neighbours on one ray make the wrap-around gap 2 pi).
    const Scalar da = b[0] - a[0] + (i + 1 == fan.size() ? 4 : 0);
    Scalar s = a[1] * b[2] - a[2] * b[1];
    if ((da < 2 && s < 0) || (da > 2 && s > 0)) s = 0;
    const Scalar key = s == 0 && c > 0 ? (da > 2 ? Scalar(4) : Scalar(0)) : diamond_angle(c, s);
    if (key > best_key) {
      best_key = key;
      best = i;
    }
  }
  if (!(best_key > min_gap_key)) return Vec3::Zero();
  const auto& a = fan[best];
  const auto& b = fan[(best + 1) % fan.size()];
  // a + b = 2 cos(theta / 2) times the bisector: flip it for a gap above pi; at exactly pi it
  // vanishes, and the bisector is a turned by pi / 2.
  const Vec3 sum = (a[1] + b[1]) * u + (a[2] + b[2]) * v;
  const Vec3 bisector = best_key < 2 ? sum : -sum;
  const Scalar len = bisector.norm();
  if (best_key == 2 || !(len > Scalar(1e-12))) return -a[2] * u + a[1] * v;
  return bisector / len;
}

BoundaryMoves move_boundary_centroids(const ClusterItems& items, const std::vector<Vec3>& normals,
                                      RefinedClusters& refined, const ClusteringOptions& options) {
  const std::vector<ClusterRange>& clusters = refined.clusters;
  const std::vector<Centroid>& info = refined.info;
  std::vector<CentroidTest>& tests = refined.tests;
  std::vector<Vec3>& positions = refined.centroids.positions;
  const std::size_t m = clusters.size();
  const std::size_t k = std::max<std::size_t>(1, options.k);
  std::vector<char> moved(m, 0);
  // What refinement left splittable (its budget or its rounds ran out) is no move's doing.
  std::vector<char> settled(m, 0);
  for (std::size_t c = 0; c < m; ++c) settled[c] = !splittable(tests[c], clusters[c].size());
  // The move: along the outward direction b, in the tangent plane, by max over members of
  // (p_i - c) . b.
#pragma omp parallel for schedule(dynamic, 2048)
  for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
    const auto c = std::size_t(sc);
    const Vec3& b = refined.outward[c];
    // A centroid that fails the test (noise thicker than the spacing, where a gap in the fan
    // means little) keeps its place: moving it would only unsettle its neighbours.
    if (b.isZero() || clusters[c].size() < 2 || tests[c].fails) continue;
    Scalar reach = 0;
    for (std::size_t i = clusters[c].begin; i < clusters[c].end; ++i) {
      reach = std::max(reach, (items[i].p - info[c].p).dot(b));
    }
    positions[c] = info[c].p + reach * b;
    moved[c] = reach > 0;
  }
  // The moves must keep what refinement established: every centroid passes the test of
  // Section 4.1, is a singleton, or sits where the input fails it too. Only the centroids whose
  // neighbourhood a move can have changed are rechecked (found as refinement finds those a split
  // can reach, a move of d acting like a split cluster of radius d); around one that now breaks
  // this, the moves are undone, and the check repeats around the undone ones until none breaks it
  // (undoing every move gives back refinement's own final state).
  std::vector<Vec3> unmoved(m);
  std::vector<Centroid> reach_of(m);
  for (std::size_t c = 0; c < m; ++c) {
    unmoved[c] = info[c].p;
    reach_of[c] = {info[c].p, info[c].n, (positions[c] - info[c].p).norm()};
  }
  const KnnIndex unmoved_index(unmoved);
  Scalar max_move = 0;
  for (std::size_t c = 0; c < m; ++c) max_move = std::max(max_move, reach_of[c].radius);
  std::vector<char> changed = moved;
  std::vector<char> bad(m, 0);
  std::vector<Scalar> radius_now = refined.knn_radius;
  const ClusterView view{items, normals, clusters, refined.centroids};
  BoundaryMoves result;
  for (int pass = 0; pass < options.max_boundary_passes; ++pass) {
    std::vector<char> check = reached_by(changed, reach_of, radius_now, unmoved, unmoved_index);
    for (std::size_t c = 0; c < m; ++c) check[c] |= changed[c] | moved[c];
    const KnnIndex final_index(positions);
    std::size_t bad_count = 0;
#pragma omp parallel reduction(+ : bad_count)
    {
      std::vector<Index> idx;
      std::vector<Scalar> d2;
      std::vector<Neighbour> nb;
      InputTestScratch scratch;
#pragma omp for schedule(dynamic, 256)
      for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
        const auto c = std::size_t(sc);
        bad[c] = 0;
        if (!check[c]) continue;
        // Distances recomputed and sorted as refinement's neighbourhoods are (the covariance
        // weights read them).
        gather_neighbours(final_index, positions[c], k, idx, d2, nb);
        radius_now[c] = std::sqrt(nb.back().d2);
        tests[c] = test_centroid(view, c, nb, options, scratch);
        bad[c] = settled[c] && splittable(tests[c], clusters[c].size());
        bad_count += bad[c];
      }
    }
    if (bad_count == 0) break;
    // Undo every move that can have changed a bad centroid's neighbourhood: the moved centroids
    // now in it, and those whose unmoved position lies within its radius plus their move.
    std::fill(changed.begin(), changed.end(), char(0));
    std::size_t undone = 0;
    std::vector<Index> idx, around;
    std::vector<Scalar> d2;
    for (std::size_t c = 0; c < m; ++c) {
      if (!bad[c]) continue;
      const Vec3 x = positions[c];
      final_index.knn(x, k, idx, d2);
      const Scalar radius = std::sqrt(d2.back());
      unmoved_index.radius_unordered(x, (radius + max_move) * (1 + 1e-9), around, d2);
      for (std::size_t h = 0; h < around.size(); ++h) {
        const Index j = around[h];
        if (std::sqrt(d2[h]) <= (radius + reach_of[j].radius) * (1 + 1e-9)) idx.push_back(j);
      }
      idx.push_back(Index(c));
      for (const Index j : idx) {
        if (!moved[j]) continue;
        positions[j] = info[j].p;
        moved[j] = 0;
        changed[j] = 1;
        ++undone;
      }
    }
    result.undone += undone;
    if (undone == 0) break;  // refinement itself stopped at max_refinement_rounds
  }
  result.moved = static_cast<std::size_t>(std::count(moved.begin(), moved.end(), char(1)));
  return result;
}

}  // namespace mps::detail
