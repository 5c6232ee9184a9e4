#include "mps/knn.h"

#include <algorithm>
#include <atomic>

// Ties at equal distance are resolved by the lower index, so a query's result is a function of
// the query point and the positions only (not of the tree's traversal order).
#define NANOFLANN_FIRST_MATCH 1
#include <nanoflann.hpp>

namespace mps {
namespace {

/// nanoflann dataset adaptor over a vector of Vec3 (referenced, not copied).
struct PositionsAdaptor {
  const std::vector<Vec3>* positions;
  std::size_t kdtree_get_point_count() const { return positions->size(); }
  Scalar kdtree_get_pt(std::size_t i, std::size_t dim) const { return (*positions)[i][dim]; }
  template <class BBox>
  bool kdtree_get_bbox(BBox& /*bb*/) const {
    return false;
  }
};

using Tree = nanoflann::KDTreeSingleIndexAdaptor<
    nanoflann::L2_Simple_Adaptor<Scalar, PositionsAdaptor, Scalar, Index>, PositionsAdaptor, 3,
    Index>;

/// Process-wide count (total_knn_query_count), on its own cache line so that its updates do not
/// invalidate the trees' data that concurrent queries read.
struct alignas(64) TotalQueries {
  std::atomic<std::size_t> count{0};
};
TotalQueries total_queries;

}  // namespace

struct KnnIndex::Impl {
  Impl(const std::vector<Vec3>& p, const KnnOptions& options)
      : positions(p),
        adaptor{&positions},
        tree(3, adaptor, nanoflann::KDTreeSingleIndexAdaptorParams(options.leaf_max_size)) {
    if (!positions.empty()) tree.buildIndex();
  }
  const std::vector<Vec3>& positions;
  PositionsAdaptor adaptor;
  Tree tree;
  mutable std::atomic<std::size_t> queries{0};
};

KnnIndex::KnnIndex(const std::vector<Vec3>& positions, const KnnOptions& options)
    : impl_(std::make_unique<Impl>(positions, options)) {}
KnnIndex::~KnnIndex() = default;
KnnIndex::KnnIndex(KnnIndex&&) noexcept = default;
KnnIndex& KnnIndex::operator=(KnnIndex&&) noexcept = default;

void KnnIndex::knn(const Vec3& query, std::size_t k, std::vector<Index>& indices,
                   std::vector<Scalar>& squared_distances) const {
  impl_->queries.fetch_add(1, std::memory_order_relaxed);
  total_queries.count.fetch_add(1, std::memory_order_relaxed);
  const std::size_t count = std::min(k, impl_->positions.size());
  indices.resize(count);
  squared_distances.resize(count);
  if (count == 0) return;
  nanoflann::KNNResultSet<Scalar, Index, std::size_t> result(count);
  result.init(indices.data(), squared_distances.data());
  impl_->tree.findNeighbors(result, query.data(), nanoflann::SearchParams());
}

void KnnIndex::radius(const Vec3& query, Scalar radius, std::vector<Index>& indices,
                      std::vector<Scalar>& squared_distances) const {
  impl_->queries.fetch_add(1, std::memory_order_relaxed);
  total_queries.count.fetch_add(1, std::memory_order_relaxed);
  indices.clear();
  squared_distances.clear();
  if (impl_->positions.empty() || !(radius >= 0)) return;
  std::vector<std::pair<Index, Scalar>> matches;
  nanoflann::SearchParams params;
  params.sorted = false;
  // L2_Simple_Adaptor compares squared distances.
  impl_->tree.radiusSearch(query.data(), radius * radius, matches, params);
  std::sort(matches.begin(), matches.end(), [](const auto& a, const auto& b) {
    return a.second < b.second || (a.second == b.second && a.first < b.first);
  });
  indices.reserve(matches.size());
  squared_distances.reserve(matches.size());
  for (const auto& [i, d] : matches) {
    indices.push_back(i);
    squared_distances.push_back(d);
  }
}

std::size_t KnnIndex::size() const { return impl_->positions.size(); }
const std::vector<Vec3>& KnnIndex::positions() const { return impl_->positions; }
std::size_t KnnIndex::query_count() const {
  return impl_->queries.load(std::memory_order_relaxed);
}

std::size_t total_knn_query_count() {
  return total_queries.count.load(std::memory_order_relaxed);
}
void reset_total_knn_query_count() { total_queries.count.store(0, std::memory_order_relaxed); }

}  // namespace mps
