#pragma once
// Normals for point sets that come without them, and the synthesized-level normals of Section 5.

#include <cstddef>

#include "mps/knn.h"
#include "mps/mls.h"
#include "mps/point_set.h"

namespace mps {

struct NormalEstimationOptions {
  /// Neighbourhood for the covariance fit and for the orientation graph.
  std::size_t k = 12;
  /// Kernel width of the covariance fit, h = support_fraction * R (R: distance to the k-th
  /// neighbour), as MlsOptions::support_fraction: the fit is the MLS surface's own Eq. 1.
  Scalar support_fraction = MlsOptions{}.support_fraction;
};

/// Covariance (Eq. 1) normals at every point, then a consistent orientation propagated along a
/// minimum spanning tree of the kNN graph weighted by 1 - |n_i . n_j| (Hoppe et al. 1992), one
/// tree per connected component, each seeded at its highest point with +z. Finally, per component,
/// flipped so that most normals point away from the component's centroid (outward on closed
/// shapes). Deterministic. Overwrites `points.normals`. Throws InvalidInput if size() < 3.
void estimate_normals(PointSet& points, const NormalEstimationOptions& options = {});

/// Normals of a synthesized level (Section 5): covariance normal of `points` at each of its own
/// points (over its own k nearest neighbours, same kernel as MlsSurface), sign chosen to agree
/// with `reference[i]` (the coarser level's n(q) of that point). Analysis and synthesis both use
/// this, so the normals of a level are a function of its positions and are reproduced exactly.
/// `support_fraction`: the kernel's h = support_fraction * R, as MlsOptions.
std::vector<Vec3> covariance_normals(const std::vector<Vec3>& positions, const KnnIndex& index,
                                     const std::vector<Vec3>& reference, std::size_t k,
                                     Scalar support_fraction = MlsOptions{}.support_fraction);

}  // namespace mps
