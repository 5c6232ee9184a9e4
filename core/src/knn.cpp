#include "mps/knn.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <limits>
#include <mutex>
#include <numeric>
#include <iterator>
#include <string>
#include <utility>

#include "knn_internal.h"
#include "knn_tree.h"
#include "mps/check.h"
#include "mps/error.h"

// Ties. nanoflann's own KNNResultSet keeps the first point met at the k-th distance (its leaf
// test is dist < worst), so which of several equidistant points is returned would depend on the
// traversal order. KnnResult orders by (squared distance, caller's index) and reports a worst
// distance a hair above its k-th, so equidistant points still reach it: a query returns the k
// lexicographically smallest (d2, index), whatever the tree's shape.
//
// Updates. An index of edited positions (the updating constructor) keeps the previous index's
// tree, skips the points whose copy in it is stale, and searches a second, small tree built over
// those points' new positions; both feed one result set, so a query returns the k smallest
// (d2, index) over the current positions, as a fresh tree would (the same distances: the same
// coordinates, summed alike). Incremental synthesis uses it: an edit of a region moves a few
// percent of a level, and a fresh tree over 134k points costs more than synthesizing them.

namespace mps {
namespace {

using detail::PointTree;
using detail::tie_margin;

/// k nearest by (d2, original index), sorted, over one or more trees: before each tree's search,
/// tree() names its map from tree order to the caller's indices and the points to skip (stale
/// copies), if any.
class KnnResult {
 public:
  /// `bound`: a squared distance within which at least `capacity` points are known to lie
  /// (infinity when nothing is known); the search prunes by it until the set is full.
  KnnResult(std::size_t capacity, Index* indices, Scalar* d2,
            Scalar bound = std::numeric_limits<Scalar>::infinity())
      : indices_(indices),
        d2_(d2),
        capacity_(capacity),
        worst_(bound < std::numeric_limits<Scalar>::infinity() ? tie_margin(bound) : bound) {}
  void tree(const Index* original, const std::uint8_t* skip) {
    original_ = original;
    skip_ = skip;
  }
  std::size_t size() const { return count_; }
  bool full() const { return count_ == capacity_; }
  Scalar worstDist() const { return worst_; }
  bool addPoint(Scalar dist, Index tree_index) {
    const Index index = original_[tree_index];
    if (skip_ != nullptr && skip_[index] != 0) return true;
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
  const Index* original_ = nullptr;
  const std::uint8_t* skip_ = nullptr;
  std::size_t capacity_;
  std::size_t count_ = 0;
  Scalar worst_;
};

/// Every point with d2 <= radius2, in the caller's indices, in traversal order (tree by tree, as
/// KnnResult).
class RadiusResult {
 public:
  RadiusResult(Scalar radius2, std::vector<Index>& indices, std::vector<Scalar>& d2)
      : radius2_(radius2), bound_(tie_margin(radius2)), indices_(indices), d2_(d2) {}
  void tree(const Index* original, const std::uint8_t* skip) {
    original_ = original;
    skip_ = skip;
  }
  std::size_t size() const { return indices_.size(); }
  bool full() const { return true; }
  Scalar worstDist() const { return bound_; }
  bool addPoint(Scalar dist, Index tree_index) {
    const Index index = original_[tree_index];
    if (dist <= radius2_ && (skip_ == nullptr || skip_[index] == 0)) {
      indices_.push_back(index);
      d2_.push_back(dist);
    }
    return true;
  }

 private:
  Scalar radius2_;
  Scalar bound_;
  std::vector<Index>& indices_;
  std::vector<Scalar>& d2_;
  const Index* original_ = nullptr;
  const std::uint8_t* skip_ = nullptr;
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

/// An index updated with more than this fraction of its points stale gets a tree of its own. A
/// query in the edited region searches both trees, scanning the stale points' old leaves too:
/// about 1 us more on the benchmark VM, against 0.07 us a point for building a fresh tree, and a
/// stale point is queried about twice (its normal, the next level's MLS surface).
constexpr std::size_t kMaxStaleFraction = 8;  // 1/8

}  // namespace

struct KnnIndex::Impl {
  Impl(const std::vector<Vec3>& p, const KnnOptions& o) : positions(p), options(o) {
    if (!p.empty()) base = std::make_shared<const PointTree>(p, nullptr, o.leaf_max_size);
  }

