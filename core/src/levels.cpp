// One analysis step of Section 4.1 (Eq. 4): P^{l-1} = Lambda(Phi(P^l)).

#include "mps/levels.h"

#include <algorithm>
#include <cstddef>

#include "mps/error.h"
#include "spatial_order.h"

namespace mps {

CoarseningResult coarsen(const PointSet& fine, const CoarseningOptions& options) {
  validate_point_set(fine, 1, "coarsen input");
  if (!fine.has_normals()) throw InvalidInput("coarsen: the finer level needs normals");

  // Phi: project every point of P^l onto the MLS surface of Lambda(P^l). The paper downsamples
  // before smoothing so that a constant k gives a kernel that widens level by level (about 3x the
  // area each time), which is what removes one frequency band per level.
  // Lambda(P^l) only carries Phi's kernel: the boundary representatives
  // (ClusteringOptions::boundary_gap) serve the base triangles on P^{l-1}, so they are left to
  // the second Lambda (they cost ~4% of a clustering).
  // Both Lambdas refine within the same budget: at least min_reduction times fewer centroids
  // than points, so that each level removes a frequency band whatever the shape.
  ClusteringOptions clustering = options.clustering;
  if (options.min_reduction > 0) {
    clustering.max_centroids = std::max<std::size_t>(
        1, static_cast<std::size_t>(Scalar(fine.size()) / options.min_reduction));
  }
  ClusteringOptions support_options = clustering;
  support_options.boundary_gap = 0;
  ClusteringResult support = cluster_downsample(fine, support_options);
  CoarseningResult result;
  const MlsSurface surface(support.centroids, options.smoothing);

  const std::size_t n = fine.size();
  result.smoothed.positions.resize(n);
  result.smoothed.normals.resize(n);
  // Each projection depends only on its own point and the fixed surface (MlsSurface's per-thread
  // cache is exact), so the result does not depend on the thread count or the order. Points run
  // cluster by cluster: consecutive ones are close, and often share a kd-tree query.
  const std::vector<Index> order = detail::grouped_order(
      support.centroids.size(), n, [&](std::size_t i) { return support.cluster_of[i]; });
#pragma omp parallel for schedule(dynamic, 256)
  for (std::ptrdiff_t si = 0; si < std::ptrdiff_t(n); ++si) {
    const auto i = std::size_t(order[std::size_t(si)]);
    const ProjectionResult q =
        surface.project(fine.positions[i], ProjectionKind::kAlmostOrthogonal);
    if (q.point.allFinite() && q.normal.allFinite() && q.normal.squaredNorm() > 0) {
      result.smoothed.positions[i] = q.point;
      result.smoothed.normals[i] = q.normal.normalized();
    } else {
      // Not reachable with a finite surface; keeps the level finite if it ever happens.
      result.smoothed.positions[i] = fine.positions[i];
      result.smoothed.normals[i] = fine.normals[i].normalized();
    }
  }

  // Lambda of the smoothed set, not the set used for smoothing: it reduces sampling artifacts
  // (the paper, after Pauly et al. 2006).
  result.coarse = cluster_downsample(result.smoothed, clustering);
  return result;
}

}  // namespace mps
