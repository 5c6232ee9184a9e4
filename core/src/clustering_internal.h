#pragma once
// The steps of Lambda (Section 4.1), internal to mps_core. cluster_downsample (clustering.cpp)
// runs them in order:
//   hierarchical_clustering   cluster_split.cpp           Pauly, Gross, Kobbelt 2002
//   refine_clusters           cluster_refinement.cpp      the neighbourhood condition's splits
//     test_centroid           neighbourhood_condition.cpp the test, and where it may split
//     CentroidNeighbours      centroid_neighbours.cpp     kNN among the changing centroids
//   move_boundary_centroids   boundary_centroids.cpp      beyond the paper: open boundaries
//
// Points live in one array of items that the recursive splits partition in place, so every cluster
// is a contiguous range of it; a split replaces a range by its two halves. Cluster order is the
// order of the ranges, which makes the whole operator deterministic and independent of the thread
// count (parallel work only ever touches disjoint ranges, merged in order).

#include <array>
#include <cstddef>
#include <memory>
#include <utility>
#include <vector>

#include "mps/clustering.h"
#include "mps/knn.h"
#include "weighted_covariance.h"

namespace mps::detail {

/// A point as the splits move it: position and input index (32 bytes; the normals stay in the
/// input, read through id, so that the partitions move less memory).
struct ClusterItem {
  // Left uninitialized on purpose: the array of 10^6 items is filled in parallel right away, and
  // zero-filling it first costs as much as a clustering level.
  ClusterItem() {}  // NOLINT(modernize-use-equals-default)
  ClusterItem(const Vec3& p_, Index id_) : p(p_), id(id_) {}
  Vec3 p;
  Index id;
};

using ClusterItems = std::vector<ClusterItem>;

/// A cluster: the items [begin, end).
struct ClusterRange {
  std::size_t begin;
  std::size_t end;
  std::size_t size() const { return end - begin; }
};

/// Centroid, normalized average normal and radius (farthest member from the centroid).
struct Centroid {
  Vec3 p;
  Vec3 n;
  Scalar radius;
};

// ---- cluster_split.cpp: the hierarchical clustering of Pauly et al. 2002 ----------------------

struct HierarchicalClustering {
  std::vector<ClusterRange> clusters;  ///< the leaves, in range order
  /// Beyond the paper: clusters of at most max_cluster_size points split all the same, by their
  /// normals, because a member's normal opposes their mean (ClusteringOptions::split_incoherent).
  std::size_t incoherent_splits = 0;
};

/// Splits items (all of them, in place) until every range is a leaf: at most max_cluster_size
/// points with coherent normals, or a single point.
HierarchicalClustering hierarchical_clustering(ClusterItems& items,
                                               const std::vector<Vec3>& normals,
                                               const ClusteringOptions& options);

/// One binary split of a cluster: spatial (Pauly et al.), or by its normals where they are
/// incoherent (see HierarchicalClustering::incoherent_splits).
struct ClusterSplit {
  ClusterRange first;
  ClusterRange second;
  bool by_normals = false;
};
ClusterSplit split_cluster(ClusterItems& items, const std::vector<Vec3>& normals, ClusterRange r,
                           const ClusteringOptions& options);

Centroid centroid_of(const ClusterItems& items, const std::vector<Vec3>& normals, ClusterRange r);

// ---- neighbourhood_condition.cpp: the test of Section 4.1 --------------------------------------

/// min_j n_j . n_x > tau, or lambda0 / lambda1 < nu over the sorted neighbourhood nb of x.
bool condition_holds(const Vec3& x, const Vec3& n_x, const std::vector<Vec3>& positions,
                     const std::vector<Vec3>& normals, const std::vector<Neighbour>& nb,
                     const ClusteringOptions& options);

/// Reusable buffers of the input test, one per thread (no allocation per centroid once warm).
struct InputTestScratch {
  std::vector<std::pair<Scalar, Index>> candidates;  // (d2, item slot), then sorted
  std::vector<Vec3> positions;
  std::vector<Vec3> normals;
  std::vector<Neighbour> nb;
};

/// The outcome of the test at one centroid.
struct CentroidTest {
  bool fails = false;        ///< its neighbourhood among the centroids fails the condition
  /// ... and so does the input around it (ClusteringOptions::refine_only_where_input_holds).
  bool input_fails = false;
};

/// What the set of clusters looks like to the test: the items, their normals, the clusters, and
/// the centroids (positions and normals, one per cluster) that the neighbourhoods index.
struct ClusterView {
  const ClusterItems& items;
  const std::vector<Vec3>& normals;
  const std::vector<ClusterRange>& clusters;
  const PointSet& centroids;
};

/// The test at centroid c over its sorted neighbourhood nb among the centroids, and where it
/// fails, on the input around it.
CentroidTest test_centroid(const ClusterView& view, std::size_t c, const std::vector<Neighbour>& nb,
                           const ClusteringOptions& options, InputTestScratch& scratch);

/// Whether refinement splits a cluster: it fails both tests and is not a singleton (the paper's
/// |C_i| = 1 exception).
inline bool splittable(const CentroidTest& t, std::size_t cluster_size) {
  return t.fails && cluster_size > 1 && !t.input_fails;
}

// ---- centroid_neighbours.cpp: kNN among centroids that refinement keeps changing ---------------

/// The current centroids' k-neighbourhoods without a kd-tree over all of them every round: a base
/// tree (over the centroids of the round that last rebuilt it; the entries of clusters split since
/// are skipped) plus a small tree over the centroids created since, merged by (distance, current
/// index). The answers are those of a fresh tree over the current centroids.
class CentroidNeighbours {
 public:
  static constexpr Index kNone = ~Index(0);