  /// The index of `p`, equal to previous.positions except at `changed`: shares previous's tree.
  Impl(const std::vector<Vec3>& p, const Impl& previous, const std::vector<Index>& changed)
      : positions(p), options(previous.options) {
    const std::size_t n = p.size();
    // Stale: changed now or at an earlier update of the same base tree (sorted, unique).
    std::vector<Index> all;
    all.reserve(previous.stale_ids.size() + changed.size());
    std::merge(previous.stale_ids.begin(), previous.stale_ids.end(), changed.begin(),
               changed.end(), std::back_inserter(all));
    all.erase(std::unique(all.begin(), all.end()), all.end());
    if (all.empty()) {
      base = previous.base;
      return;
    }
    if (!previous.base || all.size() * kMaxStaleFraction > n) {
      if (n > 0) base = std::make_shared<const PointTree>(p, nullptr, options.leaf_max_size);
      return;
    }
    base = previous.base;
    auto mask = std::make_shared<std::vector<std::uint8_t>>(n, 0);
    for (const Index i : all) (*mask)[i] = 1;
    stale = std::move(mask);
    stale_ids = std::move(all);
    overlay = std::make_shared<const PointTree>(p, &stale_ids, options.leaf_max_size);
  }

  std::size_t size() const { return positions.size(); }

  /// Every tree's search into one result: the tree of the stale points' current positions
  /// first, then the base tree without them. In that order a query inside an edited region
  /// finds its neighbours first and prunes the base tree by them; the other order would walk
  /// the base tree far beyond the region for the k points it does not skip.
  template <class Result>
  void find(Result& result, const Vec3& query) const {
    if (!base) return;
    if (overlay) overlay->find(result, query);
    base->find_skipping(result, query, stale ? stale->data() : nullptr);
  }

