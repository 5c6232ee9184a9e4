// Normal estimation: covariance normals (Eq. 1, the MlsSurface kernel) and the consistent
// orientation of Hoppe et al. (1992) along a minimum spanning tree of the kNN graph.

#include "mps/normals.h"

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <cmath>
#include <limits>
#include <numeric>
#include <string>
#include <vector>

#include "mps/error.h"
#include "normals_internal.h"
#include "weighted_covariance.h"

namespace mps {
namespace {

/// The paper's (and MlsOptions') h = R / 3.
constexpr Scalar kSupportFraction = Scalar(1) / 3;

/// The covariance fit's normal at x over its k-neighbourhood (Eq. 1, the MlsSurface kernel), as
/// the eigen solver returns it: not yet oriented nor renormalized.
Vec3 raw_covariance_normal(const KnnIndex& index, const Vec3& x, std::size_t k,
                           std::vector<Index>& scratch_indices, std::vector<Scalar>& scratch_d2,
                           std::vector<detail::Neighbour>& nb) {
  detail::gather_neighbours(index, x, k, scratch_indices, scratch_d2, nb);
  return detail::weighted_covariance_fit(x, index.positions(), nb.data(), nb.size(),
                                         kSupportFraction)
      .normal;
}

/// A raw normal oriented by `reference` (kept when reference is zero), exactly as
/// MlsSurface::frame in covariance mode with that hint.
Vec3 oriented(Vec3 normal, const Vec3& reference) {
  if (reference.dot(normal) < 0) normal = -normal;
  return normal.normalized();
}

/// Undirected kNN graph in compressed rows: the neighbours of i are adj[begin[i] .. begin[i+1]).
struct Graph {
  std::vector<std::size_t> begin;
  std::vector<Index> adj;
};

/// Symmetrizes the directed lists knn[i * stride .. + count[i]) (self excluded): i's row is its
/// own list, then every j that lists i without i listing j, by increasing j. Built in parallel
/// (the reverse edges land through atomic slots, then each row's tail is sorted back into that
/// order): on 10^6 points the random accesses of the membership tests are most of the cost.
Graph symmetric_graph(const std::vector<Index>& knn, const std::vector<std::uint8_t>& count,
                      std::size_t stride) {
  const std::size_t n = count.size();
  const auto sn = static_cast<std::ptrdiff_t>(n);
  const auto has = [&](std::size_t i, Index j) {
    const Index* b = knn.data() + i * stride;
    const Index* e = b + count[i];
    return std::find(b, e, j) != e;
  };
  // reverse[i * stride + e]: i lists j = knn[i * stride + e] and j does not list i.
  std::vector<std::uint8_t> reverse(n * stride, 0);
  std::vector<std::uint32_t> incoming(n, 0);
#pragma omp parallel for schedule(dynamic, 4096)
  for (std::ptrdiff_t si = 0; si < sn; ++si) {
    const auto i = std::size_t(si);
    for (std::size_t e = 0; e < count[i]; ++e) {
      const Index j = knn[i * stride + e];
      if (has(j, Index(i))) continue;
      reverse[i * stride + e] = 1;
#pragma omp atomic
      ++incoming[j];
    }
  }
  Graph g;
  g.begin.assign(n + 1, 0);
  for (std::size_t i = 0; i < n; ++i) g.begin[i + 1] = g.begin[i] + count[i] + incoming[i];
  g.adj.resize(g.begin[n]);
  std::vector<std::uint32_t> filled(n, 0);
#pragma omp parallel for schedule(dynamic, 4096)
  for (std::ptrdiff_t si = 0; si < sn; ++si) {
    const auto i = std::size_t(si);
    for (std::size_t e = 0; e < count[i]; ++e) {
      const Index j = knn[i * stride + e];
      g.adj[g.begin[i] + e] = j;
      if (!reverse[i * stride + e]) continue;
      std::uint32_t slot;
#pragma omp atomic capture
      slot = filled[j]++;
      g.adj[g.begin[j] + count[j] + slot] = Index(i);
    }
  }
#pragma omp parallel for schedule(dynamic, 4096)
  for (std::ptrdiff_t sj = 0; sj < sn; ++sj) {
    const auto j = std::size_t(sj);
    std::sort(g.adj.begin() + std::ptrdiff_t(g.begin[j] + count[j]),
              g.adj.begin() + std::ptrdiff_t(g.begin[j + 1]));
  }
  return g;
}

/// Propagates a consistent orientation over each connected component (Hoppe et al. 1992): Prim's
/// minimum spanning tree with edge cost 1 - |n_i . n_j| visits nearly parallel neighbours first,
/// and each visited normal is flipped to agree with its tree parent.
void orient_components(const std::vector<Vec3>& positions, std::vector<Vec3>& normals,
                       const Graph& g) {
  const std::size_t n = positions.size();
  constexpr Index kUnvisited = ~Index(0);
  std::vector<Index> component(n, kUnvisited);

  // Components by breadth-first search, in order of their lowest index.
  std::vector<Index> order;
  order.reserve(n);
  std::vector<std::size_t> component_begin;
  for (std::size_t s = 0; s < n; ++s) {
    if (component[s] != kUnvisited) continue;
    const Index c = Index(component_begin.size());
    component_begin.push_back(order.size());
    component[s] = c;
    order.push_back(Index(s));
    for (std::size_t head = component_begin.back(); head < order.size(); ++head) {
      const Index u = order[head];
      for (std::size_t e = g.begin[u]; e < g.begin[u + 1]; ++e) {
        const Index v = g.adj[e];
        if (component[v] == kUnvisited) {
          component[v] = c;
          order.push_back(v);
        }
      }
    }
  }
  component_begin.push_back(order.size());

  // Prim with an indexed binary heap of frontier vertices keyed by (cost to the tree, index):
  // each vertex enters and leaves the heap once, several times faster than pushing every edge on
  // 10^6-point scans.
  constexpr Index kNone = ~Index(0);
  std::vector<Scalar> key(n, std::numeric_limits<Scalar>::infinity());
  std::vector<Index> parent(n, kNone);
  std::vector<Index> slot(n, kNone);  // position in the heap, kNone when not in it
  std::vector<char> in_tree(n, 0);
  std::vector<Index> heap;
  const auto less = [&](Index a, Index b) {
    return key[a] < key[b] || (key[a] == key[b] && a < b);
  };
  const auto place = [&](std::size_t at, Index v) {
    heap[at] = v;
    slot[v] = Index(at);
  };
  const auto sift_up = [&](std::size_t at) {
    const Index v = heap[at];
    while (at > 0) {
      const std::size_t up = (at - 1) / 2;
      if (!less(v, heap[up])) break;
      place(at, heap[up]);
      at = up;
    }
    place(at, v);
  };
  const auto sift_down = [&](std::size_t at) {
    const Index v = heap[at];
    const std::size_t size = heap.size();
    for (;;) {
      std::size_t child = 2 * at + 1;
      if (child >= size) break;
      if (child + 1 < size && less(heap[child + 1], heap[child])) ++child;
      if (!less(heap[child], v)) break;
      place(at, heap[child]);
      at = child;
    }
    place(at, v);
  };
  const auto pop = [&]() {
    const Index top = heap.front();
    slot[top] = kNone;
    const Index last = heap.back();
    heap.pop_back();
    if (!heap.empty()) {
      place(0, last);
      sift_down(0);
    }
    return top;
  };
  for (std::size_t c = 0; c + 1 < component_begin.size(); ++c) {
    const auto first = order.begin() + std::ptrdiff_t(component_begin[c]);
    const auto last = order.begin() + std::ptrdiff_t(component_begin[c + 1]);
    // Seed: the highest point (lowest index on ties), its normal turned to +z.
    Index seed = *first;
    for (auto it = first; it != last; ++it) {
      const Index i = *it;
      if (positions[i].z() > positions[seed].z() ||
          (positions[i].z() == positions[seed].z() && i < seed)) {
        seed = i;
      }
    }
    if (normals[seed].z() < 0) normals[seed] = -normals[seed];
    key[seed] = 0;
    heap.push_back(seed);
    slot[seed] = 0;
    while (!heap.empty()) {
      const Index u = pop();
      in_tree[u] = 1;
      // Orientation propagates from the tree parent (Hoppe et al.).
      if (parent[u] != kNone && normals[parent[u]].dot(normals[u]) < 0) normals[u] = -normals[u];
      for (std::size_t e = g.begin[u]; e < g.begin[u + 1]; ++e) {
        const Index v = g.adj[e];
        if (in_tree[v]) continue;
        const Scalar cost = 1 - std::abs(normals[u].dot(normals[v]));
        if (!(cost < key[v])) continue;
        key[v] = cost;
        parent[v] = u;
        if (slot[v] == kNone) {
          heap.push_back(v);
          slot[v] = Index(heap.size() - 1);
        }
        sift_up(slot[v]);
      }
    }

    // Outward on closed shapes: most normals should point away from the component's centroid.
    Vec3 centroid = Vec3::Zero();
    for (auto it = first; it != last; ++it) centroid += positions[*it];
    centroid /= Scalar(last - first);
    std::size_t away = 0;
    for (auto it = first; it != last; ++it) {
      if ((positions[*it] - centroid).dot(normals[*it]) > 0) ++away;
    }
    if (2 * away < std::size_t(last - first)) {
      for (auto it = first; it != last; ++it) normals[*it] = -normals[*it];
    }
  }
}

}  // namespace

std::vector<Vec3> covariance_normals(const std::vector<Vec3>& positions, const KnnIndex& index,
                                     const std::vector<Vec3>& reference, std::size_t k) {
  if (index.size() != positions.size()) {
    throw InvalidInput("covariance_normals: the index holds " + std::to_string(index.size()) +
                       " points, not " + std::to_string(positions.size()));
  }
  if (!reference.empty() && reference.size() != positions.size()) {
    throw InvalidInput("covariance_normals: " + std::to_string(reference.size()) +
                       " reference normals for " + std::to_string(positions.size()) + " points");
  }
  const auto n = static_cast<std::ptrdiff_t>(positions.size());
  std::vector<Vec3> normals(positions.size(), Vec3::UnitZ());
  // The queries are those of index.mean_knn_radius(k) (k-th distance as the tree reports it):
  // recorded, the detail extraction on this level reuses them.
  const bool record_radius = k >= 1 && k <= detail::kMaxNeighbours && n > 0;
  std::vector<Scalar> radii(record_radius ? positions.size() : 0);
  // Each normal depends on its own neighbourhood only: the result is the same for any thread
  // count, schedule and order. The tree's leaf order keeps consecutive queries close.
  const std::vector<Index>& order = index.tree_order();
#pragma omp parallel
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    std::vector<detail::Neighbour> nb;
#pragma omp for schedule(dynamic, 512)
    for (std::ptrdiff_t t = 0; t < n; ++t) {
      const auto i = std::ptrdiff_t(order[std::size_t(t)]);
      const Vec3 hint = reference.empty() ? Vec3::Zero() : reference[std::size_t(i)];
      normals[std::size_t(i)] =
          oriented(raw_covariance_normal(index, positions[std::size_t(i)], k, idx, d2, nb), hint);
      if (record_radius) radii[std::size_t(i)] = std::sqrt(d2.back());
    }
  }
  if (record_radius) {
    // Summed in index order, as KnnIndex::mean_knn_radius.
    detail::remember_mean_knn_radius(
        index, k, std::accumulate(radii.begin(), radii.end(), Scalar(0)) / Scalar(n));
  }
  return normals;
}

