// Lambda's second step (Section 4.1): refinement. Round after round, every cluster whose
// centroid's k-neighbourhood among the centroids fails the neighbourhood condition is split once,
// until none fails (or ClusteringOptions::max_refinement_rounds).
//
// Round 0 checks every centroid. Later rounds recheck only the centroids whose neighbourhood can
// have changed: the new ones, and an old c_j only if some split cluster s had
// |c_j - c_s| <= R_j + r_s (R_j: distance to its k-th neighbour, r_s: the radius of s, which
// bounds how far the new centroids of s lie from c_s). Any other c_j keeps exactly its
// neighbours, so its result cannot change: the loop ends in the same state as rechecking
// everything every round.
//
// Beyond the paper, the refinement budget (ClusteringOptions::max_centroids): where more clusters
// fail than the budget can split, an evenly spread share of them is split and the rest keep
// failing, counted.

#include <algorithm>
#include <cmath>
#include <utility>
#include <vector>

#include "clustering_internal.h"

namespace mps::detail {
namespace {

/// Refinement rebuilds its base kd-tree once more than 1/kRebuildDirtyFraction of the centroids
/// are to be rechecked. A dirty centroid costs a (k + 8)-query of the base tree plus a k-query of
/// the extra one once the base has dead entries, against one k-query of a fresh tree: about 0.9 us
/// more on 10^5+ centroids. A new base over all current centroids costs about 55 ns per centroid
/// (the parallel build), so it pays once more than about 1/16 of them are dirty; rebuilding from
/// 1/24 up measured 1-6 % faster per clustering of happy-1m than from 1/4 (the results are exact
/// either way).
constexpr std::size_t kRebuildDirtyFraction = 24;

/// Refinement's per-cluster state in one round. Two of them alternate (see refine_clusters), so
/// that their buffers are reused from round to round.
struct ClusterArrays {
  std::vector<ClusterRange> clusters;
  std::vector<Centroid> info;
  std::vector<char> dirty;  ///< to be (re)checked this round
  std::vector<CentroidTest> tests;
  std::vector<Index> base_of;  ///< entry in the base tree, or CentroidNeighbours::kNone
  std::vector<Scalar> knn_radius;
  std::vector<Vec3> outward;

  void resize(std::size_t m, bool with_outward) {
    if (clusters.capacity() < m) {
      // Refinement adds up to a quarter of the clusters over its rounds: one allocation for all.
      const std::size_t room = m + m / 2;
      clusters.reserve(room);
      info.reserve(room);
      dirty.reserve(room);
      tests.reserve(room);
      base_of.reserve(room);
      knn_radius.reserve(room);
      if (with_outward) outward.reserve(room);
    }
    clusters.resize(m);
    info.resize(m);
    dirty.resize(m);
    tests.resize(m);
    base_of.resize(m);
    knn_radius.resize(m);
    outward.resize(with_outward ? m : 0);
  }
};

/// The refinement budget: keeps at most `room` of the tagged clusters tagged, an evenly spread
/// share (the j-th of them when floor(j room / tags) steps), so that no part of the shape takes
/// all of it. Returns how many stay tagged.
std::size_t apply_budget(std::vector<char>& tagged, std::size_t tag_count, std::size_t room) {
  std::size_t j = 0, kept = 0;
  for (std::size_t c = 0; c < tagged.size(); ++c) {
    if (!tagged[c]) continue;
    const bool keep = (j + 1) * room / tag_count != j * room / tag_count;
    tagged[c] = keep;
    kept += keep;
    ++j;
  }
  return kept;
}

/// Checks every dirty cluster of `a` against its neighbourhood among the current centroids:
/// its test, the distance to its k-th neighbour and (with boundaries) its outward direction.
void check_dirty(const ClusterItems& items, const std::vector<Vec3>& normals,
                 const PointSet& centroids, const CentroidNeighbours& neighbours,
                 const ClusteringOptions& options, ClusterArrays& a) {
  const std::size_t m = a.clusters.size();
  const std::size_t k = std::max<std::size_t>(1, options.k);
  const bool boundaries = options.boundary_gap > 0;
  const BoundaryGap gap(options.boundary_gap);
  const ClusterView view{items, normals, a.clusters, centroids};
#pragma omp parallel
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
    std::vector<Neighbour> nb;
    std::vector<std::array<Scalar, 3>> fan;
    InputTestScratch scratch;
#pragma omp for schedule(dynamic, 256)
    for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
      const auto c = std::size_t(sc);
      if (!a.dirty[c]) continue;
      neighbours.query(centroids.positions[c], k, idx, d2, nb);
      a.knn_radius[c] = std::sqrt(nb.back().d2);
      if (boundaries) {
        // Only where the neighbourhood is a clean patch (every normal within acos(tau) of the
        // centroid's): in noise thicker than the spacing a gap in the fan means little.
        bool clean = true;
        for (const Neighbour& j : nb) {
          clean = clean &&
                  centroids.normals[j.index].dot(centroids.normals[c]) > options.normal_agreement;
        }
        a.outward[c] = clean ? boundary_direction(centroids.positions[c], centroids.normals[c],
                                                  centroids.positions, nb, gap, fan)
                             : Vec3::Zero();
      }
      a.tests[c] = test_centroid(view, c, nb, options, scratch);
    }
  }
}

