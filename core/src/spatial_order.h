#pragma once
// Processing orders for loops of independent per-point work. A loop whose iterations query a
// kd-tree or an MlsSurface runs faster when consecutive iterations are spatially close: the
// tree's nodes and leaves are still in cache, and MlsSurface's per-thread neighbour cache often
// serves the next point without a new query. Results never depend on the order (every iteration
// is independent and the cache is exact), only the speed does. Internal to mps_core.

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <utility>
#include <vector>

#include "mps/types.h"

namespace mps::detail {

/// The 21 low bits of v spread to every third bit (for a 63-bit Morton code).
inline std::uint64_t spread_bits_by_3(std::uint64_t v) {
  v &= 0x1fffff;
  v = (v | v << 32) & 0x1f00000000ffffULL;
  v = (v | v << 16) & 0x1f0000ff0000ffULL;
  v = (v | v << 8) & 0x100f00f00f00f00fULL;
  v = (v | v << 4) & 0x10c30c30c30c30c3ULL;
  v = (v | v << 2) & 0x1249249249249249ULL;
  return v;
}

/// The indices of `positions` in Morton (Z-curve) order over their bounding cube, 2^21 cells a
/// side; ties by index. Finite positions assumed (callers validate them).
inline std::vector<Index> morton_order(const std::vector<Vec3>& positions) {
  const std::size_t n = positions.size();
  std::vector<Index> order(n);
  if (n == 0) return order;
  Vec3 lo = positions[0], hi = positions[0];
  for (const Vec3& x : positions) {
    lo = lo.cwiseMin(x);
    hi = hi.cwiseMax(x);
  }
  const Scalar extent = (hi - lo).maxCoeff();
  const Scalar scale = extent > 0 ? Scalar(0x1fffff) / extent : Scalar(0);
  std::vector<std::pair<std::uint64_t, Index>> keys(n);
#pragma omp parallel for schedule(static)
  for (std::ptrdiff_t si = 0; si < std::ptrdiff_t(n); ++si) {
    const auto i = std::size_t(si);
    const Vec3 cell = ((positions[i] - lo) * scale).cwiseMax(Scalar(0)).cwiseMin(Scalar(0x1fffff));
    keys[i] = {spread_bits_by_3(std::uint64_t(cell.x())) |
                   spread_bits_by_3(std::uint64_t(cell.y())) << 1 |
                   spread_bits_by_3(std::uint64_t(cell.z())) << 2,
               Index(i)};
  }
  std::sort(keys.begin(), keys.end());
  for (std::size_t i = 0; i < n; ++i) order[i] = keys[i].second;
  return order;
}

/// The indices 0..n-1 grouped by key[i] < key_count (a stable counting sort): points that share
/// a cluster or a base vertex end up next to each other.
inline std::vector<Index> grouped_order(std::size_t key_count, std::size_t n,
                                        const auto& key_of) {
  std::vector<Index> start(key_count + 1, 0);
  for (std::size_t i = 0; i < n; ++i) ++start[std::size_t(key_of(i)) + 1];
  for (std::size_t c = 0; c < key_count; ++c) start[c + 1] += start[c];
  std::vector<Index> order(n);
  for (std::size_t i = 0; i < n; ++i) order[start[std::size_t(key_of(i))]++] = Index(i);
  return order;
}

}  // namespace mps::detail
