#pragma once
// What mps_core, its tests and its benchmark read of a KnnIndex (knn.h) beyond its API: query
// counters, the stale points of an updated index, and the memo of mean_knn_radius. Internal.

#include <cstddef>

#include "mps/knn.h"

namespace mps::detail {

struct KnnIndexAccess {
  static std::size_t query_count(const KnnIndex& index);
  static std::size_t stale_count(const KnnIndex& index);
  static void remember_mean_knn_radius(const KnnIndex& index, std::size_t k, Scalar mean);
};

/// Queries answered by `index` since construction (knn, knn_within, radius).
inline std::size_t query_count(const KnnIndex& index) { return KnnIndexAccess::query_count(index); }
/// Points served by the small tree of an updated index (0 for a tree of its own).
inline std::size_t stale_count(const KnnIndex& index) { return KnnIndexAccess::stale_count(index); }
/// Records mean_knn_radius(k) of `index` computed elsewhere, bit-identical to what it would
/// compute (covariance_normals runs the same queries).
inline void remember_mean_knn_radius(const KnnIndex& index, std::size_t k, Scalar mean) {
  KnnIndexAccess::remember_mean_knn_radius(index, k, mean);
}

/// Queries answered by every KnnIndex of this process since start or the last reset: the
/// benchmark's "kNN queries per input point" of computations whose indices are internal
/// (analyze, synthesize).
std::size_t total_knn_query_count();
void reset_total_knn_query_count();

}  // namespace mps::detail
