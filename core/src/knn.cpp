#include "mps/knn.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <limits>
#include <mutex>
#include <numeric>
#include <utility>

#include "knn_tree.h"

// The queries of KnnIndex over nanoflann's tree (built in knn_tree.cpp). A leaf is three contiguous
// runs of doubles of the tree-order copy (knn_tree.h), whose distances the compiler computes two
// at a time; results are mapped back to the caller's indices by the result sets below.
// Impl::search walks the tree as nanoflann's searchLevel does, but over that layout and with the
// result set's bound re-read after each insertion (k = 20 on happy-1m: 1.32 -> 1.16 us per query,
// the same answers).
//
// Ties. nanoflann's own KNNResultSet keeps the first point met at the k-th distance (its leaf
// test is dist < worst), so which of several equidistant points is returned would depend on the
// traversal order. KnnResult orders by (squared distance, caller's index) and reports a worst
// distance a hair above its k-th, so equidistant points still reach it: a query returns the k
// lexicographically smallest (d2, index), whatever the tree's shape.

namespace mps {
namespace {


/// Upper bound nanoflann compares candidates and cells against: a little above the k-th squared
/// distance d (2^-40 relative, thousands of ulps), so that a point at exactly d (a tie) is still
/// offered to addPoint, and a cell that rounding puts a few ulps beyond d is still visited.
inline Scalar tie_margin(Scalar d) {
  return d + d * Scalar(0x1p-40) + std::numeric_limits<Scalar>::min();
}

/// k nearest by (d2, original index), sorted; `original` maps tree order to the caller's indices.
class KnnResult {
 public:
  /// `bound`: a squared distance within which at least `capacity` points are known to lie
  /// (infinity when nothing is known); the search prunes by it until the set is full.
  KnnResult(std::size_t capacity, Index* indices, Scalar* d2, const Index* original,
            Scalar bound = std::numeric_limits<Scalar>::infinity())
      : indices_(indices),
        d2_(d2),
        original_(original),
        capacity_(capacity),
        worst_(bound < std::numeric_limits<Scalar>::infinity() ? tie_margin(bound) : bound) {}
  std::size_t size() const { return count_; }
  bool full() const { return count_ == capacity_; }
  Scalar worstDist() const { return worst_; }
  bool addPoint(Scalar dist, Index tree_index) {
    const Index index = original_[tree_index];
    if (count_ == capacity_ &&
        !(dist < d2_[count_ - 1] || (dist == d2_[count_ - 1] && index < indices_[count_ - 1]))) {
      return true;
    }
    std::size_t i = count_ < capacity_ ? count_++ : count_ - 1;
    for (; i > 0; --i) {
      const Scalar d = d2_[i - 1];
      if (!(d > dist || (d == dist && indices_[i - 1] > index))) break;
      d2_[i] = d;
      indices_[i] = indices_[i - 1];
    }
    d2_[i] = dist;
    indices_[i] = index;
    if (count_ == capacity_) worst_ = tie_margin(d2_[count_ - 1]);
    return true;
  }

 private:
  Index* indices_;
  Scalar* d2_;
  const Index* original_;
  std::size_t capacity_;
  std::size_t count_ = 0;
  Scalar worst_;
};

/// Every point with d2 <= radius2, in the caller's indices, in traversal order.
class RadiusResult {
 public:
  RadiusResult(Scalar radius2, std::vector<Index>& indices, std::vector<Scalar>& d2,
               const Index* original)
      : radius2_(radius2),
        bound_(tie_margin(radius2)),
        indices_(indices),
        d2_(d2),
        original_(original) {}
  std::size_t size() const { return indices_.size(); }
  bool full() const { return true; }
  Scalar worstDist() const { return bound_; }
  bool addPoint(Scalar dist, Index tree_index) {
    if (dist <= radius2_) {
      indices_.push_back(original_[tree_index]);
      d2_.push_back(dist);
    }
    return true;
  }

