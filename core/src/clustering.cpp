// Lambda (Section 4.1): hierarchical clustering after Pauly, Gross, Kobbelt (2002), then the
// paper's refinement loop on the centroids' k-neighbourhoods.
//
// Points live in one array of items that the recursive splits partition in place, so every cluster
// is a contiguous range of it; a split replaces a range by its two halves. Cluster order is the
// order of the ranges, which makes the whole operator deterministic and independent of the thread
// count (parallel work only ever touches disjoint ranges, merged in order).

#include "mps/clustering.h"

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstddef>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include <omp.h>

#include "mps/error.h"
#include "mps/knn.h"
#include "tangent_basis.h"
#include "weighted_covariance.h"

namespace mps {
namespace {

/// Refinement rebuilds its base kd-tree once more than 1/kRebuildDirtyFraction of the centroids
/// are to be rechecked (see cluster_downsample).
constexpr std::size_t kRebuildDirtyFraction = 24;

/// The MLS kernel width of the refinement test's covariance (Eq. 1, h = R / 3).
constexpr Scalar kSupportFraction = Scalar(1) / 3;

/// A point as the splits move it: position and input index (32 bytes; the normals stay in the
/// input, read through id, so that the partitions move less memory).
struct Item {
  // Left uninitialized on purpose: the array of 10^6 items is filled in parallel right away, and
  // zero-filling it first costs as much as a clustering level.
  Item() {}  // NOLINT(modernize-use-equals-default)
  Item(const Vec3& p_, Index id_) : p(p_), id(id_) {}
  Vec3 p;
  Index id;
};

using Normals = std::vector<Vec3>;

struct Range {
  std::size_t begin;
  std::size_t end;
  std::size_t size() const { return end - begin; }
};

/// Largest eigenvector of a symmetric 3x3 matrix.
Vec3 principal_axis(const Mat3& m) {
  Eigen::SelfAdjointEigenSolver<Mat3> eig;
  eig.computeDirect(m);
  Vec3 axis = eig.eigenvectors().col(2);
  if (!axis.allFinite() || !(axis.squaredNorm() > 0.5)) axis = Vec3::UnitX();
  return axis;
}

/// Whether a small cluster's normals can be averaged: no member's normal is opposed to the mean
/// (n_i . n_mean > 0). A cluster that straddles two facing sheets, or an inconsistently oriented
/// noisy patch, would get a meaningless normalized average (zero for two facing sheets, Figure
/// 2a), so it is split whatever its size. Milder disagreement (a crease) is left to refinement.
bool normals_coherent(const Item* first, const Item* last, const Normals& normals) {
  Vec3 sum = Vec3::Zero();
  for (const Item* it = first; it != last; ++it) sum += normals[it->id];
  const Scalar len = sum.norm();
  if (!(len > 0)) return false;
  const Vec3 mean = sum / len;
  for (const Item* it = first; it != last; ++it) {
    if (!(normals[it->id].dot(mean) > 0)) return false;
  }
  return true;
}

/// Splits items[r) in two and returns the first index of the second half. Spatially by the plane
/// through the centroid normal to the largest covariance eigenvector (Pauly et al. 2002), or,
/// when `by_normals`, by the plane through the mean normal normal to the normals' principal axis
/// (separating the two sheets or the two sides of a crease). Falls back to halving by rank along
/// the axis when the plane leaves one side empty (duplicates), so every split makes progress.
std::size_t split(std::vector<Item>& items, const Normals& normals, Range r, bool by_normals) {
  Item* first = items.data() + r.begin;
  Item* last = items.data() + r.end;
  const auto key_of = [by_normals, &normals](const Item& it) -> const Vec3& {
    return by_normals ? normals[it.id] : it.p;
  };
  // Sums relative to the first item keep the covariance well conditioned far from the origin.
  const Vec3 origin = key_of(*first);
  Vec3 sum = Vec3::Zero();
  Mat3 sum2 = Mat3::Zero();
  for (const Item* it = first; it != last; ++it) {
    const Vec3 d = key_of(*it) - origin;
    sum += d;
    sum2.noalias() += d * d.transpose();
  }
  const Scalar count = Scalar(r.size());
  const Vec3 mean = sum / count;
  const Mat3 cov = sum2 / count - mean * mean.transpose();
  const Vec3 axis = principal_axis(cov);
  const Vec3 center = origin + mean;
  Item* mid = std::partition(first, last,
                             [&](const Item& it) { return (key_of(it) - center).dot(axis) < 0; });
  if (mid == first || mid == last) {
    mid = first + r.size() / 2;
    std::nth_element(first, mid, last, [&](const Item& a, const Item& b) {
      const Scalar ka = (key_of(a) - center).dot(axis);
      const Scalar kb = (key_of(b) - center).dot(axis);
      return ka < kb || (ka == kb && a.id < b.id);
    });
  }
  return r.begin + std::size_t(mid - first);
}

/// Whether a range is a final cluster of the hierarchical phase.
bool is_leaf(const std::vector<Item>& items, const Normals& normals, Range r,
             const ClusteringOptions& o) {
  if (r.size() <= 1) return true;
  if (r.size() > o.max_cluster_size) return false;
  return normals_coherent(items.data() + r.begin, items.data() + r.end, normals);
}

/// One binary split of a range, spatial unless its normals disagree.
std::pair<Range, Range> split_cluster(std::vector<Item>& items, const Normals& normals, Range r,
                                      const ClusteringOptions& o) {
  const bool by_normals = r.size() <= o.max_cluster_size &&
                          !normals_coherent(items.data() + r.begin, items.data() + r.end, normals);
  const std::size_t mid = split(items, normals, r, by_normals);
  return {Range{r.begin, mid}, Range{mid, r.end}};
}

/// Recursive splitting of one range into leaves, depth first, left half first.
void cluster_range(std::vector<Item>& items, const Normals& normals, Range root,
                   const ClusteringOptions& o, std::vector<Range>& out) {
  std::vector<Range> stack{root};
  while (!stack.empty()) {
    const Range r = stack.back();
    stack.pop_back();
    if (is_leaf(items, normals, r, o)) {
      out.push_back(r);
      continue;
    }
    const auto [left, right] = split_cluster(items, normals, r, o);
    stack.push_back(right);
    stack.push_back(left);
  }
}

std::vector<Range> hierarchical_clustering(std::vector<Item>& items, const Normals& normals,
                                           const ClusteringOptions& o) {
  // Split breadth first until there is enough independent work for every thread, then finish
  // each range in parallel; leaves are concatenated in range order.
  std::vector<Range> frontier{Range{0, items.size()}};
  constexpr std::size_t kTasks = 64;
  for (int depth = 0; depth < 16 && frontier.size() < kTasks; ++depth) {
    // The ranges of one depth are disjoint: split them in parallel, assemble in order.
    std::vector<char> splits(frontier.size(), 0);
    std::vector<std::pair<Range, Range>> halves(frontier.size());
#pragma omp parallel for schedule(dynamic, 1)
    for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(frontier.size()); ++t) {
      const Range r = frontier[std::size_t(t)];
      if (r.size() <= 4 * o.max_cluster_size || is_leaf(items, normals, r, o)) continue;
      halves[std::size_t(t)] = split_cluster(items, normals, r, o);
      splits[std::size_t(t)] = 1;
    }
    std::vector<Range> next;
    for (std::size_t t = 0; t < frontier.size(); ++t) {
      if (!splits[t]) {
        next.push_back(frontier[t]);
        continue;
      }
      next.push_back(halves[t].first);
      next.push_back(halves[t].second);
    }
    const bool grew = next.size() > frontier.size();
    frontier = std::move(next);
    if (!grew) break;
  }
  std::vector<std::vector<Range>> parts(frontier.size());
#pragma omp parallel for schedule(dynamic, 1)
  for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(frontier.size()); ++t) {
    cluster_range(items, normals, frontier[std::size_t(t)], o, parts[std::size_t(t)]);
  }
  std::vector<Range> clusters;
  for (const auto& part : parts) clusters.insert(clusters.end(), part.begin(), part.end());
  return clusters;
}