  /// The min(k, size) nearest of `query` (one counted query), pruned from the start by `bound`
  /// (a squared distance; infinity for none). False when fewer than that many lie within it.
  bool nearest(const Vec3& query, std::size_t k, Scalar bound, std::vector<Index>& indices,
               std::vector<Scalar>& squared_distances) const {
    total_queries.add();
    const std::size_t count = std::min(k, size());
    indices.resize(count);
    squared_distances.resize(count);
    if (count == 0) return true;
    KnnResult result(count, indices.data(), squared_distances.data(), bound);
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
  /// The current positions hold the same coordinates as the trees' copies, summed alike.
  void rank_all(const Vec3& q, std::size_t count, std::vector<Index>& indices,
                std::vector<Scalar>& squared_distances) const {
    const std::size_t n = size();
    std::vector<std::pair<Scalar, Index>> ranked(n);
    for (std::size_t i = 0; i < n; ++i) {
      const Vec3& x = positions[i];
      const Scalar dx = q[0] - x[0], dy = q[1] - x[1], dz = q[2] - x[2];
      const Scalar d2 = dx * dx + dy * dy + dz * dz;
      ranked[i] = {std::isnan(d2) ? std::numeric_limits<Scalar>::infinity() : d2, Index(i)};
    }
    std::partial_sort(ranked.begin(), ranked.begin() + std::ptrdiff_t(count), ranked.end());
    indices.resize(count);
    squared_distances.resize(count);
    for (std::size_t i = 0; i < count; ++i) {
      squared_distances[i] = ranked[i].first;
      indices[i] = ranked[i].second;
    }
  }

  const std::vector<Vec3>& positions;
  KnnOptions options;
  std::shared_ptr<const PointTree> base;  ///< null when empty
  /// Points whose copy in `base` is out of date (1 = stale), and their indices, sorted; null and
  /// empty when base is current.
  std::shared_ptr<const std::vector<std::uint8_t>> stale;
  std::vector<Index> stale_ids;
  std::shared_ptr<const PointTree> overlay;  ///< the stale points at their current positions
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

KnnIndex::KnnIndex(const std::vector<Vec3>& positions, const KnnIndex& previous,
                   const std::vector<Index>& changed) {
  if (positions.size() != previous.size()) {
    throw InvalidInput("KnnIndex: an update of " + std::to_string(previous.size()) +
                       " points to " + std::to_string(positions.size()));
  }
  for (std::size_t j = 0; j < changed.size(); ++j) {
    if (changed[j] >= positions.size() || (j > 0 && changed[j] <= changed[j - 1])) {
      throw InvalidInput("KnnIndex: changed indices must be ascending and in range");
    }
  }
  impl_ = std::make_unique<Impl>(positions, *previous.impl_, changed);
}

KnnIndex::~KnnIndex() = default;
KnnIndex::KnnIndex(KnnIndex&&) noexcept = default;
KnnIndex& KnnIndex::operator=(KnnIndex&&) noexcept = default;

void KnnIndex::knn(const Vec3& query, std::size_t k, std::vector<Index>& indices,
                   std::vector<Scalar>& squared_distances) const {
  impl_->nearest(query, k, std::numeric_limits<Scalar>::infinity(), indices, squared_distances);
  // Callers take the last entry as the k-th neighbour's distance (the MLS support radius).
  MPS_ASSERT(std::is_sorted(squared_distances.begin(), squared_distances.end()),
             "k nearest not in ascending distance");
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
  total_queries.add();
  indices.clear();
  squared_distances.clear();
  if (impl_->positions.empty() || !(radius >= 0)) return;
  // L2_Simple_Adaptor compares squared distances.
  RadiusResult result(radius * radius, indices, squared_distances);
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

std::size_t KnnIndex::size() const { return impl_->size(); }
const std::vector<Vec3>& KnnIndex::positions() const { return impl_->positions; }
const std::vector<Index>& KnnIndex::tree_order() const {
  static const std::vector<Index> kEmpty;
  return impl_->base ? impl_->base->order() : kEmpty;
}

std::size_t KnnIndex::bytes() const {
  std::size_t bytes = sizeof(Impl);
  if (impl_->base) bytes += impl_->base->bytes();
  if (impl_->overlay) bytes += impl_->overlay->bytes();
  if (impl_->stale) bytes += impl_->stale->capacity() + impl_->stale_ids.capacity() * sizeof(Index);
  return bytes;
}

Scalar KnnIndex::mean_knn_radius(std::size_t k) const {
  const std::size_t n = size();
  if (n == 0) return 0;
  Scalar mean = 0;
  if (impl_->recall(k, mean)) return mean;
  std::vector<Scalar> radii(n);
  const std::vector<Index>& order = tree_order();
#pragma omp parallel
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    // In tree order, for locality.
#pragma omp for schedule(dynamic, 512)
    for (std::size_t t = 0; t < n; ++t) {
      const Index i = order[t];
      knn(impl_->positions[i], k, idx, d2);
      radii[i] = d2.empty() ? 0 : std::sqrt(d2.back());
    }
  }
  // Summed in index order so the result does not depend on the thread count.
  mean = std::accumulate(radii.begin(), radii.end(), Scalar(0)) / Scalar(n);
  impl_->remember(k, mean);
  return mean;
}

void KnnIndex::remember_mean_knn_radius(std::size_t k, Scalar mean) const {
  if (size() > 0) impl_->remember(k, mean);
}

std::size_t KnnIndex::stale_count() const { return impl_->stale_ids.size(); }

std::size_t detail::total_knn_query_count() { return total_queries.total(); }
void detail::reset_total_knn_query_count() { total_queries.reset(); }

}  // namespace mps
