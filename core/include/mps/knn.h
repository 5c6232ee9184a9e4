#pragma once
// k-nearest-neighbour and radius queries over a fixed set of positions (nanoflann kd-tree).

#include <cstddef>
#include <memory>
#include <vector>

#include "mps/types.h"

namespace mps {

struct KnnOptions {
  /// Maximum points per kd-tree leaf. Results do not depend on it; 24 builds faster than smaller
  /// leaves and queries as fast (bench/RESULTS.md, "Why the defaults are what they are").
  std::size_t leaf_max_size = 24;
};

/// A kd-tree over positions. Lifetime rule (as nanoflann's): the index references `positions`,
/// which must outlive it and must not change. Const queries are safe to run concurrently.
/// Results are sorted by increasing distance, ties broken by increasing index, so every query is
/// a deterministic function of the query point and the positions.
class KnnIndex {
 public:
  explicit KnnIndex(const std::vector<Vec3>& positions, const KnnOptions& options = {});
  /// The index of `positions`, which equal previous.positions() except at `changed` (ascending
  /// indices), built without a new tree over all of them: it shares `previous`'s tree, skips the
  /// points stale in it, and searches a small tree over their current positions. Every query
  /// answers exactly what KnnIndex(positions) answers (radius_unordered the same set; tree_order()
  /// is some spatially coherent order). When the points stale since the shared tree was built
  /// exceed an eighth of all, it builds a tree of its own. `previous` may be destroyed afterwards;
  /// its options are kept. Throws InvalidInput on a size mismatch or unsorted `changed`.
  KnnIndex(const std::vector<Vec3>& positions, const KnnIndex& previous,
           const std::vector<Index>& changed);
  ~KnnIndex();
  KnnIndex(KnnIndex&&) noexcept;
  KnnIndex& operator=(KnnIndex&&) noexcept;
  KnnIndex(const KnnIndex&) = delete;
  KnnIndex& operator=(const KnnIndex&) = delete;

  /// The min(k, size()) nearest neighbours of `query`. `indices` and `squared_distances` are
  /// resized to the result count.
  void knn(const Vec3& query, std::size_t k, std::vector<Index>& indices,
           std::vector<Scalar>& squared_distances) const;

  /// The same result as knn(query, k), found faster when at least k points are known to lie
  /// within sqrt(bound_squared) of `query` (the farthest of k known points, say): the search
  /// prunes by that bound from its start instead of from its first k points. A bound that holds
  /// fewer than k points costs a second, unbounded query; the result is knn()'s either way.
  void knn_within(const Vec3& query, std::size_t k, Scalar bound_squared,
                  std::vector<Index>& indices, std::vector<Scalar>& squared_distances) const;

  /// All points with |p - query| <= radius, sorted by (squared distance, index).
  void radius(const Vec3& query, Scalar radius, std::vector<Index>& indices,
              std::vector<Scalar>& squared_distances) const;

  /// The same points as radius(), in the tree's traversal order (deterministic for a given
  /// index, but no order a caller may rely on): for callers that only test or re-sort the
  /// points, which then skip radius()'s sort.
  void radius_unordered(const Vec3& query, Scalar radius, std::vector<Index>& indices,
                        std::vector<Scalar>& squared_distances) const;

  std::size_t size() const;
  const std::vector<Vec3>& positions() const;
  /// The indices of the points in the order of the tree's leaves: a spatially coherent order.
  /// Batches of queries at the indexed points run faster in it (the nodes and leaves they read
  /// stay in cache); results do not depend on it.
  const std::vector<Index>& tree_order() const;

  /// Heap bytes held, roughly (coordinates, maps and nodes of its trees; shared trees included).
  std::size_t bytes() const;

  /// Mean over the indexed points of the distance to their k-th nearest neighbour (the point
  /// itself is the first), summed in index order. Computed (in parallel) on the first call for a
  /// given k, then remembered, so that stages sharing an index pay for it once. Thread-safe.
  Scalar mean_knn_radius(std::size_t k) const;
  /// Records `mean` as mean_knn_radius(k), for a caller that has run those very queries (knn at
  /// every indexed point, the k-th distance's square root summed in index order, divided by
  /// size()), as covariance_normals does, so that a later mean_knn_radius(k) costs no query. The
  /// value must be bit-identical to what mean_knn_radius(k) would compute; a k already known
  /// keeps its value. Thread-safe.
  void remember_mean_knn_radius(std::size_t k, Scalar mean) const;

  /// Points whose copy in the shared tree of an updated index is out of date, served by its
  /// small tree instead (the count the updating constructor compares with an eighth of all); 0 for
  /// an index with a tree of its own.
  std::size_t stale_count() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace mps
