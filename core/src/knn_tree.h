#pragma once
// nanoflann's kd-tree of a KnnIndex, built in parallel, with the positions copied in tree order
// (internal to mps_core; knn.cpp queries it). nanoflann is included here and nowhere else.
//
// nanoflann's leaves are ranges of its permutation vAcc; read through it, a leaf scan jumps across
// the whole positions array (one cache miss per point on 10^5+ points). After the build the
// positions are copied in tree order, one array per coordinate, and vAcc becomes the identity.
// The tree itself (its splits and leaves) is nanoflann's, unchanged.

#include <cstddef>
#include <memory>
#include <vector>

#include <nanoflann.hpp>

#include "mps/types.h"

namespace mps::detail {

/// nanoflann dataset adaptor over a flat array of xyz doubles: the caller's positions, which only
/// the build reads (through vAcc). Searches run in KnnIndex::Impl::find over the tree-order copy;
/// nanoflann's own findNeighbors must not be called once vAcc is the identity.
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

using KdTree = nanoflann::KDTreeSingleIndexAdaptor<
    nanoflann::L2_Simple_Adaptor<Scalar, FlatAdaptor, Scalar, Index>, FlatAdaptor, 3, Index>;

/// Trees over fewer points are built on one thread (a task costs more than it saves there).
constexpr std::size_t kParallelBuildMinPoints = 16384;
/// Levels of the tree whose two subtrees are built as separate tasks (up to 2^depth of them).
constexpr int kParallelBuildDepth = 4;

/// The tree and the tree-order copy of the positions it indexes (which must outlive it).
struct OrderedKdTree {
  OrderedKdTree(const std::vector<Vec3>& p, std::size_t leaf_max_size);
  OrderedKdTree(const OrderedKdTree&) = delete;
  OrderedKdTree& operator=(const OrderedKdTree&) = delete;

  const std::vector<Vec3>& positions;
  std::vector<Scalar> ordered;  ///< positions in tree order: all x, then all y, then all z
  const Scalar* coordinates[3] = {nullptr, nullptr, nullptr};  ///< the three runs of `ordered`
  std::vector<Index> original;  ///< tree order -> index into positions
  FlatAdaptor adaptor;
  /// The tree's nodes (see build_tree); declared before the tree, so they outlive it.
  std::vector<std::unique_ptr<nanoflann::PooledAllocator>> pools;
  KdTree tree;

 private:
  void build_tree();
  KdTree::Node* divide(std::size_t left, std::size_t right, KdTree::BoundingBox& bbox, int depth,
                       std::size_t slot);
};

}  // namespace mps::detail