/// Centroid, normalized average normal and radius (farthest member from the centroid).
struct Centroid {
  Vec3 p;
  Vec3 n;
  Scalar radius;
};

Centroid centroid_of(const std::vector<Item>& items, const Normals& normals, Range r) {
  Vec3 origin = items[r.begin].p;
  Vec3 sum = Vec3::Zero();
  Vec3 normal = Vec3::Zero();
  for (std::size_t i = r.begin; i < r.end; ++i) {
    sum += items[i].p - origin;
    normal += normals[items[i].id];
  }
  Centroid c;
  c.p = origin + sum / Scalar(r.size());
  const Scalar len = normal.norm();
  c.n = len > 0 ? Vec3(normal / len) : normals[items[r.begin].id];
  c.radius = 0;
  for (std::size_t i = r.begin; i < r.end; ++i) {
    c.radius = std::max(c.radius, (items[i].p - c.p).norm());
  }
  return c;
}

/// Per-cluster arrays of one refinement round, kept from round to round so that their buffers
/// are reused (see cluster_downsample).
struct RoundArrays {
  std::vector<Range> clusters;
  std::vector<Centroid> info;
  std::vector<char> dirty, fails, input_fails;
  std::vector<Index> base_of;
  std::vector<Scalar> radius;
  std::vector<Vec3> outward;
  void resize(std::size_t m, bool with_outward) {
    if (clusters.capacity() < m) {
      // Refinement adds up to a quarter of the clusters over its rounds: one allocation for all.
      const std::size_t room = m + m / 2;
      clusters.reserve(room);
      info.reserve(room);
      dirty.reserve(room);
      fails.reserve(room);
      input_fails.reserve(room);
      base_of.reserve(room);
      radius.reserve(room);
      if (with_outward) outward.reserve(room);
    }
    clusters.resize(m);
    info.resize(m);
    dirty.resize(m);
    fails.resize(m);
    input_fails.resize(m);
    base_of.resize(m);
    radius.resize(m);
    outward.resize(with_outward ? m : 0);
  }
};