 private:
  Scalar radius2_;
  Scalar bound_;
  std::vector<Index>& indices_;
  std::vector<Scalar>& d2_;
  const Index* original_;
};

/// Query counters without a shared cache line per query: each thread adds to one of kSlots
/// padded slots (threads beyond kSlots share, still exactly, through the atomics); a read sums
/// them. Two threads incrementing one atomic on every query cost ~10% of a query.
constexpr std::size_t kSlots = 16;
struct alignas(64) Slot {
  std::atomic<std::size_t> count{0};
};
struct Counters {
  std::array<Slot, kSlots> slots;
  void add() {
    static std::atomic<std::size_t> next_thread{0};
    thread_local const std::size_t mine = next_thread.fetch_add(1) % kSlots;
    slots[mine].count.fetch_add(1, std::memory_order_relaxed);
  }
  std::size_t total() const {
    std::size_t sum = 0;
    for (const Slot& s : slots) sum += s.count.load(std::memory_order_relaxed);
    return sum;
  }
  void reset() {
    for (Slot& s : slots) s.count.store(0, std::memory_order_relaxed);
  }
};
Counters total_queries;

}  // namespace

struct KnnIndex::Impl {
  Impl(const std::vector<Vec3>& p, const KnnOptions& options)
      : positions(p), kd(p, options.leaf_max_size) {}


  /// nanoflann's findNeighbors (computeInitialDistances, then searchLevel with eps = 0) over the
  /// per-coordinate arrays. Distances are summed as L2_Simple_Adaptor sums them, so results are
  /// bit for bit those of nanoflann's search.
  /// The min(k, size) nearest of `query` (one counted query), pruned from the start by `bound`
  /// (a squared distance; infinity for none). False when fewer than that many lie within it.
  bool nearest(const Vec3& query, std::size_t k, Scalar bound, std::vector<Index>& indices,
               std::vector<Scalar>& squared_distances) {
    queries.add();
    total_queries.add();
    const std::size_t count = std::min(k, positions.size());
    indices.resize(count);
    squared_distances.resize(count);
    if (count == 0) return true;
    KnnResult result(count, indices.data(), squared_distances.data(), kd.original.data(), bound);
    find(result, query);
    if (result.size() == count) return true;
    if (bound < std::numeric_limits<Scalar>::infinity()) {
      // Fewer than k within the caller's bound: the caller asks again without one. Never leave
      // the slots past the result holding what an earlier query put there.
      indices.resize(result.size());
      squared_distances.resize(result.size());
      return false;
    }
    // Unbounded and still short: some squared distances are not finite (+inf when a coordinate
    // difference overflows, NaN from a non-finite query), which the search's `d2 < worst` never
    // admits. The slots past result.size() would keep stale indices of an earlier query, which
    // callers then read positions through (a heap-use-after-free in MlsSurface's cache). Rank
    // every point instead.
    rank_all(query, count, indices, squared_distances);
    return true;
  }

  /// The `count` smallest (d2, index) over every point, NaN distances ranked as +inf: what the
  /// search returns when all distances are finite, and a full, valid result when some are not.
  void rank_all(const Vec3& q, std::size_t count, std::vector<Index>& indices,
                std::vector<Scalar>& squared_distances) const {
    const std::size_t n = positions.size();
    std::vector<std::pair<Scalar, Index>> ranked(n);
    for (std::size_t i = 0; i < n; ++i) {
      const Scalar dx = q[0] - kd.coordinates[0][i], dy = q[1] - kd.coordinates[1][i],
                   dz = q[2] - kd.coordinates[2][i];
      const Scalar d2 = dx * dx + dy * dy + dz * dz;
      ranked[i] = {std::isnan(d2) ? std::numeric_limits<Scalar>::infinity() : d2, kd.original[i]};
    }
    std::partial_sort(ranked.begin(), ranked.begin() + std::ptrdiff_t(count), ranked.end());
    indices.resize(count);
    squared_distances.resize(count);
    for (std::size_t i = 0; i < count; ++i) {
      squared_distances[i] = ranked[i].first;
      indices[i] = ranked[i].second;
    }
  }

