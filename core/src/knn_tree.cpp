// PointTree's build (knn_tree.h): nanoflann's tree, its top levels built as OpenMP tasks, then
// the positions copied in tree order.

#include "knn_tree.h"

#include <algorithm>

namespace mps::detail {
namespace {

/// Trees over fewer points are built on one thread (a task costs more than it saves there).
constexpr std::size_t kParallelBuildMinPoints = 16384;
/// Levels of the tree whose two subtrees are built as separate tasks (up to 2^depth of them).
constexpr int kParallelBuildDepth = 4;

}  // namespace

PointTree::PointTree(const std::vector<Vec3>& positions, const std::vector<Index>* ids,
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

std::size_t PointTree::bytes() const {
  return ordered.capacity() * sizeof(Scalar) +
         (original.capacity() + tree.vAcc.capacity()) * sizeof(Index) +
         size() / std::max<std::size_t>(1, tree.m_leaf_max_size / 2) * 2 * sizeof(Tree::Node);
}

/// nanoflann's buildIndex(), with the subtrees of the first kParallelBuildDepth levels built as
/// OpenMP tasks. divide() repeats nanoflann 1.4's divideTree step for step (middleSplit_ on the
/// node's own range of vAcc, the same leaf and bounding-box rules), and a subtree depends only
/// on its range, so the tree is the one buildIndex() builds, for any thread count. Nodes come
/// from one pool per task (nanoflann's PooledAllocator is not thread-safe); the tree's own pool
/// stays empty.
void PointTree::build_tree() {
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
Tree::Node* PointTree::divide(std::size_t left, std::size_t right, Tree::BoundingBox& bbox,
                              int depth, std::size_t slot) {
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

}  // namespace mps::detail
