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

#include <nanoflann.hpp>

#include "mps/error.h"

// Query speed. nanoflann's leaves are ranges of its permutation vAcc; read through it, a leaf scan
// jumps across the whole positions array (one cache miss per point on 10^5+ points). After the
// build we copy the positions in tree order, one array per coordinate, so a leaf is three
// contiguous runs of doubles whose distances the compiler computes two at a time; results are
// mapped back to the caller's indices by the result sets below. The tree itself (its splits and
// leaves) is nanoflann's, unchanged; Impl::search walks it as nanoflann's searchLevel does, but
// over that layout and with the result set's bound re-read after each insertion (k = 20 on
// happy-1m: 1.32 -> 1.16 us per query, the same answers).
//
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

/// nanoflann dataset adaptor over a flat array of xyz doubles: the caller's positions, which only
/// the build reads (through vAcc). Searches run in Impl::find over the tree-order copy; nanoflann's
/// own findNeighbors must not be called once vAcc is the identity.
struct FlatAdaptor {
  const Scalar* xyz = nullptr;
  std::size_t count = 0;
  std::size_t kdtree_get_point_count() const { return count; }
  Scalar kdtree_get_pt(std::size_t i, std::size_t dim) const { return xyz[3 * i + dim]; }
  template <class BBox>
  bool kdtree_get_bbox(BBox& /*bb*/) const {
    return false;
  }
};
static_assert(sizeof(Vec3) == 3 * sizeof(Scalar), "Vec3 must be three packed scalars");

using Tree = nanoflann::KDTreeSingleIndexAdaptor<
    nanoflann::L2_Simple_Adaptor<Scalar, FlatAdaptor, Scalar, Index>, FlatAdaptor, 3, Index>;

/// Trees over fewer points are built on one thread (a task costs more than it saves there).
constexpr std::size_t kParallelBuildMinPoints = 16384;
/// Levels of the tree whose two subtrees are built as separate tasks (up to 2^depth of them).
constexpr int kParallelBuildDepth = 4;

/// Upper bound nanoflann compares candidates and cells against: a little above the k-th squared
/// distance d (2^-40 relative, thousands of ulps), so that a point at exactly d (a tie) is still
/// offered to addPoint, and a cell that rounding puts a few ulps beyond d is still visited.
inline Scalar tie_margin(Scalar d) {
  return d + d * Scalar(0x1p-40) + std::numeric_limits<Scalar>::min();
}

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

/// One kd-tree over a list of points (all of a positions array, or some of them), immutable once
/// built: queries read its own copy of the coordinates, never the caller's positions, so a tree
/// outlives the array it was built from and can be shared by the indices of later versions.
class PointTree {
 public:
  /// Over positions[ids[i]], or over every position when `ids` is null. original() maps tree
  /// order to those caller's indices. Build it where it stays (make_shared): nanoflann's tree
  /// holds a reference to the adaptor member.
  PointTree(const std::vector<Vec3>& positions, const std::vector<Index>* ids,
            std::size_t leaf_max_size)
      : tree(3, adaptor,
             nanoflann::KDTreeSingleIndexAdaptorParams(
                 std::max<std::size_t>(1, leaf_max_size),
                 nanoflann::KDTreeSingleIndexAdaptorFlags::SkipInitialBuildIndex)) {
    // The build reads the points through the adaptor: the caller's array, or a gathered copy.
    std::vector<Vec3> gathered;
    const Vec3* source = positions.data();
    std::size_t n = positions.size();
    if (ids != nullptr) {
      gathered.resize(ids->size());
      for (std::size_t i = 0; i < ids->size(); ++i) gathered[i] = positions[(*ids)[i]];
      source = gathered.data();
      n = gathered.size();
    }
    adaptor = {n == 0 ? nullptr : source->data(), n};
    if (n == 0) return;
    build_tree();
    // Tree order: leaf [left, right) becomes coordinates[d][left .. right).
    std::vector<Index>& order = tree.vAcc;
    original.assign(order.begin(), order.end());
    ordered.resize(3 * n);
    for (int d = 0; d < 3; ++d) coordinates[d] = ordered.data() + std::size_t(d) * n;
#pragma omp parallel for schedule(static) if (n > kParallelBuildMinPoints)
    for (std::ptrdiff_t si = 0; si < std::ptrdiff_t(n); ++si) {
      const auto i = std::size_t(si);
      const Vec3& x = source[original[i]];
      ordered[i] = x.x();
      ordered[n + i] = x.y();
      ordered[2 * n + i] = x.z();
      order[i] = Index(i);
      if (ids != nullptr) original[i] = (*ids)[original[i]];
    }
    adaptor = {nullptr, n};  // the source may go now: nothing reads through the adaptor again
  }
  PointTree(const PointTree&) = delete;
  PointTree& operator=(const PointTree&) = delete;

