#pragma once
// What mps_core's benchmark reads of every KnnIndex beyond its API: the process-wide query count.
// Internal.

#include <cstddef>

namespace mps::detail {

/// Queries answered by every KnnIndex of this process (knn, knn_within, radius) since start or
/// the last reset: the benchmark's "kNN queries per input point" of computations whose indices
/// are internal (analyze, synthesize), and the tests' count of one index's queries.
std::size_t total_knn_query_count();
void reset_total_knn_query_count();

}  // namespace mps::detail
