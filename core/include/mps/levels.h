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
  /// feeds Lambda, so its projection stops at 1e-6 h and 16 iterations instead of the detail
  /// MLS's 1e-13 h and 64: exact reconstruction depends on the details, not on how the coarser
  /// level was found (on happy-1m this halves Phi, where noisy normals make Psi crawl).
  MlsOptions smoothing{.k = 16, .max_projection_iterations = 16, .projection_tolerance = 1e-6};
};

struct CoarseningResult {
  PointSet smoothed;  ///< Phi(P^l), with the MLS normals at the projections
  ClusteringResult coarse;  ///< Lambda(Phi(P^l)): its centroids are P^{l-1}
};

/// One coarsening step. `fine` must have normals. Deterministic, parallel.
CoarseningResult coarsen(const PointSet& fine, const CoarseningOptions& options = {});

}  // namespace mps