  CentroidNeighbours() = default;
  CentroidNeighbours(const CentroidNeighbours&) = delete;  // the trees reference the members
  CentroidNeighbours& operator=(const CentroidNeighbours&) = delete;
  /// A new base tree over (a copy of) `positions`, entry c = centroid c.
  void rebuild(const std::vector<Vec3>& positions);
  /// The current centroids: base_of[c] is the base entry of centroid c, or kNone for the ones
  /// created since the base was built. `positions` must outlive the next update.
  void update(const std::vector<Vec3>& positions, const std::vector<Index>& base_of);

  /// The min(k, size, kMaxNeighbours) nearest current centroids of x, sorted, distances
  /// recomputed. `idx` and `d2` are scratch.
  void query(const Vec3& x, std::size_t k, std::vector<Index>& idx, std::vector<Scalar>& d2,
             std::vector<Neighbour>& nb) const;

  /// The centroids j that one of the `tagged` (about to split) clusters s reaches:
  /// |c_j - c_s| <= R_j + r_s (R_j = knn_radius[j], r_s = info[s].radius), tagged ones excluded.
  std::vector<char> reached_by(const std::vector<char>& tagged, const std::vector<Centroid>& info,
                               const std::vector<Scalar>& knn_radius) const;

 private:
  std::vector<Vec3> base_positions_;
  std::unique_ptr<KnnIndex> base_;
  std::vector<Index> base_to_current_;
  std::vector<Vec3> extra_positions_;
  std::vector<Index> extra_to_current_;
  std::unique_ptr<KnnIndex> extra_;
  const std::vector<Vec3>* current_ = nullptr;
  std::size_t dead_ = 0;  ///< base entries of split clusters
};

/// The same reach test over fixed trees: the centroids j (positions `positions`, indexed by
/// `index`) reached by some `moved` centroid s with reach info[s].radius (see
/// move_boundary_centroids).
std::vector<char> reached_by(const std::vector<char>& moved, const std::vector<Centroid>& info,
                             const std::vector<Scalar>& knn_radius,
                             const std::vector<Vec3>& positions, const KnnIndex& index);

// ---- cluster_refinement.cpp: Section 4.1's splits of the failing clusters ----------------------

/// Refinement's outcome: the clusters, and per cluster its centroid, its test, the distance to its
/// k-th neighbouring centroid and (with boundaries) its outward direction.
struct RefinedClusters {
  std::vector<ClusterRange> clusters;
  std::vector<Centroid> info;
  std::vector<CentroidTest> tests;
  std::vector<Scalar> knn_radius;
  std::vector<Vec3> outward;  ///< boundary_direction of each centroid; empty without boundaries
  PointSet centroids;         ///< info's positions and normals
  int rounds = 0;
  std::size_t splits = 0;
  std::size_t incoherent_splits = 0;  ///< of those, by normals (see split_cluster)
  bool budget_reached = false;
};

RefinedClusters refine_clusters(ClusterItems& items, const std::vector<Vec3>& normals,
                                std::vector<ClusterRange> clusters,
                                const ClusteringOptions& options);

// ---- boundary_centroids.cpp: beyond the paper, clusters on an open boundary ------------------

/// Precomputed form of ClusteringOptions::boundary_gap.
struct BoundaryGap {
  explicit BoundaryGap(Scalar gap);
  Scalar key;  ///< the gap's diamond angle (see boundary_direction)
};

/// The outward direction of a centroid on the boundary of the sampled surface, or zero: the
/// bisector of the largest angular gap of its neighbourhood nb (itself excluded) around x in the
/// plane normal to n_x, when that gap exceeds `gap`. `fan` is scratch.
Vec3 boundary_direction(const Vec3& x, const Vec3& n_x, const std::vector<Vec3>& positions,
                        const std::vector<Neighbour>& nb, const BoundaryGap& gap,
                        std::vector<std::array<Scalar, 3>>& fan);

struct BoundaryMoves {
  std::size_t moved = 0;   ///< centroids at their cluster's outer extent
  std::size_t undone = 0;  ///< moves undone because they made a neighbour fail the test
};

/// Moves refined.centroids of the boundary clusters to their outer extent along refined.outward,
/// then undoes the moves that break what refinement established (ClusteringOptions::boundary_gap).
BoundaryMoves move_boundary_centroids(const ClusterItems& items, const std::vector<Vec3>& normals,
                                      RefinedClusters& refined, const ClusteringOptions& options);

}  // namespace mps::detail