  template <class Result>
  void find(Result& result, const Vec3& query) const {
    Scalar dists[3] = {0, 0, 0};
    Scalar mindist = 0;
    for (int d = 0; d < 3; ++d) {
      const Scalar v = query[d];
      if (v < kd.tree.root_bbox[d].low)
        dists[d] = (v - kd.tree.root_bbox[d].low) * (v - kd.tree.root_bbox[d].low);
      if (v > kd.tree.root_bbox[d].high)
        dists[d] = (v - kd.tree.root_bbox[d].high) * (v - kd.tree.root_bbox[d].high);
      mindist += dists[d];
    }
    search(kd.tree.root_node, query.data(), mindist, dists, result);
  }

  template <class Result>
  void search(const detail::KdTree::Node* node, const Scalar* q, Scalar mindist, Scalar* dists,
              Result& result) const {
    if (node->child1 == nullptr && node->child2 == nullptr) {
      // Distances of a whole chunk first (a loop the compiler vectorizes), then the few below
      // the bound go to the result set, whose bound tightens as they arrive.
      constexpr std::size_t kChunk = 32;
      Scalar d2[kChunk];
      for (std::size_t begin = node->node_type.lr.left; begin < node->node_type.lr.right;
           begin += kChunk) {
        const std::size_t count = std::min(kChunk, node->node_type.lr.right - begin);
        const Scalar* x = kd.coordinates[0] + begin;
        const Scalar* y = kd.coordinates[1] + begin;
        const Scalar* z = kd.coordinates[2] + begin;
        for (std::size_t j = 0; j < count; ++j) {
          const Scalar dx = q[0] - x[j], dy = q[1] - y[j], dz = q[2] - z[j];
          d2[j] = dx * dx + dy * dy + dz * dz;
        }
        Scalar worst = result.worstDist();
        for (std::size_t j = 0; j < count; ++j) {
          if (d2[j] < worst) {
            result.addPoint(d2[j], Index(begin + j));
            worst = result.worstDist();
          }
        }
      }
      return;
    }
    const int cut = node->node_type.sub.divfeat;
    const Scalar v = q[cut];
    const Scalar diff_low = v - node->node_type.sub.divlow;
    const Scalar diff_high = v - node->node_type.sub.divhigh;
    const detail::KdTree::Node* near_child;
    const detail::KdTree::Node* far_child;
    Scalar cut_distance;
    if (diff_low + diff_high < 0) {
      near_child = node->child1;
      far_child = node->child2;
      cut_distance = diff_high * diff_high;
    } else {
      near_child = node->child2;
      far_child = node->child1;
      cut_distance = diff_low * diff_low;
    }
    search(near_child, q, mindist, dists, result);
    const Scalar saved = dists[cut];
    mindist = mindist + cut_distance - saved;
    dists[cut] = cut_distance;
    if (mindist <= result.worstDist()) search(far_child, q, mindist, dists, result);
    dists[cut] = saved;
  }


  const std::vector<Vec3>& positions;
  detail::OrderedKdTree kd;
  Counters queries;
  /// mean_knn_radius results by k.
  mutable std::mutex memo_mutex;
  mutable std::vector<std::pair<std::size_t, Scalar>> mean_radius_memo;