/// The test of Section 4.1 at x (normal n_x) over its sorted neighbourhood nb in `positions`:
/// min_j n_j . n_x > tau, or lambda0 / lambda1 < nu (written lambda0 < nu lambda1, so that a
/// degenerate lambda1 = 0 fails).
bool condition_holds(const Vec3& x, const Vec3& n_x, const std::vector<Vec3>& positions,
                     const std::vector<Vec3>& normals, const std::vector<detail::Neighbour>& nb,
                     Scalar tau, Scalar nu) {
  Scalar min_agreement = 1;
  for (const detail::Neighbour& m : nb) {
    min_agreement = std::min(min_agreement, normals[m.index].dot(n_x));
  }
  if (min_agreement > tau) return true;
  const detail::CovarianceFit fit = detail::weighted_covariance_fit(
      x, positions, nb.data(), nb.size(), kSupportFraction, /*with_normal=*/false);
  return fit.lambda0 < nu * fit.lambda1;
}

/// A monotone stand-in for the angle of (x, y) in [0, 2 pi): the "diamond angle" in [0, 4).
inline Scalar diamond_angle(Scalar x, Scalar y) {
  const Scalar t = y / (std::abs(x) + std::abs(y));
  if (x >= 0) return y >= 0 ? t : 4 + t;
  return 2 - t;
}

/// diamond_angle(cos(2 pi / 3), sin(2 pi / 3)) = 2 - sin / (|cos| + sin), rounded down.
constexpr Scalar kTwoThirdsPiKey = Scalar(1.3660254037844);

