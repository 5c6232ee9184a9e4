#pragma once
// Level generation (Section 4.1, Eq. 4): P^{l-1} = Lambda(Phi(P^l)).

#include <cstddef>

#include "mps/clustering.h"
#include "mps/mls.h"

namespace mps {

struct CoarseningOptions {
  ClusteringOptions clustering;
  /// Phi: every point of P^l is projected onto the MLS surface of Lambda(P^l) with this k (a larger
  /// kernel than the detail MLS, so each level removes a frequency band). Smoothing only feeds
  /// Lambda, so its projection is three plane iterations (or 1e-6 h) instead of the detail MLS's
  /// convergence to 1e-8 h: exact reconstruction depends on the details, not on how the coarser
  /// level was found, and three move a point most of the way (bench/RESULTS.md, "Why the defaults
  /// are what they are").
  MlsOptions smoothing{.k = 16,
                       .max_projection_iterations = 3,
                       .projection_tolerance = 1e-6,
                       .accelerate_projection = false};
  /// Refinement's budget (ClusteringOptions::max_centroids): each Lambda keeps at most
  /// 1/min_reduction of the points it downsamples. Clusters of up to 5 points give 3.5 to 4
  /// before refinement; Section 4.1's splits then bring that down to about the paper's factor of 3
  /// (Table 1: 2.98 to 3.06 per level), and where more clusters fail the condition (thin parts,
  /// noise thicker than the spacing, boundaries) the rest keep failing and are counted: the
  /// details' corrections keep reconstruction exact over such a level. 0: no budget (the paper).
  Scalar min_reduction = 3;
};

struct CoarseningResult {
  PointSet smoothed;  ///< Phi(P^l), with the MLS normals at the projections
  /// Lambda(Phi(P^l)): its centroids are P^{l-1}.
  ClusteringResult coarse;
};

/// One coarsening step. `fine` must have normals. Deterministic, parallel.
CoarseningResult coarsen(const PointSet& fine, const CoarseningOptions& options = {});

}  // namespace mps
