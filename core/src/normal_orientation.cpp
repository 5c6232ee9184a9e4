// Hoppe et al. (1992)'s consistent orientation of unoriented normals: along a minimum spanning
// tree of the symmetric kNN graph with edge cost 1 - |n_i . n_j|, each normal is flipped to agree
// with its tree parent, from a seed per connected component; then each component is flipped so
// that most normals point away from its centroid (outward on closed shapes). Deterministic: the
// edge order is strict, so the forest is unique whatever the thread count.

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <utility>
#include <vector>

#include "normals_internal.h"

namespace mps::detail {
namespace {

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

/// Edge (u, v) of the orientation graph with Hoppe et al.'s cost 1 - |n_u . n_v|, ordered by
/// (cost, lower end, higher end): a strict total order, so the minimum spanning forest is unique
/// and every algorithm that respects the order finds the same one.
struct Edge {
  Scalar cost = std::numeric_limits<Scalar>::infinity();
  Index low = ~Index(0);
  Index high = ~Index(0);
  bool operator<(const Edge& o) const {
    return cost < o.cost || (cost == o.cost && (low < o.low || (low == o.low && high < o.high)));
  }
  bool valid() const { return low != ~Index(0); }
};

Edge make_edge(const std::vector<Vec3>& normals, Index u, Index v) {
  // |dot| does not depend on either normal's sign, so costs stay fixed while normals flip.
  return {1 - std::abs(normals[u].dot(normals[v])), std::min(u, v), std::max(u, v)};
}

/// Union-find over vertex ids, path halving; used between Boruvka's parallel phases only.
Index find_root(std::vector<Index>& up, Index x) {
  while (up[x] != x) {
    up[x] = up[up[x]];
    x = up[x];
  }
  return x;
}

/// Minimum spanning forest of g (Boruvka): each round, every component takes its cheapest edge
/// to another component, and those edges merge the components; a round at least halves their
/// number. The order on the edges is strict, so this is the forest that Prim's algorithm grows
/// from any seed under that order; it replaced a serial Prim (0.75 s of happy-1m's estimate on
/// one core; the normals of all seven scans of ../shared/data came out bit for bit the same).
/// Each vertex's edges are sorted once, cheapest first, in parallel; a round then advances a
/// cursor past the edges that have become internal to the vertex's component (components only
/// grow, so they stay internal), and the first edge left is the vertex's cheapest way out. `g`'s
/// rows come back in that order. `label` receives each vertex's component (a root vertex).
/// Edges whose cost is not a number are never taken.
std::vector<std::pair<Index, Index>> minimum_spanning_forest(const std::vector<Vec3>& normals,
                                                             Graph& g, std::vector<Index>& label) {
  const std::size_t n = normals.size();
  const auto sn = static_cast<std::ptrdiff_t>(n);
  // Rows sorted by the edge order; `end[u]` stops before the first edge whose cost is NaN.
  std::vector<std::size_t> cursor(n), end(n);
#pragma omp parallel
  {
    std::vector<std::pair<Edge, Index>> row;
#pragma omp for schedule(dynamic, 4096)
    for (std::ptrdiff_t su = 0; su < sn; ++su) {
      const auto u = Index(su);
      row.clear();
      for (std::size_t e = g.begin[u]; e < g.begin[u + 1]; ++e) {
        row.emplace_back(make_edge(normals, u, g.adj[e]), g.adj[e]);
      }
      // Insertion sort (a row holds k - 1 edges and the reverse ones, ~14 for k = 12), NaN costs
      // last: the order's < is false both ways for them, and they are cut off below.
      const auto before = [](const std::pair<Edge, Index>& x, const std::pair<Edge, Index>& y) {
        const bool x_nan = !(x.first.cost == x.first.cost);
        const bool y_nan = !(y.first.cost == y.first.cost);
        if (x_nan != y_nan) return y_nan;
        return x.first < y.first || (x_nan && x.second < y.second);
      };
      for (std::size_t i = 1; i < row.size(); ++i) {
        const std::pair<Edge, Index> moving = row[i];
        std::size_t j = i;
        for (; j > 0 && before(moving, row[j - 1]); --j) row[j] = row[j - 1];
        row[j] = moving;
      }
      std::size_t at = g.begin[u];
      cursor[u] = at;
      end[u] = at;
      for (const auto& [edge, v] : row) {
        g.adj[at++] = v;
        if (edge.cost == edge.cost) end[u] = at;
      }
    }
  }
  label.resize(n);
  std::vector<Index> up(n);
  for (std::size_t i = 0; i < n; ++i) label[i] = up[i] = Index(i);
  std::vector<Edge> vertex_best(n);
  std::vector<Edge> component_best(n);
  std::vector<std::pair<Index, Index>> tree;
  tree.reserve(n);
  // Vertices that may still have an edge out of their component; one whose cursor reached the
  // end of its row never has again. The serial passes below only visit these (and the components
  // they reach), so later rounds cost little.
  std::vector<Index> active(n);
  for (std::size_t i = 0; i < n; ++i) active[i] = Index(i);
  std::vector<Index> touched;
  for (;;) {
    const auto active_count = static_cast<std::ptrdiff_t>(active.size());
    // Each vertex's cheapest edge leaving its component.
#pragma omp parallel for schedule(dynamic, 4096)
    for (std::ptrdiff_t sa = 0; sa < active_count; ++sa) {
      const Index u = active[std::size_t(sa)];
      std::size_t& c = cursor[u];
      while (c < end[u] && label[g.adj[c]] == label[u]) ++c;
      vertex_best[u] = c < end[u] ? make_edge(normals, u, g.adj[c]) : Edge{};
    }
    // Each component's: the cheapest of its vertices' (serial, one pass over the active ones).
    std::size_t kept = 0;
    touched.clear();
    for (const Index u : active) {
      const Edge& e = vertex_best[u];
      if (!e.valid()) continue;
      active[kept++] = u;
      Edge& best = component_best[label[u]];
      if (!best.valid()) {
        touched.push_back(label[u]);
        best = e;
      } else if (e < best) {
        best = e;
      }
    }
    active.resize(kept);
    if (touched.empty()) break;
    // Merge along them. Two components may pick the same edge (the order is strict, so no other
    // cycle can form): the second finds both ends already joined.
    for (const Index c : touched) {
      Edge& e = component_best[c];
      const Index a = find_root(up, e.low);
      const Index b = find_root(up, e.high);
      if (a != b) {
        up[std::max(a, b)] = std::min(a, b);
        tree.emplace_back(e.low, e.high);
      }
      e = Edge{};
    }
    // Every vertex's component root (up is only read here), then up flattened to it.
#pragma omp parallel for schedule(static)
    for (std::ptrdiff_t su = 0; su < sn; ++su) {
      Index x = label[std::size_t(su)];
      while (up[x] != x) x = up[x];
      label[std::size_t(su)] = x;
    }
#pragma omp parallel for schedule(static)
    for (std::ptrdiff_t su = 0; su < sn; ++su) up[std::size_t(su)] = label[std::size_t(su)];
  }
  return tree;
}

/// Propagates a consistent orientation over each connected component (Hoppe et al. 1992): along
/// the minimum spanning tree with edge cost 1 - |n_i . n_j|, which joins nearly parallel
/// neighbours first, each normal is flipped to agree with its tree parent, from the component's
/// seed outwards.
void orient_components(const std::vector<Vec3>& positions, std::vector<Vec3>& normals,
                       Graph g) {
  const std::size_t n = positions.size();
  std::vector<Index> component;
  const std::vector<std::pair<Index, Index>> tree = minimum_spanning_forest(normals, g, component);

  // The tree in compressed rows.
  std::vector<std::size_t> begin(n + 1, 0);
  for (const auto& [a, b] : tree) {
    ++begin[a + 1];
    ++begin[b + 1];
  }
  for (std::size_t i = 0; i < n; ++i) begin[i + 1] += begin[i];
  std::vector<Index> adj(begin[n]);
  {
    std::vector<std::size_t> at(begin.begin(), begin.end() - 1);
    for (const auto& [a, b] : tree) {
      adj[at[a]++] = b;
      adj[at[b]++] = a;
    }
  }

  // Seeds: the highest point of each component (lowest index on ties), its normal turned to +z.
  constexpr Index kNone = ~Index(0);
  std::vector<Index> seed(n, kNone);
  for (std::size_t i = 0; i < n; ++i) {
    Index& s = seed[component[i]];
    if (s == kNone || positions[i].z() > positions[s].z()) s = Index(i);
  }
  // Orientation propagates from the tree parent (Hoppe et al.): breadth first from each seed.
  std::vector<char> visited(n, 0);
  std::vector<Index> queue;
  queue.reserve(n);
  for (std::size_t c = 0; c < n; ++c) {
    const Index s = seed[c];
    if (s == kNone) continue;
    if (normals[s].z() < 0) normals[s] = -normals[s];
    visited[s] = 1;
    queue.push_back(s);
  }
  for (std::size_t head = 0; head < queue.size(); ++head) {
    const Index u = queue[head];
    for (std::size_t e = begin[u]; e < begin[u + 1]; ++e) {
      const Index v = adj[e];
      if (visited[v]) continue;
      visited[v] = 1;
      if (normals[u].dot(normals[v]) < 0) normals[v] = -normals[v];
      queue.push_back(v);
    }
  }

  // Outward on closed shapes: most normals of a component should point away from its centroid.
  std::vector<Vec3> sum(n, Vec3::Zero());
  std::vector<std::size_t> size(n, 0);
  for (std::size_t i = 0; i < n; ++i) {
    sum[component[i]] += positions[i];
    ++size[component[i]];
  }
  std::vector<std::size_t> away(n, 0);
  for (std::size_t i = 0; i < n; ++i) {
    const Index c = component[i];
    if ((positions[i] - sum[c] / Scalar(size[c])).dot(normals[i]) > 0) ++away[c];
  }
  for (std::size_t i = 0; i < n; ++i) {
    const Index c = component[i];
    if (2 * away[c] < size[c]) normals[i] = -normals[i];
  }
}

}  // namespace

void orient_consistently(const std::vector<Vec3>& positions, std::vector<Vec3>& normals,
                         const std::vector<Index>& knn, const std::vector<std::uint8_t>& count,
                         std::size_t stride) {
  orient_components(positions, normals, symmetric_graph(knn, count, stride));
}

}  // namespace mps::detail