/// The outward direction of a centroid on the boundary of the sampled surface, or zero: the
/// bisector of the largest angular gap of its neighbourhood nb (itself excluded) around x in the
/// plane normal to n_x, when that gap exceeds the angle whose (cos, sin) has the diamond angle
/// min_gap_key. `fan` is scratch. No trigonometry: the neighbours are sorted by diamond angle and
/// the gaps compared by the diamond angle of their (cos, sin), both monotone in the true angle.
Vec3 boundary_direction(const Vec3& x, const Vec3& n_x, const std::vector<Vec3>& positions,
                        const std::vector<detail::Neighbour>& nb, Scalar min_gap_key,
                        std::vector<std::array<Scalar, 3>>& fan) {
  Vec3 u, v;
  detail::tangent_basis(n_x, u, v);
  const Scalar reach2 = nb.empty() ? 0 : nb.back().d2;
  // Most centroids are inside the surface: a neighbour in each of the six 60-degree sectors
  // around x bounds every gap below 2 pi / 3, with no sorting.
  if (min_gap_key >= kTwoThirdsPiKey) {
    constexpr Scalar kSqrt3 = Scalar(1.7320508075688772);
    unsigned sectors = 0;
    for (const detail::Neighbour& m : nb) {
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
  for (const detail::Neighbour& m : nb) {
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

/// Scratch of input_holds, one per thread.
struct InputScratch {
  std::vector<std::pair<Scalar, Index>> candidates;  // (d2, input id), then sorted
  std::vector<Vec3> positions;
  std::vector<Vec3> normals;
  std::vector<detail::Neighbour> nb;
};

/// The test on the input around cluster c (see ClusteringOptions::refine_only_where_input_holds):
/// at the member nearest the centroid (lowest id on ties), over its k nearest input points (by
/// distance, then id) among the members of the clusters in nb, c's neighbourhood among the
/// centroids. Those clusters cover a much larger region than the member's own k-neighbourhood,
/// so this is the input's k-neighbourhood but for pathological samplings, at no kd-tree cost.
bool input_holds(const std::vector<Item>& items, const Normals& normals,
                 const std::vector<Range>& clusters, Range own, const Vec3& centroid,
                 const std::vector<detail::Neighbour>& nb, std::size_t k, Scalar tau, Scalar nu,
                 InputScratch& s) {
  std::size_t rep = own.begin;
  Scalar best = (items[rep].p - centroid).squaredNorm();
  for (std::size_t i = own.begin + 1; i < own.end; ++i) {
    const Scalar d2 = (items[i].p - centroid).squaredNorm();
    if (d2 < best || (d2 == best && items[i].id < items[rep].id)) {
      best = d2;
      rep = i;
    }
  }
  const Vec3 x = items[rep].p;
  // Candidate slots index items; sorted by (d2, id) like a KnnIndex query on the input.
  s.candidates.clear();
  for (const detail::Neighbour& m : nb) {
    const Range r = clusters[m.index];
    for (std::size_t i = r.begin; i < r.end; ++i) {
      s.candidates.emplace_back((items[i].p - x).squaredNorm(), Index(i));
    }
  }
  const auto by_distance_then_id = [&](const std::pair<Scalar, Index>& a,
                                       const std::pair<Scalar, Index>& b) {
    return a.first < b.first || (a.first == b.first && items[a.second].id < items[b.second].id);
  };
  const std::size_t kk = std::min({k, s.candidates.size(), detail::kMaxNeighbours});
  std::partial_sort(s.candidates.begin(), s.candidates.begin() + std::ptrdiff_t(kk),
                    s.candidates.end(), by_distance_then_id);
  s.positions.resize(kk);
  s.normals.resize(kk);
  s.nb.resize(kk);
  for (std::size_t j = 0; j < kk; ++j) {
    const Item& it = items[s.candidates[j].second];
    s.positions[j] = it.p;
    s.normals[j] = normals[it.id];
    s.nb[j] = {s.candidates[j].first, Index(j)};
  }
  return condition_holds(x, normals[items[rep].id], s.positions, s.normals, s.nb, tau, nu);
}

/// The untagged centroids j that some tagged (about to split) cluster s reaches:
/// |c_j - c_s| <= R_j + r_s (see the refinement comment in cluster_downsample). Found from the
/// split clusters, by radius queries of r_s + R_cap around c_s in the current centroid trees, for
/// every j with R_j <= R_cap (the 99th percentile); the few j beyond it query a tree of the split
/// centres themselves. Both directions test the same inequality, so the set is exact.
std::vector<char> near_split_clusters(const std::vector<char>& tagged,
                                      const std::vector<Centroid>& info,
                                      const std::vector<Scalar>& knn_radius,
                                      const std::vector<Vec3>& positions, const KnnIndex& base,
                                      const std::vector<Index>& base_to_current,
                                      const KnnIndex& extra,
                                      const std::vector<Index>& extra_to_current) {
  constexpr Index kNone = ~Index(0);
  constexpr Scalar kSlack = 1 + 1e-9;
  constexpr std::size_t kCapSample = 8192;
  const std::size_t m = tagged.size();
  std::vector<char> near(m, 0);
  std::vector<Index> split_ids;
  Scalar max_split_radius = 0;
  for (std::size_t c = 0; c < m; ++c) {
    if (!tagged[c]) continue;
    split_ids.push_back(Index(c));
    max_split_radius = std::max(max_split_radius, info[c].radius);
  }
  if (split_ids.empty()) return near;
  // The cap only shares the work between the two searches below (each is exact for its j), so
  // the 99th percentile of a strided sample serves: a copy and selection over all m centroids
  // ran serially, a few ms per round.
  const std::size_t stride = std::max<std::size_t>(1, m / kCapSample);
  std::vector<Scalar> radii;
  radii.reserve(m / stride + 1);
  for (std::size_t j = 0; j < m; j += stride) radii.push_back(knn_radius[j]);
  const std::size_t q = std::min(radii.size() - 1, radii.size() * 99 / 100);
  std::nth_element(radii.begin(), radii.begin() + std::ptrdiff_t(q), radii.end());
  const Scalar cap = radii[q];
  const auto reaches = [&](std::size_t j, Index s, Scalar d2) {
    return !tagged[j] && std::sqrt(d2) <= (knn_radius[j] + info[s].radius) * kSlack;
  };
  // From the split clusters, for j with R_j <= cap. Per-thread hits, merged after.
  std::vector<std::vector<Index>> hits;
#pragma omp parallel
  {
#pragma omp single
    hits.resize(std::size_t(omp_get_num_threads()));
    std::vector<Index>& mine = hits[std::size_t(omp_get_thread_num())];
    std::vector<Index> idx;
    std::vector<Scalar> d2;
#pragma omp for schedule(dynamic, 64)
    for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(split_ids.size()); ++t) {
      const Index s = split_ids[std::size_t(t)];
      const Scalar reach = (cap + info[s].radius) * kSlack + 1e-300;
      base.radius_unordered(info[s].p, reach, idx, d2);
      for (std::size_t h = 0; h < idx.size(); ++h) {
        const Index j = base_to_current[idx[h]];
        if (j != kNone && knn_radius[j] <= cap &&
            reaches(j, s, (positions[j] - info[s].p).squaredNorm())) {
          mine.push_back(j);
        }
      }
      if (extra.size() == 0) continue;
      extra.radius_unordered(info[s].p, reach, idx, d2);
      for (std::size_t h = 0; h < idx.size(); ++h) {
        const Index j = extra_to_current[idx[h]];
        if (knn_radius[j] <= cap && reaches(j, s, (positions[j] - info[s].p).squaredNorm())) {
          mine.push_back(j);
        }
      }
    }
  }
  for (const auto& list : hits) {
    for (const Index j : list) near[j] = 1;
  }
  // From the centroids with a neighbourhood wider than the cap.
  std::vector<Vec3> split_centres(split_ids.size());
  for (std::size_t t = 0; t < split_ids.size(); ++t) split_centres[t] = info[split_ids[t]].p;
  const KnnIndex split_index(split_centres);
#pragma omp parallel
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
#pragma omp for schedule(dynamic, 256)
    for (std::ptrdiff_t sj = 0; sj < std::ptrdiff_t(m); ++sj) {
      const auto j = std::size_t(sj);
      if (tagged[j] || !(knn_radius[j] > cap)) continue;
      split_index.radius_unordered(positions[j],
                                   (knn_radius[j] + max_split_radius) * kSlack + 1e-300, idx, d2);
      for (std::size_t h = 0; h < idx.size(); ++h) {
        if (reaches(j, split_ids[idx[h]], (positions[j] - split_centres[idx[h]]).squaredNorm())) {
          near[j] = 1;
          break;
        }
      }
    }
  }
  return near;
}

}  // namespace

bool neighbourhood_condition_holds(const PointSet& centroids, Index i, std::size_t k,
                                   Scalar normal_agreement, Scalar flatness) {
  if (i >= centroids.size()) {
    throw InvalidInput("neighbourhood_condition_holds: index " + std::to_string(i) +
                       " out of range of " + std::to_string(centroids.size()) + " centroids");
  }
  if (centroids.normals.size() != centroids.size()) {
    throw InvalidInput("neighbourhood_condition_holds: the centroids need normals");
  }
  // Brute force (this entry point is for tests): the k nearest by (distance, index), as KnnIndex.
  const Vec3& x = centroids.positions[i];
  std::vector<detail::Neighbour> all(centroids.size());
  for (std::size_t j = 0; j < centroids.size(); ++j) {
    all[j] = {(centroids.positions[j] - x).squaredNorm(), Index(j)};
  }
  const std::size_t kk =
      std::min({std::max<std::size_t>(k, 1), all.size(), detail::kMaxNeighbours});
  std::partial_sort(all.begin(), all.begin() + std::ptrdiff_t(kk), all.end());
  all.resize(kk);
  return condition_holds(x, centroids.normals[i], centroids.positions, centroids.normals, all,
                         normal_agreement, flatness);
}

ClusteringResult cluster_downsample(const PointSet& points, const ClusteringOptions& options) {
  if (points.empty()) throw InvalidInput("cluster_downsample: the point set is empty");
  if (points.normals.size() != points.size()) {
    throw InvalidInput("cluster_downsample: the point set needs one normal per point");
  }
  validate_point_set(points, 1, "cluster_downsample input");
  if (options.max_cluster_size < 1) {
    throw InvalidInput("cluster_downsample: max_cluster_size must be at least 1");
  }
  const std::size_t n = points.size();
  std::vector<Item> items(n);
#pragma omp parallel for schedule(static)
  for (std::ptrdiff_t i = 0; i < std::ptrdiff_t(n); ++i) {
    items[std::size_t(i)] = Item(points.positions[std::size_t(i)], Index(i));
  }
  const Normals& normals = points.normals;
  std::vector<Range> clusters = hierarchical_clustering(items, normals, options);

  ClusteringResult result;
  std::vector<Centroid> info(clusters.size());
#pragma omp parallel for schedule(dynamic, 2048)
  for (std::ptrdiff_t c = 0; c < std::ptrdiff_t(clusters.size()); ++c) {
    info[std::size_t(c)] = centroid_of(items, normals, clusters[std::size_t(c)]);
  }

  // Refinement (Section 4.1). Round 0 checks every centroid. Later rounds recheck only the
  // centroids whose neighbourhood can have changed: the new ones, and an old c_j only if some
  // split cluster s had |c_j - c_s| <= R_j + r_s (R_j: distance to its k-th neighbour, r_s: the
  // radius of s, which bounds how far the new centroids of s lie from c_s). Any other c_j keeps
  // exactly its neighbours, so its result cannot change: the loop ends in the same state as
  // rechecking everything every round.
  const std::size_t k = std::max<std::size_t>(1, options.k);
  std::vector<char> dirty(clusters.size(), 1);
  std::vector<char> fails(clusters.size(), 0);
  std::vector<char> input_fails(clusters.size(), 0);
  std::vector<Scalar> knn_radius(clusters.size(), 0);
  // Outward direction of the centroids on the sampled surface's boundary (zero inside), from the
  // neighbourhood of the round that last checked them: the others keep their neighbours.
  const bool boundaries = options.boundary_gap > 0;
  std::vector<Vec3> outward(boundaries ? clusters.size() : 0, Vec3::Zero());
  const Scalar boundary_gap = std::min(options.boundary_gap, Scalar(6.283185307179586));
  const Scalar gap_key = diamond_angle(std::cos(boundary_gap), std::sin(boundary_gap)) +
                         (boundary_gap >= Scalar(6.283185307179586) ? 4 : 0);
  PointSet centroids;
  // The test of Section 4.1 at centroid c over its sorted neighbourhood nb, and where it fails,
  // the test on the input (refine_only_where_input_holds). Refinement and the recheck after the
  // boundary moves both run it.
  const auto evaluate = [&](std::size_t c, const std::vector<detail::Neighbour>& nb,
                            InputScratch& scratch) {
    fails[c] = !condition_holds(centroids.positions[c], centroids.normals[c], centroids.positions,
                                centroids.normals, nb, options.normal_agreement, options.flatness);
    input_fails[c] = fails[c] && clusters[c].size() > 1 && options.refine_only_where_input_holds &&
                     !input_holds(items, normals, clusters, clusters[c], centroids.positions[c], nb,
                                  k, options.normal_agreement, options.flatness, scratch);
  };
  // Whether refinement would split c: it fails both tests and is not a singleton (the paper's
  // |C_i| = 1 exception).
  const auto splittable = [&](std::size_t c) {
    return fails[c] && clusters[c].size() > 1 && !input_fails[c];
  };
  // kNN among the current centroids without rebuilding a kd-tree over all of them every round:
  // a base tree (of round 0, or of the last round that rebuilt it; its split entries are skipped)
  // plus a small tree over the centroids created since, merged by (distance, current index).
  constexpr Index kNone = ~Index(0);
  std::vector<Vec3> base_positions;
  std::unique_ptr<KnnIndex> base;
  std::vector<Index> base_of(clusters.size());  // base tree entry of a cluster, or kNone
  for (std::size_t c = 0; c < clusters.size(); ++c) base_of[c] = Index(c);
  std::vector<Index> base_to_current;
  std::vector<Vec3> extra_positions;
  std::vector<Index> extra_to_current;
  RoundArrays next;
  for (int round = 0;; ++round) {
    const std::size_t m = clusters.size();
    centroids.positions.resize(m);
    centroids.normals.resize(m);
#pragma omp parallel for schedule(static)
    for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
      centroids.positions[std::size_t(sc)] = info[std::size_t(sc)].p;
      centroids.normals[std::size_t(sc)] = info[std::size_t(sc)].n;
    }
    // A dirty centroid costs a (k + 8)-query of the base tree plus a k-query of the extra one
    // once the base has dead entries, against one k-query of a fresh tree: about 0.9 us more on
    // 10^5+ centroids. A new base over all current centroids costs about 55 ns per centroid
    // (the parallel build), so it pays once more than about 1/16 of them are dirty; rebuilding
    // from 1/24 up measured 1-6 % faster per clustering of happy-1m than from 1/4 (the results
    // are exact either way).
    std::size_t dirty_count = 0;
    for (const char d : dirty) dirty_count += d != 0;
    if (round == 0 || kRebuildDirtyFraction * dirty_count > m) {
      base_positions = centroids.positions;
      base = std::make_unique<KnnIndex>(base_positions);
      for (std::size_t c = 0; c < m; ++c) base_of[c] = Index(c);
    }
    base_to_current.assign(base_positions.size(), kNone);
    extra_positions.clear();
    extra_to_current.clear();
    for (std::size_t c = 0; c < m; ++c) {
      if (base_of[c] != kNone) {
        base_to_current[base_of[c]] = Index(c);
      } else {
        extra_positions.push_back(centroids.positions[c]);
        extra_to_current.push_back(Index(c));
      }
    }
    const KnnIndex extra(extra_positions);
    const std::size_t dead = base_positions.size() - (m - extra_positions.size());
    const auto neighbours = [&](const Vec3& x, std::vector<Index>& idx, std::vector<Scalar>& d2,
                                std::vector<detail::Neighbour>& nb) {
      nb.clear();
      // Enough entries of the base tree to hold k live ones: any live entry among the true k
      // nearest is then among them.
      for (std::size_t want = dead == 0 ? k : k + 8;; want *= 2) {
        base->knn(x, want, idx, d2);
        std::size_t live = 0;
        for (const Index a : idx) live += base_to_current[a] != kNone;
        if (live >= k || idx.size() >= base_positions.size()) break;
      }
      for (const Index a : idx) {
        const Index c = base_to_current[a];
        if (c != kNone) nb.push_back({(centroids.positions[c] - x).squaredNorm(), c});
      }
      if (!extra_positions.empty()) {
        extra.knn(x, k, idx, d2);
        for (const Index e : idx) {
          const Index c = extra_to_current[e];
          nb.push_back({(centroids.positions[c] - x).squaredNorm(), c});
        }
      }
      const std::size_t kk = std::min({k, nb.size(), detail::kMaxNeighbours});
      std::partial_sort(nb.begin(), nb.begin() + std::ptrdiff_t(kk), nb.end());
      nb.resize(kk);
    };
#pragma omp parallel
    {
      std::vector<Index> idx;
      std::vector<Scalar> d2;
      std::vector<detail::Neighbour> nb;
      std::vector<std::array<Scalar, 3>> fan;
      InputScratch scratch;
#pragma omp for schedule(dynamic, 256)
      for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
        const auto c = std::size_t(sc);
        if (!dirty[c]) continue;
        neighbours(centroids.positions[c], idx, d2, nb);
        knn_radius[c] = std::sqrt(nb.back().d2);
        if (boundaries) {
          // Only where the neighbourhood is a clean patch (every normal within acos(tau) of the
          // centroid's): in noise thicker than the spacing a gap in the fan means little.
          bool clean = true;
          for (const detail::Neighbour& j : nb) {
            clean = clean &&
                    centroids.normals[j.index].dot(centroids.normals[c]) > options.normal_agreement;
          }
          outward[c] = clean ? boundary_direction(centroids.positions[c], centroids.normals[c],
                                                  centroids.positions, nb, gap_key, fan)
                             : Vec3::Zero();
        }
        evaluate(c, nb, scratch);
      }
    }
    std::vector<char> tagged(m, 0);
    std::size_t tag_count = 0;
    for (std::size_t c = 0; c < m; ++c) {
      tagged[c] = splittable(c);
      tag_count += tagged[c];
    }
    if (tag_count == 0 || round >= options.max_refinement_rounds) break;
    if (options.max_centroids > 0 && m + tag_count > options.max_centroids) {
      // The budget: split an evenly spread share of the tagged clusters (the j-th of them when
      // floor(j room / tags) steps), so that no part of the shape takes all of it; the rest stay
      // failing, counted in failing_after_refinement. The next round only rechecks.
      result.refinement_budget_reached = true;
      const std::size_t room = options.max_centroids > m ? options.max_centroids - m : 0;
      if (room == 0) break;
      std::size_t j = 0, kept = 0;
      for (std::size_t c = 0; c < m; ++c) {
        if (!tagged[c]) continue;
        const bool keep = (j + 1) * room / tag_count != j * room / tag_count;
        tagged[c] = keep;
        kept += keep;
        ++j;
      }
      tag_count = kept;
    }

    // Split every tagged cluster once, in place in the cluster order: cluster c moves to slot
    // slot[c] of the next round (two slots when it splits). The slots come from one serial scan;
    // the arrays are filled in parallel (this bookkeeping ran serially before, 0.16 s per
    // clustering of happy-1m).
    std::vector<Index> tagged_ids;
    tagged_ids.reserve(tag_count);
    std::vector<std::size_t> slot(m);
    for (std::size_t c = 0, at = 0; c < m; ++c) {
      slot[c] = at;
      at += tagged[c] ? 2 : 1;
      if (tagged[c]) tagged_ids.push_back(Index(c));
    }
    std::vector<std::pair<Range, Range>> halves(tag_count);
#pragma omp parallel for schedule(dynamic, 64)
    for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(tag_count); ++t) {
      halves[std::size_t(t)] =
          split_cluster(items, normals, clusters[tagged_ids[std::size_t(t)]], options);
    }
    const std::vector<char> near_split =
        near_split_clusters(tagged, info, knn_radius, centroids.positions, *base, base_to_current,
                            extra, extra_to_current);
    // The next round's arrays reuse the buffers of the round before (swapped below): every slot is
    // written by the loop, and fresh allocations of this size would cost a serial zero-fill and
    // page faults each round (0.15-0.25 s per clustering of happy-1m, whatever the thread count).
    const std::size_t next_m = m + tag_count;
    next.resize(next_m, boundaries);
    std::vector<Range>& next_clusters = next.clusters;
    std::vector<Centroid>& next_info = next.info;
    std::vector<char>& next_dirty = next.dirty;
    std::vector<char>& next_fails = next.fails;
    std::vector<char>& next_input_fails = next.input_fails;
    std::vector<Index>& next_base_of = next.base_of;
    std::vector<Scalar>& next_radius = next.radius;
    std::vector<Vec3>& next_outward = next.outward;