  bool recall(std::size_t k, Scalar& mean) const {
    const std::lock_guard<std::mutex> lock(memo_mutex);
    for (const auto& [kk, m] : mean_radius_memo) {
      if (kk == k) {
        mean = m;
        return true;
      }
    }
    return false;
  }
  void remember(std::size_t k, Scalar mean) const {
    const std::lock_guard<std::mutex> lock(memo_mutex);
    for (const auto& entry : mean_radius_memo) {
      if (entry.first == k) return;
    }
    mean_radius_memo.emplace_back(k, mean);
  }
};

KnnIndex::KnnIndex(const std::vector<Vec3>& positions, const KnnOptions& options)
    : impl_(std::make_unique<Impl>(positions, options)) {}
KnnIndex::~KnnIndex() = default;
KnnIndex::KnnIndex(KnnIndex&&) noexcept = default;
KnnIndex& KnnIndex::operator=(KnnIndex&&) noexcept = default;

void KnnIndex::knn(const Vec3& query, std::size_t k, std::vector<Index>& indices,
                   std::vector<Scalar>& squared_distances) const {
  impl_->nearest(query, k, std::numeric_limits<Scalar>::infinity(), indices, squared_distances);
}

void KnnIndex::knn_within(const Vec3& query, std::size_t k, Scalar bound_squared,
                          std::vector<Index>& indices,
                          std::vector<Scalar>& squared_distances) const {
  constexpr Scalar kNoBound = std::numeric_limits<Scalar>::infinity();
  const Scalar bound = bound_squared >= 0 ? bound_squared : kNoBound;  // NaN and < 0: no bound
  // A wrong hint (fewer than k points within it) leaves the set short: answer without it.
  if (!impl_->nearest(query, k, bound, indices, squared_distances) && bound < kNoBound) {
    impl_->nearest(query, k, kNoBound, indices, squared_distances);
  }
}

void KnnIndex::radius_unordered(const Vec3& query, Scalar radius, std::vector<Index>& indices,
                                std::vector<Scalar>& squared_distances) const {
  impl_->queries.add();
  total_queries.add();
  indices.clear();
  squared_distances.clear();
  if (impl_->positions.empty() || !(radius >= 0)) return;
  // L2_Simple_Adaptor compares squared distances.
  RadiusResult result(radius * radius, indices, squared_distances, impl_->kd.original.data());
  impl_->find(result, query);
}

void KnnIndex::radius(const Vec3& query, Scalar radius, std::vector<Index>& indices,
                      std::vector<Scalar>& squared_distances) const {
  radius_unordered(query, radius, indices, squared_distances);
  const std::size_t n = indices.size();
  thread_local std::vector<std::pair<Scalar, Index>> matches;
  matches.resize(n);
  for (std::size_t i = 0; i < n; ++i) matches[i] = {squared_distances[i], indices[i]};
  std::sort(matches.begin(), matches.end());
  for (std::size_t i = 0; i < n; ++i) {
    squared_distances[i] = matches[i].first;
    indices[i] = matches[i].second;
  }
}

std::size_t KnnIndex::size() const { return impl_->positions.size(); }
const std::vector<Vec3>& KnnIndex::positions() const { return impl_->positions; }
const std::vector<Index>& KnnIndex::tree_order() const { return impl_->kd.original; }
std::size_t KnnIndex::query_count() const { return impl_->queries.total(); }

Scalar KnnIndex::mean_knn_radius(std::size_t k) const {
  const std::size_t n = size();
  if (n == 0) return 0;
  Scalar mean = 0;
  if (impl_->recall(k, mean)) return mean;
  std::vector<Scalar> radii(n);
#pragma omp parallel
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    // In tree order, for locality.
#pragma omp for schedule(dynamic, 512)
    for (std::size_t t = 0; t < n; ++t) {
      const Index i = impl_->kd.original[t];
      knn(impl_->positions[i], k, idx, d2);
      radii[i] = d2.empty() ? 0 : std::sqrt(d2.back());
    }
  }
  // Summed in index order so the result does not depend on the thread count.
  mean = std::accumulate(radii.begin(), radii.end(), Scalar(0)) / Scalar(n);
  impl_->remember(k, mean);
  return mean;
}

void detail::remember_mean_knn_radius(const KnnIndex& index, std::size_t k, Scalar mean) {
  if (index.size() > 0) index.impl_->remember(k, mean);
}

std::size_t total_knn_query_count() { return total_queries.total(); }
void reset_total_knn_query_count() { total_queries.reset(); }

}  // namespace mps