/// Splits every tagged cluster of `a` once, in place in the cluster order, into `next`: cluster c
/// moves to slot slot[c] (two slots when it splits). The slots come from one serial scan; the
/// arrays are filled in parallel (this bookkeeping ran serially before, 0.16 s per clustering of
/// happy-1m). An untagged cluster is dirty in `next` when a split reaches it. Returns the count
/// of splits by normals.
std::size_t split_tagged(ClusterItems& items, const std::vector<Vec3>& normals,
                         const std::vector<char>& tagged, std::size_t tag_count,
                         const CentroidNeighbours& neighbours, const ClusteringOptions& options,
                         const ClusterArrays& a, ClusterArrays& next) {
  const std::size_t m = a.clusters.size();
  std::vector<Index> tagged_ids;
  tagged_ids.reserve(tag_count);
  std::vector<std::size_t> slot(m);
  for (std::size_t c = 0, at = 0; c < m; ++c) {
    slot[c] = at;
    at += tagged[c] ? 2 : 1;
    if (tagged[c]) tagged_ids.push_back(Index(c));
  }
  std::vector<ClusterSplit> halves(tag_count);
#pragma omp parallel for schedule(dynamic, 64)
  for (std::ptrdiff_t t = 0; t < std::ptrdiff_t(tag_count); ++t) {
    halves[std::size_t(t)] =
        split_cluster(items, normals, a.clusters[tagged_ids[std::size_t(t)]], options);
  }
  const std::vector<char> near_split = neighbours.reached_by(tagged, a.info, a.knn_radius);
  const bool boundaries = !a.outward.empty();
  // Every slot of `next` is written below: fresh arrays of this size would cost a serial
  // zero-fill and page faults each round (0.15-0.25 s per clustering of happy-1m, whatever the
  // thread count).
  next.resize(m + tag_count, boundaries);
#pragma omp parallel for schedule(dynamic, 1024)
  for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
    const auto c = std::size_t(sc);
    const std::size_t at = slot[c];
    if (!tagged[c]) {
      next.clusters[at] = a.clusters[c];
      next.info[at] = a.info[c];
      next.dirty[at] = near_split[c];
      next.tests[at] = a.tests[c];
      next.knn_radius[at] = a.knn_radius[c];
      if (boundaries) next.outward[at] = a.outward[c];
      next.base_of[at] = a.base_of[c];
      continue;
    }
    const ClusterSplit& pair = halves[at - c];  // at - c = the tagged clusters before c
    std::size_t h = at;
    for (const ClusterRange& half : {pair.first, pair.second}) {
      next.clusters[h] = half;
      next.info[h] = centroid_of(items, normals, half);
      next.dirty[h] = 1;
      next.tests[h] = CentroidTest{};
      next.knn_radius[h] = 0;
      if (boundaries) next.outward[h] = Vec3::Zero();
      next.base_of[h] = CentroidNeighbours::kNone;
      ++h;
    }
  }
  std::size_t by_normals = 0;
  for (const ClusterSplit& s : halves) by_normals += s.by_normals;
  return by_normals;
}

}  // namespace

