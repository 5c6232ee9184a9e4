#pragma once
// Level generation (Section 4.1, Eq. 4): P^{l-1} = Lambda(Phi(P^l)).

#include <cstddef>

#include "mps/clustering.h"
#include "mps/mls.h"

namespace mps {

struct CoarseningOptions {
  ClusteringOptions clustering;
  /// Phi: every point of P^l is projected onto the MLS surface of Lambda(P^l) with this k (a
  /// larger kernel than the detail MLS, so each level removes a frequency band). Smoothing only
  /// feeds Lambda, so its projection is three plane iterations (or 1e-6 h) instead of the detail
  /// MLS's convergence to 1e-8 h: exact reconstruction depends on the details, not on how the
  /// coarser level was found. On noisy scans Psi does not converge anyway (happy-1m: 12 iterations
  /// on average and 56% converged within 16); three move a point most of the way, and the levels
  /// keep their sizes and refinement outcome (happy-1m/8: 44383 / 17113 points against 44424 /
  /// 17250 with 16 iterations).
  MlsOptions smoothing{.k = 16,
                       .max_projection_iterations = 3,
                       .projection_tolerance = 1e-6,
                       .accelerate_projection = false};
  /// Stop after the first Lambda when Lambda(P^l) keeps more than 1/min_support_reduction of the
  /// points (0: never): the caller is going to reject so weak a reduction (see
  /// AnalysisOptions::min_support_reduction). That Lambda's refinement stops as soon as it has
  /// more centroids than that (ClusteringOptions::max_centroids): it could only add more.
  Scalar min_support_reduction = 0;
};

struct CoarseningResult {
  PointSet smoothed;  ///< Phi(P^l), with the MLS normals at the projections; empty if stopped
  /// Lambda(Phi(P^l)): its centroids are P^{l-1}; if stopped, Lambda(P^l) as far as its
  /// refinement went.
  ClusteringResult coarse;
  /// min_support_reduction stopped the step after Lambda(P^l): `coarse` is that clustering (its
  /// refinement perhaps cut short, see ClusteringOptions::max_centroids).
  bool stopped_at_support = false;
};

/// One coarsening step. `fine` must have normals. Deterministic, parallel.
CoarseningResult coarsen(const PointSet& fine, const CoarseningOptions& options = {});

}  // namespace mps