std::vector<Vec3> detail::orient_raw_normals(const std::vector<Vec3>& raw,
                                             const std::vector<Vec3>& reference) {
  if (reference.size() != raw.size()) {
    throw InvalidInput("orient_raw_normals: " + std::to_string(reference.size()) +
                       " reference normals for " + std::to_string(raw.size()) + " points");
  }
  std::vector<Vec3> normals(raw.size());
#pragma omp parallel for schedule(static)
  for (std::ptrdiff_t i = 0; i < std::ptrdiff_t(raw.size()); ++i) {
    normals[std::size_t(i)] = oriented(raw[std::size_t(i)], reference[std::size_t(i)]);
  }
  return normals;
}

void estimate_normals(PointSet& points, const NormalEstimationOptions& options) {
  detail::estimate_normals(points, options, nullptr);
}

void detail::estimate_normals(PointSet& points, const NormalEstimationOptions& options,
                              std::vector<Vec3>* raw_normals) {
  if (points.size() < 3) {
    throw InvalidInput("estimate_normals: " + std::to_string(points.size()) +
                       " points; at least 3 are needed");
  }
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (!points.positions[i].allFinite()) {
      throw InvalidInput("estimate_normals: point " + std::to_string(i) +
                         " has a non-finite coordinate");
    }
  }
  if (options.k < 3) throw InvalidInput("estimate_normals: k must be at least 3");
  const KnnIndex index(points.positions);
  const std::size_t n = points.size();
  // The orientation graph uses the same k-neighbourhoods as the fit (self excluded), at most 255.
  const std::size_t stride = std::min<std::size_t>({options.k, detail::kMaxNeighbours - 1, 255});
  std::vector<Index> knn(n * stride);
  std::vector<std::uint8_t> count(n, 0);
  std::vector<Vec3> normals(n);
  if (raw_normals) raw_normals->resize(n);
#pragma omp parallel
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    std::vector<detail::Neighbour> nb;
    // In the tree's leaf order, for locality; each point's result depends on it alone.
#pragma omp for schedule(dynamic, 512)
    for (std::ptrdiff_t si = 0; si < std::ptrdiff_t(n); ++si) {
      const auto i = std::size_t(index.tree_order()[std::size_t(si)]);
      const Vec3 raw = raw_covariance_normal(index, points.positions[i], options.k, idx, d2, nb);
      if (raw_normals) (*raw_normals)[i] = raw;
      normals[i] = oriented(raw, Vec3::Zero());
      std::size_t c = 0;
      for (const detail::Neighbour& m : nb) {
        if (m.index != Index(i) && c < stride) knn[i * stride + c++] = m.index;
      }
      count[i] = std::uint8_t(c);
    }
  }
  orient_components(points.positions, normals, symmetric_graph(knn, count, stride));
  points.normals = std::move(normals);
}

}  // namespace mps
