// k-neighbourhoods among the centroids of Lambda while refinement splits clusters (Section 4.1),
// and which centroids a split (or a boundary move) can reach. Both only save time: every answer
// is the one a fresh kd-tree over the current centroids would give.

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "clustering_internal.h"

namespace mps::detail {
namespace {

constexpr Index kNone = CentroidNeighbours::kNone;

/// With dead base entries, a first query asks for this many more than k, so that it usually holds
/// k live ones (the query doubles until it does).
constexpr std::size_t kDeadMargin = 8;

/// The untagged centroids j that some tagged cluster s reaches: |c_j - c_s| <= R_j + r_s
/// (R_j = knn_radius[j], r_s = info[s].radius). Found from the tagged clusters, by radius queries
/// of r_s + R_cap around c_s in the trees (base entries mapped to current centroids through
/// base_to_current, extra ones through extra_to_current), for every j with R_j <= R_cap (the 99th
/// percentile); the few j beyond it query a tree of the tagged centres themselves. Both directions
/// test the same inequality, so the set is exact.
std::vector<char> reached(const std::vector<char>& tagged, const std::vector<Centroid>& info,
                          const std::vector<Scalar>& knn_radius,
                          const std::vector<Vec3>& positions, const KnnIndex& base,
                          const std::vector<Index>& base_to_current, const KnnIndex* extra,
                          const std::vector<Index>& extra_to_current) {
  // Relative slack of the reach test: rounding must not drop a centroid that a split reaches.
  constexpr Scalar kSlack = 1 + 1e-9;
  constexpr std::size_t kCapSample = 8192;
  const std::size_t m = tagged.size();
  std::vector<char> near(m, 0);
  std::vector<Index> split_ids;
  Scalar max_split_radius = 0;
  for (std::size_t c = 0; c < m; ++c) {
    if (!tagged[c]) continue;
    split_ids.push_back(Index(c));
    max_split_radius = std::max(max_split_radius, info[c].radius);
  }
  if (split_ids.empty()) return near;
  // The cap only shares the work between the two searches below (each is exact for its j), so
  // the 99th percentile of a strided sample serves: a copy and selection over all m centroids
  // ran serially, a few ms per round.
  const std::size_t stride = std::max<std::size_t>(1, m / kCapSample);
  std::vector<Scalar> radii;
  radii.reserve(m / stride + 1);
  for (std::size_t j = 0; j < m; j += stride) radii.push_back(knn_radius[j]);
  const std::size_t q = std::min(radii.size() - 1, radii.size() * 99 / 100);
  std::nth_element(radii.begin(), radii.begin() + std::ptrdiff_t(q), radii.end());
  const Scalar cap = radii[q];
  const auto reaches = [&](std::size_t j, Index s, Scalar d2) {
    return !tagged[j] && std::sqrt(d2) <= (knn_radius[j] + info[s].radius) * kSlack;
  };
  // From the split clusters, for j with R_j <= cap. Per-thread hits, merged after.
  std::vector<std::vector<Index>> hits;
#pragma omp parallel
  {
#pragma omp single
    hits.resize(std::size_t(omp_get_num_threads()));
    std::vector<Index>& mine = hits[std::size_t(omp_get_thread_num())];
    std::vector<Index> idx;
    std::vector<Scalar> d2;
#pragma omp for schedule(dynamic, 64)
    for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(split_ids.size()); ++t) {
      const Index s = split_ids[std::size_t(t)];
      const Scalar reach = (cap + info[s].radius) * kSlack + 1e-300;
      base.radius_unordered(info[s].p, reach, idx, d2);
      for (std::size_t h = 0; h < idx.size(); ++h) {
        const Index j = base_to_current[idx[h]];
        if (j != kNone && knn_radius[j] <= cap &&
            reaches(j, s, (positions[j] - info[s].p).squaredNorm())) {
          mine.push_back(j);
        }
      }
      if (extra == nullptr || extra->size() == 0) continue;
      extra->radius_unordered(info[s].p, reach, idx, d2);
      for (std::size_t h = 0; h < idx.size(); ++h) {
        const Index j = extra_to_current[idx[h]];
        if (knn_radius[j] <= cap && reaches(j, s, (positions[j] - info[s].p).squaredNorm())) {
          mine.push_back(j);
        }
      }
    }
  }
  for (const auto& list : hits) {
    for (const Index j : list) near[j] = 1;
  }
  // From the centroids with a neighbourhood wider than the cap.
  std::vector<Vec3> split_centres(split_ids.size());
  for (std::size_t t = 0; t < split_ids.size(); ++t) split_centres[t] = info[split_ids[t]].p;
  const KnnIndex split_index(split_centres);
#pragma omp parallel
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
#pragma omp for schedule(dynamic, 256)
    for (std::ptrdiff_t sj = 0; sj < std::ptrdiff_t(m); ++sj) {
      const auto j = std::size_t(sj);
      if (tagged[j] || !(knn_radius[j] > cap)) continue;
      split_index.radius_unordered(positions[j],
                                   (knn_radius[j] + max_split_radius) * kSlack + 1e-300, idx, d2);
      for (std::size_t h = 0; h < idx.size(); ++h) {
        if (reaches(j, split_ids[idx[h]], (positions[j] - split_centres[idx[h]]).squaredNorm())) {
          near[j] = 1;
          break;
        }
      }
    }
  }
  return near;
}

}  // namespace

