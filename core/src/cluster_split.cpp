// Lambda's first step (Section 4.1): hierarchical clustering after Pauly, Gross, Kobbelt (2002).
// A cluster larger than ClusteringOptions::max_cluster_size is split by the plane through its
// centroid normal to its largest covariance eigenvector, recursively.
//
// Beyond the paper (ClusteringOptions::split_incoherent): a small cluster whose normals cannot be
// averaged (a member's normal opposes their mean: two facing sheets, Figure 2a) is split by its
// normals whatever its size.

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <utility>
#include <vector>

#include "clustering_internal.h"
#include "mps/error.h"

namespace mps::detail {
namespace {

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
/// 2a). Milder disagreement (a crease) is left to refinement.
bool normals_coherent(const ClusterItem* first, const ClusterItem* last,
                      const std::vector<Vec3>& normals) {
  Vec3 sum = Vec3::Zero();
  for (const ClusterItem* it = first; it != last; ++it) sum += normals[it->id];
  const Scalar len = sum.norm();
  if (!(len > 0)) return false;
  const Vec3 mean = sum / len;
  for (const ClusterItem* it = first; it != last; ++it) {
    if (!(normals[it->id].dot(mean) > 0)) return false;
  }
  return true;
}

bool incoherent(const ClusterItems& items, const std::vector<Vec3>& normals, ClusterRange r,
                const ClusteringOptions& o) {
  return o.split_incoherent &&
         !normals_coherent(items.data() + r.begin, items.data() + r.end, normals);
}

/// Splits items[r) in two and returns the first index of the second half. Spatially by the plane
/// through the centroid normal to the largest covariance eigenvector (Pauly et al. 2002), or,
/// when `by_normals`, by the plane through the mean normal normal to the normals' principal axis
/// (separating the two sheets or the two sides of a crease). Falls back to halving by rank along
/// the axis when the plane leaves one side empty (duplicates), so every split makes progress.
std::size_t split(ClusterItems& items, const std::vector<Vec3>& normals, ClusterRange r,
                  bool by_normals) {
  ClusterItem* first = items.data() + r.begin;
  ClusterItem* last = items.data() + r.end;
  const auto key_of = [by_normals, &normals](const ClusterItem& it) -> const Vec3& {
    return by_normals ? normals[it.id] : it.p;
  };
  // Sums relative to the first item keep the covariance well conditioned far from the origin.
  const Vec3 origin = key_of(*first);
  Vec3 sum = Vec3::Zero();
  Mat3 sum2 = Mat3::Zero();
  for (const ClusterItem* it = first; it != last; ++it) {
    const Vec3 d = key_of(*it) - origin;
    sum += d;
    sum2.noalias() += d * d.transpose();
  }
  const Scalar count = Scalar(r.size());
  const Vec3 mean = sum / count;
  const Mat3 cov = sum2 / count - mean * mean.transpose();
  const Vec3 axis = principal_axis(cov);
  const Vec3 center = origin + mean;
  ClusterItem* mid = std::partition(
      first, last, [&](const ClusterItem& it) { return (key_of(it) - center).dot(axis) < 0; });
  if (mid == first || mid == last) {
    mid = first + r.size() / 2;
    std::nth_element(first, mid, last, [&](const ClusterItem& a, const ClusterItem& b) {
      const Scalar ka = (key_of(a) - center).dot(axis);
      const Scalar kb = (key_of(b) - center).dot(axis);
      return ka < kb || (ka == kb && a.id < b.id);
    });
  }
  return r.begin + std::size_t(mid - first);
}

/// Whether a range is a final cluster of the hierarchical phase.
bool is_leaf(const ClusterItems& items, const std::vector<Vec3>& normals, ClusterRange r,
             const ClusteringOptions& o) {
  if (r.size() <= 1) return true;
  if (r.size() > o.max_cluster_size) return false;
  return !incoherent(items, normals, r, o);
}

/// Recursive splitting of one range into leaves, depth first, left half first. Returns the count
/// of splits by normals.
std::size_t cluster_range(ClusterItems& items, const std::vector<Vec3>& normals, ClusterRange root,
                          const ClusteringOptions& o, std::vector<ClusterRange>& out) {
  std::size_t by_normals = 0;
  std::vector<ClusterRange> stack{root};
  while (!stack.empty()) {
    const ClusterRange r = stack.back();
    stack.pop_back();
    if (is_leaf(items, normals, r, o)) {
      out.push_back(r);
      continue;
    }
    const ClusterSplit s = split_cluster(items, normals, r, o);
    by_normals += s.by_normals;
    stack.push_back(s.second);
    stack.push_back(s.first);
  }
  return by_normals;
}

}  // namespace

ClusterSplit split_cluster(ClusterItems& items, const std::vector<Vec3>& normals, ClusterRange r,
                           const ClusteringOptions& options) {
  const bool by_normals =
      r.size() <= options.max_cluster_size && incoherent(items, normals, r, options);
  const std::size_t mid = split(items, normals, r, by_normals);
  return {ClusterRange{r.begin, mid}, ClusterRange{mid, r.end}, by_normals};
}

/// The items reordered cell by cell of the grid of side `cell` (cells in the order of their
/// integer coordinates, z, y, x; each cell's items in their order before), and the cells' ranges.
std::vector<ClusterRange> grid_cells(ClusterItems& items, Scalar cell) {
  using Key = std::array<std::int64_t, 3>;
  std::vector<std::pair<Key, std::size_t>> keyed(items.size());
  for (std::size_t i = 0; i < items.size(); ++i) {
    const Vec3 c = (items[i].p / cell).array().floor();
    if (!(c.cwiseAbs().maxCoeff() < Scalar(1e15))) {
      throw InvalidInput("clustering: grid_cell is too small for the points' coordinates");
    }
    keyed[i] = {Key{std::int64_t(c.z()), std::int64_t(c.y()), std::int64_t(c.x())}, i};
  }
  std::sort(keyed.begin(), keyed.end());  // by cell, then by the order before: stable
  ClusterItems sorted(items.size());
  std::vector<ClusterRange> out;
  for (std::size_t i = 0; i < keyed.size(); ++i) {
    sorted[i] = items[keyed[i].second];
    if (i == 0 || keyed[i].first != keyed[i - 1].first) out.push_back(ClusterRange{i, i});
    out.back().end = i + 1;
  }
  items = std::move(sorted);
  return out;
}

HierarchicalClustering hierarchical_clustering(ClusterItems& items,
                                               const std::vector<Vec3>& normals,
                                               const ClusteringOptions& o) {
  // Split breadth first until there is enough independent work for every thread, then finish
  // each range in parallel; leaves are concatenated in range order. Ranges of more than
  // 4 max_cluster_size points never split by normals, so all of those splits happen below.
  // With a grid, its cells are the first ranges.
  std::vector<ClusterRange> frontier =
      o.grid_cell > 0 && std::isfinite(o.grid_cell) ? grid_cells(items, o.grid_cell)
                                                     : std::vector{ClusterRange{0, items.size()}};
  constexpr std::size_t kTasks = 64;
  for (int depth = 0; depth < 16 && frontier.size() < kTasks; ++depth) {
    // The ranges of one depth are disjoint: split them in parallel, assemble in order.
    std::vector<char> splits(frontier.size(), 0);
    std::vector<ClusterSplit> halves(frontier.size());
#pragma omp parallel for schedule(dynamic, 1)
    for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(frontier.size()); ++t) {
      const ClusterRange r = frontier[std::size_t(t)];
      if (r.size() <= 4 * o.max_cluster_size || is_leaf(items, normals, r, o)) continue;
      halves[std::size_t(t)] = split_cluster(items, normals, r, o);
      splits[std::size_t(t)] = 1;
    }
    std::vector<ClusterRange> next;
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
  std::vector<std::vector<ClusterRange>> parts(frontier.size());
  std::vector<std::size_t> by_normals(frontier.size(), 0);
#pragma omp parallel for schedule(dynamic, 1)
  for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(frontier.size()); ++t) {
    by_normals[std::size_t(t)] =
        cluster_range(items, normals, frontier[std::size_t(t)], o, parts[std::size_t(t)]);
  }
  HierarchicalClustering result;
  for (std::size_t t = 0; t < parts.size(); ++t) {
    result.clusters.insert(result.clusters.end(), parts[t].begin(), parts[t].end());
    result.incoherent_splits += by_normals[t];
  }
  return result;
}

Centroid centroid_of(const ClusterItems& items, const std::vector<Vec3>& normals, ClusterRange r) {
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

}  // namespace mps::detail