RefinedClusters refine_clusters(ClusterItems& items, const std::vector<Vec3>& normals,
                                std::vector<ClusterRange> clusters,
                                const ClusteringOptions& options) {
  const bool boundaries = options.boundary_gap > 0;
  ClusterArrays a, next;
  const std::size_t m0 = clusters.size();
  a.clusters = std::move(clusters);
  a.info.resize(m0);
#pragma omp parallel for schedule(dynamic, 2048)
  for (std::ptrdiff_t c = 0; c < std::ptrdiff_t(m0); ++c) {
    a.info[std::size_t(c)] = centroid_of(items, normals, a.clusters[std::size_t(c)]);
  }
  a.dirty.assign(m0, 1);
  a.tests.assign(m0, CentroidTest{});
  a.knn_radius.assign(m0, 0);
  a.outward.assign(boundaries ? m0 : 0, Vec3::Zero());
  a.base_of.resize(m0);
  for (std::size_t c = 0; c < m0; ++c) a.base_of[c] = Index(c);

  RefinedClusters out;
  PointSet& centroids = out.centroids;
  CentroidNeighbours neighbours;
  for (int round = 0;; ++round) {
    const std::size_t m = a.clusters.size();
    centroids.positions.resize(m);
    centroids.normals.resize(m);
#pragma omp parallel for schedule(static)
    for (std::ptrdiff_t sc = 0; sc < std::ptrdiff_t(m); ++sc) {
      centroids.positions[std::size_t(sc)] = a.info[std::size_t(sc)].p;
      centroids.normals[std::size_t(sc)] = a.info[std::size_t(sc)].n;
    }
    std::size_t dirty_count = 0;
    for (const char d : a.dirty) dirty_count += d != 0;
    if (round == 0 || kRebuildDirtyFraction * dirty_count > m) {
      neighbours.rebuild(centroids.positions);
      for (std::size_t c = 0; c < m; ++c) a.base_of[c] = Index(c);
    }
    neighbours.update(centroids.positions, a.base_of);
    check_dirty(items, normals, centroids, neighbours, options, a);

    std::vector<char> tagged(m, 0);
    std::size_t tag_count = 0;
    for (std::size_t c = 0; c < m; ++c) {
      tagged[c] = splittable(a.tests[c], a.clusters[c].size());
      tag_count += tagged[c];
    }
    if (tag_count == 0 || round >= options.max_refinement_rounds) break;
    if (options.max_centroids > 0 && m + tag_count > options.max_centroids) {
      // The rest stay failing, counted in failing_after_refinement; the next round only
      // rechecks.
      out.budget_reached = true;
      const std::size_t room = options.max_centroids > m ? options.max_centroids - m : 0;
      if (room == 0) break;
      tag_count = apply_budget(tagged, tag_count, room);
    }
    out.incoherent_splits +=
        split_tagged(items, normals, tagged, tag_count, neighbours, options, a, next);
    out.splits += tag_count;
    out.rounds = round + 1;
    std::swap(a, next);
  }
  out.clusters = std::move(a.clusters);
  out.info = std::move(a.info);
  out.tests = std::move(a.tests);
  out.knn_radius = std::move(a.knn_radius);
  out.outward = std::move(a.outward);
  return out;
}

}  // namespace mps::detail
