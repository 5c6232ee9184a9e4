// Lambda (Section 4.1): hierarchical clustering after Pauly, Gross, Kobbelt (2002), then the
// paper's refinement on the centroids' k-neighbourhoods, then (beyond the paper) the boundary
// clusters moved to their outer extent. Each step is a file of its own (clustering_internal.h).

#include "mps/clustering.h"

#include <algorithm>
#include <cstddef>
#include <utility>
#include <vector>

#include "clustering_internal.h"
#include "mps/error.h"

namespace mps {

ClusteringResult cluster_downsample(const PointSet& points, const ClusteringOptions& options) {
  if (points.empty()) throw InvalidInput("cluster_downsample: the point set is empty");
  if (points.normals.size() != points.size()) {
    throw InvalidInput("cluster_downsample: the point set needs one normal per point");
  }
  validate_point_set(points, 1, "cluster_downsample input");
  if (options.max_cluster_size < 1) {
    throw InvalidInput("cluster_downsample: max_cluster_size must be at least 1");
  }
  if (!(options.grid_cell >= 0)) {
    throw InvalidInput("cluster_downsample: grid_cell must be 0 or positive");
  }
  const std::size_t n = points.size();
  detail::ClusterItems items(n);
#pragma omp parallel for schedule(static)
  for (std::ptrdiff_t i = 0; i < std::ptrdiff_t(n); ++i) {
    items[std::size_t(i)] = detail::ClusterItem(points.positions[std::size_t(i)], Index(i));
  }
  const std::vector<Vec3>& normals = points.normals;

  detail::HierarchicalClustering leaves = detail::hierarchical_clustering(items, normals, options);
  detail::RefinedClusters refined =
      detail::refine_clusters(items, normals, std::move(leaves.clusters), options);
  ClusteringResult result;
  if (options.boundary_gap > 0) {
    const detail::BoundaryMoves moves =
        detail::move_boundary_centroids(items, normals, refined, options);
    result.boundary_centroids = moves.moved;
    result.boundary_moves_undone = moves.undone;
  }

  result.refinement_rounds = refined.rounds;
  result.clusters_split_by_refinement = refined.splits;
  result.refinement_budget_reached = refined.budget_reached;
  result.incoherent_splits = leaves.incoherent_splits + refined.incoherent_splits;
  for (const detail::CentroidTest& t : refined.tests) {
    result.failing_after_refinement += t.fails;
    result.failing_in_input += t.input_fails;
  }
  result.centroids = std::move(refined.centroids);
  const std::vector<detail::ClusterRange>& clusters = refined.clusters;
  result.cluster_of.resize(n);
#pragma omp parallel for schedule(dynamic, 2048)
  for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(clusters.size()); ++sc) {
    const auto c = std::size_t(sc);
    for (std::size_t i = clusters[c].begin; i < clusters[c].end; ++i) {
      result.cluster_of[items[i].id] = Index(c);
    }
  }
  return result;
}

}  // namespace mps
