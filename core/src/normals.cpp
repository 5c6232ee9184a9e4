// Normal estimation: covariance normals (Eq. 1, the MlsSurface kernel), oriented by a reference
// (the synthesized levels of Section 5) or, for inputs without normals, consistently along the kNN
// graph (normal_orientation.cpp).

#include "mps/normals.h"

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <cmath>
#include <limits>
#include <numeric>
#include <string>
#include <utility>
#include <vector>

#include "mps/error.h"
#include "normals_internal.h"
#include "weighted_covariance.h"

namespace mps {
namespace {

/// The covariance fit's normal at x over its k-neighbourhood (Eq. 1, the MlsSurface kernel), as
/// the eigen solver returns it: not yet oriented nor renormalized.
Vec3 raw_covariance_normal(const KnnIndex& index, const Vec3& x, std::size_t k,
                           Scalar support_fraction, std::vector<Index>& scratch_indices,
                           std::vector<Scalar>& scratch_d2, std::vector<detail::Neighbour>& nb) {
  detail::gather_neighbours(index, x, k, scratch_indices, scratch_d2, nb);
  return detail::weighted_covariance_fit(x, index.positions(), nb.data(), nb.size(),
                                         support_fraction)
      .normal;
}

/// A raw normal oriented by `reference` (kept when reference is zero), exactly as
/// MlsSurface::frame in covariance mode with that hint.
Vec3 oriented(Vec3 normal, const Vec3& reference) {
  if (reference.dot(normal) < 0) normal = -normal;
  return normal.normalized();
}

}  // namespace

std::vector<Vec3> covariance_normals(const std::vector<Vec3>& positions, const KnnIndex& index,
                                     const std::vector<Vec3>& reference, std::size_t k,
                                     Scalar support_fraction) {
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
          oriented(raw_covariance_normal(index, positions[std::size_t(i)], k, support_fraction,
                                         idx, d2, nb),
                   hint);
      if (record_radius) radii[std::size_t(i)] = std::sqrt(d2.back());
    }
  }
  if (record_radius) {
    // Summed in index order, as KnnIndex::mean_knn_radius.
    index.remember_mean_knn_radius(
        k, std::accumulate(radii.begin(), radii.end(), Scalar(0)) / Scalar(n));
  }
  return normals;
}

void detail::covariance_normals_at(const std::vector<Vec3>& positions, const KnnIndex& index,
                                   const std::vector<Index>* which,
                                   const std::vector<Vec3>& reference, std::size_t k,
                                   std::vector<Vec3>& normals, std::vector<Scalar>* radii,
                                   Scalar support_fraction) {
  const std::size_t count = which ? which->size() : positions.size();
  if (index.size() != positions.size() || reference.size() != count ||
      normals.size() != positions.size() || (radii && radii->size() != count)) {
    throw InvalidInput("covariance_normals_at: arrays of inconsistent sizes");
  }
  // In the listed order (callers list points of a region, close together) or the tree's. A few
  // hundred points take less than a parallel region costs on a loaded machine.
  const std::vector<Index>& order = index.tree_order();
#pragma omp parallel if (count > 1024)
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    std::vector<detail::Neighbour> nb;
#pragma omp for schedule(dynamic, 256)
    for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(count); ++t) {
      std::size_t j = std::size_t(t), i = j;
      if (which) {
        i = (*which)[j];
      } else {
        i = j = order[std::size_t(t)];
      }
      normals[i] = oriented(
          raw_covariance_normal(index, positions[i], k, support_fraction, idx, d2, nb),
          reference[j]);
      if (radii) (*radii)[j] = d2.empty() ? 0 : std::sqrt(d2.back());
    }
  }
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
      const Vec3 raw = raw_covariance_normal(index, points.positions[i], options.k,
                                             options.support_fraction, idx, d2, nb);
      if (raw_normals) (*raw_normals)[i] = raw;
      normals[i] = oriented(raw, Vec3::Zero());
      std::size_t c = 0;
      for (const detail::Neighbour& m : nb) {
        if (m.index != Index(i) && c < stride) knn[i * stride + c++] = m.index;
      }
      count[i] = std::uint8_t(c);
    }
  }
  detail::orient_consistently(points.positions, normals, knn, count, stride);
  points.normals = std::move(normals);
}

}  // namespace mps