#pragma omp parallel for schedule(dynamic, 1024)
    for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
      const auto c = std::size_t(sc);
      const std::size_t at = slot[c];
      if (!tagged[c]) {
        next_clusters[at] = clusters[c];
        next_info[at] = info[c];
        next_dirty[at] = near_split[c];
        next_fails[at] = fails[c];
        next_input_fails[at] = input_fails[c];
        next_radius[at] = knn_radius[c];
        if (boundaries) next_outward[at] = outward[c];
        next_base_of[at] = base_of[c];
        continue;
      }
      const auto& pair = halves[at - c];  // at - c = the tagged clusters before c
      std::size_t h = at;
      for (const Range& half : {pair.first, pair.second}) {
        next_clusters[h] = half;
        next_info[h] = centroid_of(items, normals, half);
        next_dirty[h] = 1;
        next_fails[h] = 0;
        next_input_fails[h] = 0;
        next_radius[h] = 0;
        if (boundaries) next_outward[h] = Vec3::Zero();
        next_base_of[h] = kNone;
        ++h;
      }
    }
    result.clusters_split_by_refinement += tag_count;
    result.refinement_rounds = round + 1;
    clusters.swap(next_clusters);
    info.swap(next_info);
    dirty.swap(next_dirty);
    fails.swap(next_fails);
    input_fails.swap(next_input_fails);
    base_of.swap(next_base_of);
    knn_radius.swap(next_radius);
    outward.swap(next_outward);
  }

  if (boundaries) {
    // A boundary cluster is represented at its outermost extent: the centroid moved along the
    // outward direction b, in its tangent plane, by max over members of (p_i - c) . b. With plain
    // centroids the coarse level ends about half a cluster inside the finer one's boundary, and
    // every finer point beyond it has its r outside T (Section 4.2.3).
    const std::size_t m = clusters.size();
    std::vector<char> moved(m, 0);
    // What refinement left splittable (its budget or its rounds ran out) is no move's doing.
    std::vector<char> settled(m, 0);
    for (std::size_t c = 0; c < m; ++c) settled[c] = !splittable(c);
#pragma omp parallel for schedule(dynamic, 2048)
    for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
      const auto c = std::size_t(sc);
      const Vec3& b = outward[c];
      // A centroid that fails the test (noise thicker than the spacing, where a gap in the fan
      // means little) keeps its place: moving it would only unsettle its neighbours.
      if (b.isZero() || clusters[c].size() < 2 || fails[c]) continue;
      Scalar reach = 0;
      for (std::size_t i = clusters[c].begin; i < clusters[c].end; ++i) {
        reach = std::max(reach, (items[i].p - info[c].p).dot(b));
      }
      centroids.positions[c] = info[c].p + reach * b;
      moved[c] = reach > 0;
    }
    // The moves must keep what refinement established: every centroid passes the test of
    // Section 4.1, is a singleton, or sits where the input fails it too. Only the centroids whose
    // neighbourhood a move can have changed are rechecked (found as near_split_clusters finds
    // those a split can reach, a move of d acting like a split cluster of radius d); around one
    // that now breaks this, the moves are undone, and the check repeats around the undone ones
    // until none breaks it (undoing every move gives back refinement's own final state).
    std::vector<Vec3> unmoved(m);
    std::vector<Centroid> reach_of(m);
    for (std::size_t c = 0; c < m; ++c) {
      unmoved[c] = info[c].p;
      reach_of[c] = {info[c].p, info[c].n, (centroids.positions[c] - info[c].p).norm()};
    }
    const KnnIndex unmoved_index(unmoved);
    const std::vector<Vec3> no_positions;
    const KnnIndex no_index(no_positions);
    std::vector<Index> identity(m);
    for (std::size_t c = 0; c < m; ++c) identity[c] = Index(c);
    Scalar max_move = 0;
    for (std::size_t c = 0; c < m; ++c) max_move = std::max(max_move, reach_of[c].radius);
    std::vector<char> changed = moved;
    std::vector<char> bad(m, 0);
    std::vector<Scalar> radius_now = knn_radius;
    for (int pass = 0; pass < 8; ++pass) {
      std::vector<char> check = near_split_clusters(changed, reach_of, radius_now, unmoved,
                                                    unmoved_index, identity, no_index, {});
      for (std::size_t c = 0; c < m; ++c) check[c] |= changed[c] | moved[c];
      const KnnIndex final_index(centroids.positions);
      std::size_t bad_count = 0;
#pragma omp parallel reduction(+ : bad_count)
      {
        std::vector<Index> idx;
        std::vector<Scalar> d2;
        std::vector<detail::Neighbour> nb;
        InputScratch scratch;
#pragma omp for schedule(dynamic, 256)
        for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
          const auto c = std::size_t(sc);
          bad[c] = 0;
          if (!check[c]) continue;
          // Distances recomputed and sorted as refinement's neighbourhoods are (the covariance
          // weights read them).
          detail::gather_neighbours(final_index, centroids.positions[c], k, idx, d2, nb);
          radius_now[c] = std::sqrt(nb.back().d2);
          evaluate(c, nb, scratch);
          bad[c] = settled[c] && splittable(c);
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
        const Vec3 x = centroids.positions[c];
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
          centroids.positions[j] = info[j].p;
          moved[j] = 0;
          changed[j] = 1;
          ++undone;
        }
      }
      if (undone == 0) break;  // refinement itself stopped at max_refinement_rounds
    }
    result.boundary_centroids =
        static_cast<std::size_t>(std::count(moved.begin(), moved.end(), char(1)));
  }
  result.failing_after_refinement =
      static_cast<std::size_t>(std::count(fails.begin(), fails.end(), char(1)));
  result.failing_in_input =
      static_cast<std::size_t>(std::count(input_fails.begin(), input_fails.end(), char(1)));
  result.centroids = std::move(centroids);
  result.cluster_of.resize(n);
#pragma omp parallel for schedule(dynamic, 2048)
  for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(clusters.size()); ++sc) {
    const auto c = std::size_t(sc);
    for (std::size_t i = clusters[c].begin; i < clusters[c].end; ++i) {
      result.cluster_of[items[i].id] = Index(c);
    }
  }
  return result;
}

}  // namespace mps