  std::size_t size() const { return original.size(); }
  /// Tree order -> caller's index.
  const std::vector<Index>& order() const { return original; }
  /// Heap bytes held (coordinates, maps, nodes; roughly).
  std::size_t bytes() const {
    return ordered.capacity() * sizeof(Scalar) +
           (original.capacity() + tree.vAcc.capacity()) * sizeof(Index) +
           size() / std::max<std::size_t>(1, tree.m_leaf_max_size / 2) * 2 * sizeof(Tree::Node);
  }

  /// nanoflann's findNeighbors (computeInitialDistances, then searchLevel with eps = 0) over the
  /// per-coordinate arrays. Distances are summed as L2_Simple_Adaptor sums them, so results are
  /// bit for bit those of nanoflann's search.
  template <class Result>
  void find(Result& result, const Vec3& query) const {
    if (original.empty()) return;
    result.tree(original.data(), nullptr);
    find_skipping(result, query, nullptr);
  }
  /// find() that never reports the points whose skip[caller's index] is non-zero.
  template <class Result>
  void find_skipping(Result& result, const Vec3& query, const std::uint8_t* skip) const {
    if (original.empty()) return;
    result.tree(original.data(), skip);
    Scalar dists[3] = {0, 0, 0};
    Scalar mindist = 0;
    for (int d = 0; d < 3; ++d) {
      const Scalar v = query[d];
      if (v < tree.root_bbox[d].low)
        dists[d] = (v - tree.root_bbox[d].low) * (v - tree.root_bbox[d].low);
      if (v > tree.root_bbox[d].high)
        dists[d] = (v - tree.root_bbox[d].high) * (v - tree.root_bbox[d].high);
      mindist += dists[d];
    }
    search(tree.root_node, query.data(), mindist, dists, result);
  }