void CentroidNeighbours::rebuild(const std::vector<Vec3>& positions) {
  base_.reset();  // it references base_positions_
  base_positions_ = positions;
  base_ = std::make_unique<KnnIndex>(base_positions_);
}

void CentroidNeighbours::update(const std::vector<Vec3>& positions,
                                const std::vector<Index>& base_of) {
  const std::size_t m = positions.size();
  current_ = &positions;
  base_to_current_.assign(base_positions_.size(), kNone);
  extra_.reset();  // it references extra_positions_
  extra_positions_.clear();
  extra_to_current_.clear();
  for (std::size_t c = 0; c < m; ++c) {
    if (base_of[c] != kNone) {
      base_to_current_[base_of[c]] = Index(c);
    } else {
      extra_positions_.push_back(positions[c]);
      extra_to_current_.push_back(Index(c));
    }
  }
  extra_ = std::make_unique<KnnIndex>(extra_positions_);
  dead_ = base_positions_.size() - (m - extra_positions_.size());
}

void CentroidNeighbours::query(const Vec3& x, std::size_t k, std::vector<Index>& idx,
                               std::vector<Scalar>& d2, std::vector<Neighbour>& nb) const {
  const std::vector<Vec3>& positions = *current_;
  nb.clear();
  // Enough entries of the base tree to hold k live ones: any live entry among the true k
  // nearest is then among them.
  for (std::size_t want = dead_ == 0 ? k : k + kDeadMargin;; want *= 2) {
    base_->knn(x, want, idx, d2);
    std::size_t live = 0;
    for (const Index a : idx) live += base_to_current_[a] != kNone;
    if (live >= k || idx.size() >= base_positions_.size()) break;
  }
  for (const Index a : idx) {
    const Index c = base_to_current_[a];
    if (c != kNone) nb.push_back({(positions[c] - x).squaredNorm(), c});
  }
  if (!extra_positions_.empty()) {
    extra_->knn(x, k, idx, d2);
    for (const Index e : idx) {
      const Index c = extra_to_current_[e];
      nb.push_back({(positions[c] - x).squaredNorm(), c});
    }
  }
  const std::size_t kk = std::min({k, nb.size(), kMaxNeighbours});
  std::partial_sort(nb.begin(), nb.begin() + std::ptrdiff_t(kk), nb.end());
  nb.resize(kk);
}

std::vector<char> CentroidNeighbours::reached_by(const std::vector<char>& tagged,
                                                 const std::vector<Centroid>& info,
                                                 const std::vector<Scalar>& knn_radius) const {
  return reached(tagged, info, knn_radius, *current_, *base_, base_to_current_, extra_.get(),
                 extra_to_current_);
}

std::vector<char> reached_by(const std::vector<char>& moved, const std::vector<Centroid>& info,
                             const std::vector<Scalar>& knn_radius,
                             const std::vector<Vec3>& positions, const KnnIndex& index) {
  std::vector<Index> identity(positions.size());
  for (std::size_t c = 0; c < positions.size(); ++c) identity[c] = Index(c);
  return reached(moved, info, knn_radius, positions, index, identity, nullptr, {});
}

}  // namespace mps::detail
