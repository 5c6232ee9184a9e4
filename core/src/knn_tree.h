#pragma once
// The kd-tree behind KnnIndex (knn.h): nanoflann's tree, built in parallel, searched over a copy
// of the positions in tree order. Internal to mps_core.
//
// Query speed. nanoflann's leaves are ranges of its permutation vAcc; read through it, a leaf scan
// jumps across the whole positions array (one cache miss per point on 10^5+ points). After the
// build we copy the positions in tree order, one array per coordinate, so a leaf is three
// contiguous runs of doubles whose distances the compiler computes two at a time; results are
// mapped back to the caller's indices by the result sets of knn.cpp. The tree itself (its splits
// and leaves) is nanoflann's, unchanged; PointTree::search walks it as nanoflann's searchLevel
// does, but over that layout and with the result set's bound re-read after each insertion.

#include <cstddef>
#include <cstdint>
#include <limits>
#include <memory>
#include <utility>
#include <vector>

#include <nanoflann.hpp>

#include "mps/types.h"

namespace mps::detail {

/// nanoflann dataset adaptor over a flat array of xyz doubles: the caller's positions, which only
/// the build reads (through vAcc). Searches run in PointTree::search over the tree-order copy;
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

using Tree = nanoflann::KDTreeSingleIndexAdaptor<
    nanoflann::L2_Simple_Adaptor<Scalar, FlatAdaptor, Scalar, Index>, FlatAdaptor, 3, Index>;

/// Upper bound nanoflann compares candidates and cells against: a little above the k-th squared
/// distance d (2^-40 relative, thousands of ulps), so that a point at exactly d (a tie) is still
/// offered to addPoint, and a cell that rounding puts a few ulps beyond d is still visited.
inline Scalar tie_margin(Scalar d) {
  return d + d * Scalar(0x1p-40) + std::numeric_limits<Scalar>::min();
}

/// The squared distance every search compares, summed as L2_Simple_Adaptor sums it.
inline Scalar tree_distance(const Scalar* q, Scalar x, Scalar y, Scalar z) {
  const Scalar dx = q[0] - x, dy = q[1] - y, dz = q[2] - z;
  return dx * dx + dy * dy + dz * dz;
}

/// One kd-tree over a list of points (all of a positions array, or some of them), immutable once
/// built: queries read its own copy of the coordinates, never the caller's positions, so a tree
/// outlives the array it was built from and can be shared by the indices of later versions.
class PointTree {
 public:
  /// Over positions[ids[i]], or over every position when `ids` is null. order() maps tree
  /// order to those caller's indices. Build it where it stays (make_shared): nanoflann's tree
  /// holds a reference to the adaptor member.
  PointTree(const std::vector<Vec3>& positions, const std::vector<Index>* ids,
            std::size_t leaf_max_size);
  PointTree(const PointTree&) = delete;
  PointTree& operator=(const PointTree&) = delete;

  std::size_t size() const { return original.size(); }
  /// Tree order -> caller's index.
  const std::vector<Index>& order() const { return original; }
  /// Heap bytes held (coordinates, maps, nodes; roughly).
  std::size_t bytes() const;

  /// nanoflann's findNeighbors (computeInitialDistances, then searchLevel with eps = 0) over the
  /// per-coordinate arrays. Distances are summed as L2_Simple_Adaptor sums them, so results are
  /// bit for bit those of nanoflann's search. Result: a set with tree(original, skip),
  /// worstDist() and addPoint(d2, tree position).
  template <class Result>
  void find(Result& result, const Vec3& query) const {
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
        for (std::size_t j = 0; j < count; ++j) d2[j] = tree_distance(q, x[j], y[j], z[j]);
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

  void build_tree();
  Tree::Node* divide(std::size_t left, std::size_t right, Tree::BoundingBox& bbox, int depth,
                     std::size_t slot);

  std::vector<Scalar> ordered;  ///< positions in tree order: all x, then all y, then all z
  const Scalar* coordinates[3] = {nullptr, nullptr, nullptr};  ///< the three runs of `ordered`
  std::vector<Index> original;  ///< tree order -> caller's index
  FlatAdaptor adaptor;          ///< the build's source; empty afterwards
  /// The tree's nodes (see build_tree); declared before the tree, so they outlive it.
  std::vector<std::unique_ptr<nanoflann::PooledAllocator>> pools;
  Tree tree;
};

}  // namespace mps::detail