 private:
  template <class Result>
  void search(const Tree::Node* node, const Scalar* q, Scalar mindist, Scalar* dists,
              Result& result) const {
    if (node->child1 == nullptr && node->child2 == nullptr) {
      // Distances of a whole chunk first (a loop the compiler vectorizes), then the few below
      // the bound go to the result set, whose bound tightens as they arrive.
      constexpr std::size_t kChunk = 32;
      Scalar d2[kChunk];
      for (std::size_t begin = node->node_type.lr.left; begin < node->node_type.lr.right;
           begin += kChunk) {
        const std::size_t count = std::min(kChunk, node->node_type.lr.right - begin);
        const Scalar* x = coordinates[0] + begin;
        const Scalar* y = coordinates[1] + begin;
        const Scalar* z = coordinates[2] + begin;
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
    const Tree::Node* near_child;
    const Tree::Node* far_child;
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

  /// nanoflann's buildIndex(), with the subtrees of the first kParallelBuildDepth levels built as
  /// OpenMP tasks. divide() repeats nanoflann 1.4's divideTree step for step (middleSplit_ on the
  /// node's own range of vAcc, the same leaf and bounding-box rules), and a subtree depends only
  /// on its range, so the tree is the one buildIndex() builds, for any thread count. Nodes come
  /// from one pool per task (nanoflann's PooledAllocator is not thread-safe); the tree's own pool
  /// stays empty.
  void build_tree() {
    tree.m_size = adaptor.count;
    tree.m_size_at_index_build = tree.m_size;
    tree.init_vind();
    tree.computeBoundingBox(tree.root_bbox);
    const bool parallel = adaptor.count > kParallelBuildMinPoints;
    pools.resize(parallel ? (std::size_t(1) << (kParallelBuildDepth + 1)) - 1 : 1);
    for (auto& pool : pools) pool = std::make_unique<nanoflann::PooledAllocator>();
    if (parallel) {
#pragma omp parallel
#pragma omp single
      tree.root_node = divide(0, tree.m_size, tree.root_bbox, 0, 0);
    } else {
      tree.root_node = divide(0, tree.m_size, tree.root_bbox, kParallelBuildDepth, 0);
    }
  }

  /// divideTree of nanoflann 1.4 over vAcc[left, right). While depth < kParallelBuildDepth,
  /// `slot` numbers the node in a complete binary tree (children 2 slot + 1 and 2 slot + 2) and
  /// picks the pool of its task; deeper nodes stay in their ancestor's pool. A serial build starts
  /// at that depth, with one pool.
  Tree::Node* divide(std::size_t left, std::size_t right, Tree::BoundingBox& bbox, int depth,
                     std::size_t slot) {
    nanoflann::PooledAllocator& pool = *pools[slot];
    Tree::Node* node = pool.template allocate<Tree::Node>();
    const std::vector<Index>& vacc = tree.vAcc;
    if (right - left <= tree.m_leaf_max_size) {
      node->child1 = node->child2 = nullptr;
      node->node_type.lr.left = left;
      node->node_type.lr.right = right;
      for (int d = 0; d < 3; ++d) {
        bbox[d].low = bbox[d].high = tree.dataset_get(tree, vacc[left], d);
      }
      for (std::size_t k = left + 1; k < right; ++k) {
        for (int d = 0; d < 3; ++d) {
          const Scalar v = tree.dataset_get(tree, vacc[k], d);
          if (bbox[d].low > v) bbox[d].low = v;
          if (bbox[d].high < v) bbox[d].high = v;
        }
      }
      return node;
    }
    Tree::Offset idx = 0;
    Tree::Dimension cutfeat = 0;
    Scalar cutval = 0;
    tree.middleSplit_(tree, left, right - left, idx, cutfeat, cutval, bbox);
    node->node_type.sub.divfeat = cutfeat;
    Tree::BoundingBox left_bbox(bbox);
    left_bbox[cutfeat].high = cutval;
    Tree::BoundingBox right_bbox(bbox);
    right_bbox[cutfeat].low = cutval;
    const bool spawn = depth < kParallelBuildDepth;
    const std::size_t left_slot = spawn ? 2 * slot + 1 : slot;
    const std::size_t right_slot = spawn ? 2 * slot + 2 : slot;
    if (spawn && right - left > kParallelBuildMinPoints) {
#pragma omp task default(shared)
      node->child1 = divide(left, left + idx, left_bbox, depth + 1, left_slot);
      node->child2 = divide(left + idx, right, right_bbox, depth + 1, right_slot);
#pragma omp taskwait
    } else {
      node->child1 = divide(left, left + idx, left_bbox, depth + 1, left_slot);
      node->child2 = divide(left + idx, right, right_bbox, depth + 1, right_slot);
    }
    node->node_type.sub.divlow = left_bbox[cutfeat].high;
    node->node_type.sub.divhigh = right_bbox[cutfeat].low;
    for (int d = 0; d < 3; ++d) {
      bbox[d].low = std::min(left_bbox[d].low, right_bbox[d].low);
      bbox[d].high = std::max(left_bbox[d].high, right_bbox[d].high);
    }
    return node;
  }

  std::vector<Scalar> ordered;  ///< positions in tree order: all x, then all y, then all z
  const Scalar* coordinates[3] = {nullptr, nullptr, nullptr};  ///< the three runs of `ordered`
  std::vector<Index> original;  ///< tree order -> caller's index
  FlatAdaptor adaptor;          ///< the build's source; empty afterwards
  /// The tree's nodes (see build_tree); declared before the tree, so they outlive it.
  std::vector<std::unique_ptr<nanoflann::PooledAllocator>> pools;
  Tree tree;
};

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
    queries.add();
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
  mutable Counters queries;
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
std::size_t KnnIndex::query_count() const { return impl_->queries.total(); }
std::size_t KnnIndex::stale_count() const { return impl_->stale_ids.size(); }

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

void detail::remember_mean_knn_radius(const KnnIndex& index, std::size_t k, Scalar mean) {
  if (index.size() > 0) index.impl_->remember(k, mean);
}

std::size_t total_knn_query_count() { return total_queries.total(); }
void reset_total_knn_query_count() { total_queries.reset(); }

}  // namespace mps
