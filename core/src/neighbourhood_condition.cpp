// The neighbourhood condition of Section 4.1: a centroid's k-neighbourhood among the centroids is
// a usable local patch when min_j n_j . n_i > tau or lambda0 / lambda1 < nu (Figure 2's collapse
// cases, two facing sheets and thin creases, fail it). Refinement splits the clusters that fail.
//
// Beyond the paper (ClusteringOptions::refine_only_where_input_holds): a failing cluster is split
// only where the input itself passes the test around it. Splitting repairs failures that
// downsampling caused, not an input whose neighbourhoods already fail (noise thicker than the
// spacing), where it would only shrink the level towards singletons.

#include <algorithm>
#include <string>
#include <vector>

#include "clustering_internal.h"
#include "mps/error.h"

namespace mps {
namespace detail {
namespace {

/// The test on the input around cluster c (see ClusteringOptions::refine_only_where_input_holds):
/// at the member nearest the centroid (lowest id on ties), over its k nearest input points (by
/// distance, then id) among the members of the clusters in nb, c's neighbourhood among the
/// centroids. Those clusters cover a much larger region than the member's own k-neighbourhood,
/// so this is the input's k-neighbourhood but for pathological samplings, at no kd-tree cost.
bool input_holds(const ClusterView& view, std::size_t c, const std::vector<Neighbour>& nb,
                 const ClusteringOptions& options, InputTestScratch& s) {
  const ClusterItems& items = view.items;
  const ClusterRange own = view.clusters[c];
  const Vec3& centroid = view.centroids.positions[c];
  std::size_t rep = own.begin;
  Scalar best = (items[rep].p - centroid).squaredNorm();
  for (std::size_t i = own.begin + 1; i < own.end; ++i) {
    const Scalar d2 = (items[i].p - centroid).squaredNorm();
    if (d2 < best || (d2 == best && items[i].id < items[rep].id)) {
      best = d2;
      rep = i;
    }
  }
  const Vec3 x = items[rep].p;
  // Candidate slots index items; sorted by (d2, id) like a KnnIndex query on the input.
  s.candidates.clear();
  for (const Neighbour& m : nb) {
    const ClusterRange r = view.clusters[m.index];
    for (std::size_t i = r.begin; i < r.end; ++i) {
      s.candidates.emplace_back((items[i].p - x).squaredNorm(), Index(i));
    }
  }
  const auto by_distance_then_id = [&](const std::pair<Scalar, Index>& a,
                                       const std::pair<Scalar, Index>& b) {
    return a.first < b.first || (a.first == b.first && items[a.second].id < items[b.second].id);
  };
  const std::size_t k = std::max<std::size_t>(1, options.k);
  const std::size_t kk = std::min({k, s.candidates.size(), kMaxNeighbours});
  std::partial_sort(s.candidates.begin(), s.candidates.begin() + std::ptrdiff_t(kk),
                    s.candidates.end(), by_distance_then_id);
  s.positions.resize(kk);
  s.normals.resize(kk);
  s.nb.resize(kk);
  for (std::size_t j = 0; j < kk; ++j) {
    const ClusterItem& it = items[s.candidates[j].second];
    s.positions[j] = it.p;
    s.normals[j] = view.normals[it.id];
    s.nb[j] = {s.candidates[j].first, Index(j)};
  }
  return condition_holds(x, view.normals[items[rep].id], s.positions, s.normals, s.nb, options);
}

}  // namespace

bool condition_holds(const Vec3& x, const Vec3& n_x, const std::vector<Vec3>& positions,
                     const std::vector<Vec3>& normals, const std::vector<Neighbour>& nb,
                     const ClusteringOptions& options) {
  Scalar min_agreement = 1;
  for (const Neighbour& m : nb) {
    min_agreement = std::min(min_agreement, normals[m.index].dot(n_x));
  }
  if (min_agreement > options.normal_agreement) return true;
  // lambda0 / lambda1 < nu, written lambda0 < nu lambda1 so that a degenerate lambda1 = 0 fails.
  const CovarianceFit fit = weighted_covariance_fit(x, positions, nb.data(), nb.size(),
                                                    options.support_fraction,
                                                    /*with_normal=*/false);
  return fit.lambda0 < options.flatness * fit.lambda1;
}

CentroidTest test_centroid(const ClusterView& view, std::size_t c, const std::vector<Neighbour>& nb,
                           const ClusteringOptions& options, InputTestScratch& scratch) {
  CentroidTest t;
  t.fails = !condition_holds(view.centroids.positions[c], view.centroids.normals[c],
                             view.centroids.positions, view.centroids.normals, nb, options);
  t.input_fails = t.fails && view.clusters[c].size() > 1 &&
                  options.refine_only_where_input_holds &&
                  !input_holds(view, c, nb, options, scratch);
  return t;
}

}  // namespace detail

bool neighbourhood_condition_holds(const PointSet& centroids, Index i, std::size_t k,
                                   Scalar normal_agreement, Scalar flatness) {
  if (i >= centroids.size()) {
    throw InvalidInput("neighbourhood_condition_holds: index " + std::to_string(i) +
                       " out of range of " + std::to_string(centroids.size()) + " centroids");
  }
  if (centroids.normals.size() != centroids.size()) {
    throw InvalidInput("neighbourhood_condition_holds: the centroids need normals");
  }
  // Brute force (this entry point is for tests): the k nearest by (distance, index), as KnnIndex.
  const Vec3& x = centroids.positions[i];
  std::vector<detail::Neighbour> all(centroids.size());
  for (std::size_t j = 0; j < centroids.size(); ++j) {
    all[j] = {(centroids.positions[j] - x).squaredNorm(), Index(j)};
  }
  const std::size_t kk =
      std::min({std::max<std::size_t>(k, 1), all.size(), detail::kMaxNeighbours});
  std::partial_sort(all.begin(), all.begin() + std::ptrdiff_t(kk), all.end());
  all.resize(kk);
  ClusteringOptions options;
  options.normal_agreement = normal_agreement;
  options.flatness = flatness;
  return detail::condition_holds(x, centroids.normals[i], centroids.positions, centroids.normals,
                                 all, options);
}

}  // namespace mps
