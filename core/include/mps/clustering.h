#pragma once
// Downsampling operator Lambda (Section 4.1): hierarchical clustering after Pauly, Gross, Kobbelt
// (2002), refined until every centroid's k-neighbourhood among the centroids is a usable local
// patch (no collapse of two facing sheets or of a thin crease, Figure 2).

#include <cstddef>
#include <vector>

#include "mps/mls.h"
#include "mps/point_set.h"

namespace mps {

struct ClusteringOptions {
  /// A cluster larger than this is split by the plane through its centroid normal to its largest
  /// covariance eigenvector. Clusters end between about half this and this size; the default
  /// gives 1/3.7 to 1/4 of the points per level before refinement on smooth shapes (the paper's
  /// "factor of 4 or 5"; 4 gave 1/2.9 to 1/3.3), and refinement brings it nearer the paper's
  /// factor of about 3 (Table 1).
  std::size_t max_cluster_size = 5;
  /// Neighbourhood size of the refinement test (same k as the MLS of the next level).
  std::size_t k = 12;
  /// Kernel width of the refinement test's covariance (Eq. 1), as MlsOptions::support_fraction:
  /// the test judges the patch the next level's MLS will fit.
  Scalar support_fraction = MlsOptions{}.support_fraction;
  /// tau: a neighbourhood passes when min_j n_j . n_i > tau ...
  Scalar normal_agreement = 0.5;
  /// ... or when lambda0 / lambda1 < nu (a flat, well-spread neighbourhood).
  Scalar flatness = 0.05;
  /// Rounds of the split-and-recheck loop; a round that tags nothing ends it.
  int max_refinement_rounds = 16;
  /// The refinement's budget (0: none): it never makes more centroids than this. Where more
  /// clusters fail, an evenly spread share of them is split in the last round, and the rest keep
  /// failing (ClusteringResult::failing_after_refinement). coarsen() sets it from
  /// CoarseningOptions::min_reduction, so that refinement cannot decide the hierarchy's depth.
  std::size_t max_centroids = 0;
  /// Split a failing cluster only where the input itself passes the test around it (at the
  /// cluster's member nearest its centroid, over that member's k nearest input points among the
  /// members of the centroid's k neighbouring clusters). Splitting repairs failures that
  /// downsampling caused (Figure 2), not an input whose neighbourhoods already fail (noise thicker
  /// than the spacing, as in the merged Happy Buddha scans), where it would only shrink the level
  /// towards singletons. false: the paper's rule (split every failing cluster of 2+ points).
  bool refine_only_where_input_holds = true;
  /// Beyond the paper: a centroid whose k-neighbourhood among the centroids leaves an angular gap
  /// above this (radians, in its tangent plane) lies on a boundary of the sampled surface, and its
  /// cluster is represented at its outermost extent along the gap's bisector instead of at its
  /// centroid. The coarser level then reaches the finer one's boundary, so the finer points there
  /// keep r inside their base triangle (Section 4.2.3) instead of beyond it. Only centroids that
  /// pass the refinement test, in a patch whose normals all agree within acos(tau), move; a move
  /// that would make any centroid fail the test where refinement left none is undone, so the
  /// neighbourhood condition holds as without the moves. 0: plain centroids. 5 pi / 6: the open
  /// scans' boundaries, fewer false ones in noise (bench/RESULTS.md, "Why the defaults are what
  /// they are").
  Scalar boundary_gap = Scalar(2.6179938779914944);  // 5 pi / 6
  /// Rounds of boundary_gap's recheck (each undoes the moves around the centroids the round
  /// before found broken, and rechecks around those). Only a cap for pathological cascades: undoing
  /// converges, since a move once undone is never made again.
  int max_boundary_passes = 8;
  /// Beyond the paper: a cluster of at most max_cluster_size points is split all the same, by
  /// the plane through its mean normal normal to its normals' principal axis, when a member's
  /// normal opposes their mean (two facing sheets, an inconsistently oriented noisy patch: the
  /// normalized average of such normals means nothing, zero for two facing sheets, Figure 2a).
  /// false: the paper's rule (a cluster small enough is a leaf; refinement alone splits it).
  bool split_incoherent = true;
  /// Beyond the paper (tiled analyses, TilingOptions::clustering_grid): the hierarchical splitting
  /// starts from the cells of a global grid of cubes of this side (faces at multiples of it), each
  /// cell's points split top down on their own, instead of from the whole set. A change of the
  /// points then moves only the clusters of the cells it touches; from the whole set, one new
  /// point moves the first splitting planes and so every cluster (issue 27). 0: the whole set.
  Scalar grid_cell = 0;
};

struct ClusteringResult {
  /// Centroids (boundary clusters at their outer extent, see boundary_gap), with normals =
  /// normalized average of their cluster's normals.
  PointSet centroids;
  /// cluster_of[i] = index of the centroid of input point i.
  std::vector<Index> cluster_of;
  int refinement_rounds = 0;
  std::size_t clusters_split_by_refinement = 0;
  /// Centroids whose neighbourhood still fails the test (single-point clusters cannot split).
  std::size_t failing_after_refinement = 0;
  /// Of those, the ones left unsplit because the input fails there too
  /// (refine_only_where_input_holds).
  std::size_t failing_in_input = 0;
  /// Centroids moved to their cluster's outer extent (ClusteringOptions::boundary_gap).
  std::size_t boundary_centroids = 0;
  /// Moves undone because they made a centroid fail the test where refinement left none.
  std::size_t boundary_moves_undone = 0;
  /// Clusters split by their normals (ClusteringOptions::split_incoherent).
  std::size_t incoherent_splits = 0;
  /// Refinement stopped at ClusteringOptions::max_centroids with clusters still failing.
  bool refinement_budget_reached = false;
};

/// Lambda(P). Needs normals on `points`. Deterministic. Throws InvalidInput if the set is empty
/// or has no normals.
ClusteringResult cluster_downsample(const PointSet& points, const ClusteringOptions& options = {});

/// The attributes of Lambda(P)'s centroids (issue 26): each the mean of its cluster's members'
/// values, every member weighing 1 / |cluster| as in the centroid's position. Colour is averaged
/// in linear light (sRGB decoded, alpha as it is) and encoded back; every mean is rounded to its
/// channel's type (integers to the nearest, so a class label's mean is a number, not a vote).
/// `fine` are P's attributes (validated against cluster_of's size). Throws InvalidInput on a
/// cluster index out of range or an empty cluster.
PointAttributes cluster_attribute_means(const PointAttributes& fine,
                                        const std::vector<Index>& cluster_of,
                                        std::size_t clusters);
PointAttributes cluster_attribute_means(const PointAttributes& fine,
                                        const ClusteringResult& clustering);

/// The refinement condition of Section 4.1 evaluated on one centroid's neighbourhood: true when
/// min normal agreement > tau or lambda0/lambda1 < nu. Exposed for tests.
bool neighbourhood_condition_holds(const PointSet& centroids, Index i, std::size_t k,
                                   Scalar normal_agreement, Scalar flatness);

}  // namespace mps
