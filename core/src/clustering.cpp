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
#include <cmath>
#include <cstddef>
#include <string>
#include <utility>
#include <vector>

#include "mps/error.h"
#include "mps/knn.h"
#include "weighted_covariance.h"

namespace mps {
namespace {

/// The MLS kernel width of the refinement test's covariance (Eq. 1, h = R / 3).
constexpr Scalar kSupportFraction = Scalar(1) / 3;

struct Item {
  Vec3 p;
  Vec3 n;
  Index id;
};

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

/// Whether the normals of a small cluster agree: min_i n_i . n_mean > tau (the same tolerance as
/// the neighbourhood test). A cluster whose normals disagree straddles two sheets or a crease; its
/// normalized average normal would be meaningless (zero for two facing sheets), so it is split
/// whatever its size.
bool normals_coherent(const Item* first, const Item* last, Scalar tau) {
  Vec3 sum = Vec3::Zero();
  for (const Item* it = first; it != last; ++it) sum += it->n;
  const Scalar len = sum.norm();
  if (!(len > 0)) return false;
  const Vec3 mean = sum / len;
  for (const Item* it = first; it != last; ++it) {
    if (!(it->n.dot(mean) > tau)) return false;
  }
  return true;
}

/// Splits items[r) in two and returns the first index of the second half. Spatially by the plane
/// through the centroid normal to the largest covariance eigenvector (Pauly et al. 2002), or,
/// when `by_normals`, by the plane through the mean normal normal to the normals' principal axis
/// (separating the two sheets or the two sides of a crease). Falls back to halving by rank along
/// the axis when the plane leaves one side empty (duplicates), so every split makes progress.
std::size_t split(std::vector<Item>& items, Range r, bool by_normals) {
  Item* first = items.data() + r.begin;
  Item* last = items.data() + r.end;
  const auto key_of = [by_normals](const Item& it) -> const Vec3& {
    return by_normals ? it.n : it.p;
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
  Item* mid = std::partition(first, last, [&](const Item& it) {
    return (key_of(it) - center).dot(axis) < 0;
  });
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
bool is_leaf(const std::vector<Item>& items, Range r, const ClusteringOptions& o) {
  if (r.size() <= 1) return true;
  if (r.size() > o.max_cluster_size) return false;
  return normals_coherent(items.data() + r.begin, items.data() + r.end, o.normal_agreement);
}

/// One binary split of a range, spatial unless its normals disagree.
std::pair<Range, Range> split_cluster(std::vector<Item>& items, Range r,
                                      const ClusteringOptions& o) {
  const bool by_normals =
      r.size() <= o.max_cluster_size &&
      !normals_coherent(items.data() + r.begin, items.data() + r.end, o.normal_agreement);
  const std::size_t mid = split(items, r, by_normals);
  return {Range{r.begin, mid}, Range{mid, r.end}};
}

/// Recursive splitting of one range into leaves, depth first, left half first.
void cluster_range(std::vector<Item>& items, Range root, const ClusteringOptions& o,
                   std::vector<Range>& out) {
  std::vector<Range> stack{root};
  while (!stack.empty()) {
    const Range r = stack.back();
    stack.pop_back();
    if (is_leaf(items, r, o)) {
      out.push_back(r);
      continue;
    }
    const auto [left, right] = split_cluster(items, r, o);
    stack.push_back(right);
    stack.push_back(left);
  }
}

std::vector<Range> hierarchical_clustering(std::vector<Item>& items, const ClusteringOptions& o) {
  // Split breadth first until there is enough independent work for every thread, then finish
  // each range in parallel; leaves are concatenated in range order.
  std::vector<Range> frontier{Range{0, items.size()}};
  constexpr std::size_t kTasks = 64;
  for (int depth = 0; depth < 16 && frontier.size() < kTasks; ++depth) {
    std::vector<Range> next;
    bool grew = false;
    for (const Range& r : frontier) {
      if (r.size() <= 4 * o.max_cluster_size || is_leaf(items, r, o)) {
        next.push_back(r);
        continue;
      }
      const auto [left, right] = split_cluster(items, r, o);
      next.push_back(left);
      next.push_back(right);
      grew = true;
    }
    frontier = std::move(next);
    if (!grew) break;
  }
  std::vector<std::vector<Range>> parts(frontier.size());
#pragma omp parallel for schedule(dynamic, 1)
  for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(frontier.size()); ++t) {
    cluster_range(items, frontier[std::size_t(t)], o, parts[std::size_t(t)]);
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

Centroid centroid_of(const std::vector<Item>& items, Range r) {
  Vec3 origin = items[r.begin].p;
  Vec3 sum = Vec3::Zero();
  Vec3 normal = Vec3::Zero();
  for (std::size_t i = r.begin; i < r.end; ++i) {
    sum += items[i].p - origin;
    normal += items[i].n;
  }
  Centroid c;
  c.p = origin + sum / Scalar(r.size());
  const Scalar len = normal.norm();
  c.n = len > 0 ? Vec3(normal / len) : items[r.begin].n;
  c.radius = 0;
  for (std::size_t i = r.begin; i < r.end; ++i) {
    c.radius = std::max(c.radius, (items[i].p - c.p).norm());
  }
  return c;
}

/// The test of Section 4.1 on a sorted neighbourhood of centroid i:
/// min_j n_j . n_i > tau, or lambda0 / lambda1 < nu (written lambda0 < nu lambda1, so that a
/// degenerate lambda1 = 0 fails).
bool condition_holds(const std::vector<Vec3>& positions, const std::vector<Vec3>& normals, Index i,
                     const std::vector<detail::Neighbour>& nb, Scalar tau, Scalar nu) {
  Scalar min_agreement = 1;
  for (const detail::Neighbour& m : nb) {
    min_agreement = std::min(min_agreement, normals[m.index].dot(normals[i]));
  }
  if (min_agreement > tau) return true;
  const detail::CovarianceFit fit = detail::weighted_covariance_fit(
      positions[i], positions, nb.data(), nb.size(), kSupportFraction);
  return fit.lambda0 < nu * fit.lambda1;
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
  const std::size_t kk = std::min({std::max<std::size_t>(k, 1), all.size(), detail::kMaxNeighbours});
  std::partial_sort(all.begin(), all.begin() + std::ptrdiff_t(kk), all.end());
  all.resize(kk);
  return condition_holds(centroids.positions, centroids.normals, i, all, normal_agreement,
                         flatness);
}

ClusteringResult cluster_downsample(const PointSet& points, const ClusteringOptions& options) {
  if (points.empty()) throw InvalidInput("cluster_downsample: the point set is empty");
  if (points.normals.size() != points.size()) {
    throw InvalidInput("cluster_downsample: the point set needs one normal per point");
  }
  if (options.max_cluster_size < 1) {
    throw InvalidInput("cluster_downsample: max_cluster_size must be at least 1");
  }
  const std::size_t n = points.size();
  std::vector<Item> items(n);
#pragma omp parallel for schedule(static)
  for (std::ptrdiff_t i = 0; i < std::ptrdiff_t(n); ++i) {
    items[std::size_t(i)] = {points.positions[std::size_t(i)], points.normals[std::size_t(i)],
                             Index(i)};
  }
  std::vector<Range> clusters = hierarchical_clustering(items, options);

  ClusteringResult result;
  std::vector<Centroid> info(clusters.size());
#pragma omp parallel for schedule(static)
  for (std::ptrdiff_t c = 0; c < std::ptrdiff_t(clusters.size()); ++c) {
    info[std::size_t(c)] = centroid_of(items, clusters[std::size_t(c)]);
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
  std::vector<Scalar> knn_radius(clusters.size(), 0);
  PointSet centroids;
  for (int round = 0;; ++round) {
    const std::size_t m = clusters.size();
    centroids.positions.resize(m);
    centroids.normals.resize(m);
    for (std::size_t c = 0; c < m; ++c) {
      centroids.positions[c] = info[c].p;
      centroids.normals[c] = info[c].n;
    }
    const KnnIndex index(centroids.positions);
#pragma omp parallel
    {
      std::vector<Index> idx;
      std::vector<Scalar> d2;
      std::vector<detail::Neighbour> nb;
#pragma omp for schedule(dynamic, 256)
      for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
        const auto c = std::size_t(sc);
        if (!dirty[c]) continue;
        detail::gather_neighbours(index, centroids.positions[c], k, idx, d2, nb);
        knn_radius[c] = std::sqrt(nb.back().d2);
        fails[c] = !condition_holds(centroids.positions, centroids.normals, Index(c), nb,
                                    options.normal_agreement, options.flatness);
      }
    }
    std::vector<char> tagged(m, 0);
    std::size_t tag_count = 0;
    for (std::size_t c = 0; c < m; ++c) {
      // Single-point clusters cannot split (the paper's |C_i| = 1 exception).
      tagged[c] = fails[c] && clusters[c].size() > 1;
      tag_count += tagged[c];
    }
    if (tag_count == 0 || round >= options.max_refinement_rounds) break;

    // Split every tagged cluster once, in place in the cluster order.
    std::vector<Range> next_clusters;
    std::vector<Centroid> next_info;
    std::vector<char> next_dirty, next_fails;
    std::vector<Scalar> next_radius;
    next_clusters.reserve(m + tag_count);
    next_info.reserve(m + tag_count);
    std::vector<Index> split_ids;
    std::vector<std::pair<Range, Range>> halves(m);
#pragma omp parallel for schedule(dynamic, 64)
    for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
      const auto c = std::size_t(sc);
      if (tagged[c]) halves[c] = split_cluster(items, clusters[c], options);
    }
    for (std::size_t c = 0; c < m; ++c) {
      if (!tagged[c]) {
        next_clusters.push_back(clusters[c]);
        next_info.push_back(info[c]);
        next_dirty.push_back(0);
        next_fails.push_back(fails[c]);
        next_radius.push_back(knn_radius[c]);
        continue;
      }
      split_ids.push_back(Index(c));
      for (const Range& half : {halves[c].first, halves[c].second}) {
        next_clusters.push_back(half);
        next_info.push_back(centroid_of(items, half));
        next_dirty.push_back(1);
        next_fails.push_back(0);
        next_radius.push_back(0);
      }
    }
    // Old centroids near a split cluster are rechecked (see above).
    std::vector<Vec3> split_centres(split_ids.size());
    Scalar max_split_radius = 0;
    for (std::size_t s = 0; s < split_ids.size(); ++s) {
      split_centres[s] = info[split_ids[s]].p;
      max_split_radius = std::max(max_split_radius, info[split_ids[s]].radius);
    }
    const KnnIndex split_index(split_centres);
#pragma omp parallel
    {
      std::vector<Index> idx;
      std::vector<Scalar> d2;
#pragma omp for schedule(dynamic, 256)
      for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(next_clusters.size()); ++sc) {
        const auto c = std::size_t(sc);
        if (next_dirty[c]) continue;
        const Scalar reach = next_radius[c];
        split_index.radius(next_info[c].p, reach + max_split_radius * (1 + 1e-9) + 1e-300, idx,
                           d2);
        for (std::size_t j = 0; j < idx.size(); ++j) {
          const Scalar slack = reach + info[split_ids[idx[j]]].radius;
          if (std::sqrt(d2[j]) <= slack * (1 + 1e-9)) {
            next_dirty[c] = 1;
            break;
          }
        }
      }
    }
    result.clusters_split_by_refinement += split_ids.size();
    result.refinement_rounds = round + 1;
    clusters = std::move(next_clusters);
    info = std::move(next_info);
    dirty = std::move(next_dirty);
    fails = std::move(next_fails);
    knn_radius = std::move(next_radius);
  }

  result.failing_after_refinement =
      static_cast<std::size_t>(std::count(fails.begin(), fails.end(), char(1)));
  result.centroids = std::move(centroids);
  result.cluster_of.assign(n, 0);
  for (std::size_t c = 0; c < clusters.size(); ++c) {
    for (std::size_t i = clusters[c].begin; i < clusters[c].end; ++i) {
      result.cluster_of[items[i].id] = Index(c);
    }
  }
  return result;
}

}  // namespace mps
