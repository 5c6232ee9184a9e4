#pragma once
// The Igea stand-in, shared by mps-bench and mps-service-bench so that both run on the same
// model: the paper's Igea has 134,345 points; ours is a fixed random subset of happy-1m.

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <numeric>
#include <vector>

#include "mps/point_set.h"

namespace mps::bench {

constexpr std::size_t kIgeaPoints = 134345;
constexpr std::uint64_t kSubsetSeed = 20080528;  // GI 2008

/// splitmix64: a fixed, portable generator (std::shuffle's algorithm is implementation-defined).
inline std::uint64_t splitmix64(std::uint64_t& state) {
  std::uint64_t z = (state += 0x9e3779b97f4a7c15ULL);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

/// `count` points of `full` drawn without replacement by a seeded partial Fisher-Yates shuffle,
/// kept in file order (a random thinning keeps the sampling isotropic; every k-th point of a range
/// scan would thin only along scan lines).
inline PointSet random_subset(const PointSet& full, std::size_t count, std::uint64_t seed) {
  const std::size_t n = full.size();
  count = std::min(count, n);
  std::vector<Index> order(n);
  std::iota(order.begin(), order.end(), Index(0));
  std::uint64_t state = seed;
  for (std::size_t i = 0; i < count; ++i) {
    const std::size_t j = i + static_cast<std::size_t>(splitmix64(state) % (n - i));
    std::swap(order[i], order[j]);
  }
  order.resize(count);
  std::sort(order.begin(), order.end());
  PointSet out;
  out.positions.reserve(count);
  for (Index i : order) out.positions.push_back(full.positions[i]);
  if (full.has_normals()) {
    out.normals.reserve(count);
    for (Index i : order) out.normals.push_back(full.normals[i]);
  }
  return out;
}

}  // namespace mps::bench
