#include "incremental.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <utility>

#include <omp.h>

#include "mps/attribute_details.h"
#include "mps/check.h"
#include "mps/error.h"
#include "normals_internal.h"
#include "synthesis_internal.h"

namespace mps::detail {
namespace {

bool same_bits(const Vec3& a, const Vec3& b) {
  return std::memcmp(a.data(), b.data(), sizeof(Vec3)) == 0;
}

/// Where the changed points of one level were and are, bucketed in a uniform grid, for the one
/// question of the dependency test: is any of them within r of x? The answer is never a false
/// "no"; it is exact (up to the rounding the callers' radii allow for).
class ChangedPoints {
 public:
  /// `cell`: the radius most queries ask about (a larger one reads more cells).
  ChangedPoints(std::vector<Vec3> points, Scalar cell) : points_(std::move(points)) {
    if (points_.empty()) return;
    lo_ = hi_ = points_[0];
    for (const Vec3& p : points_) {
      lo_ = lo_.cwiseMin(p);
      hi_ = hi_.cwiseMax(p);
    }
    if (!lo_.allFinite() || !hi_.allFinite()) {
      everywhere_ = true;
      return;
    }
    const Scalar extent = (hi_ - lo_).maxCoeff();
    cell_ = std::max({cell, extent * Scalar(1e-6), std::numeric_limits<Scalar>::min()});
    if (!std::isfinite(cell_)) cell_ = std::max(extent, Scalar(1));
    // At most kMaxCells cells: a grid over a wide edit gets coarser (each query then reads more
    // points, still exactly).
    constexpr std::size_t kMaxCells = std::size_t(1) << 21;
    for (;;) {
      std::size_t cells = 1;
      for (int d = 0; d < 3; ++d) {
        dims_[d] = std::size_t((hi_[d] - lo_[d]) / cell_) + 1;
        cells *= dims_[d];
      }
      if (cells <= kMaxCells) break;
      cell_ *= 2;
    }
    inv_cell_ = 1 / cell_;
    const std::size_t cells = dims_[0] * dims_[1] * dims_[2];
    start_.assign(cells + 1, 0);
    std::vector<std::uint32_t> of(points_.size());
    for (std::size_t i = 0; i < points_.size(); ++i) {
      of[i] = std::uint32_t(cell_of(points_[i]));
      ++start_[of[i] + 1];
    }
    for (std::size_t c = 0; c < cells; ++c) start_[c + 1] += start_[c];
    sorted_.resize(points_.size());
    std::vector<std::uint32_t> at(start_.begin(), start_.end() - 1);
    for (std::size_t i = 0; i < points_.size(); ++i) sorted_[at[of[i]]++] = points_[i];
    // A cell is near when it or one of its 26 neighbours holds a point: a query of radius at most
    // a cell from a cell that is not near has nothing to find.
    near_.assign(cells, 0);
    for (std::size_t c = 0; c < cells; ++c) {
      if (start_[c] == start_[c + 1]) continue;
      const std::size_t cx = c % dims_[0], cy = c / dims_[0] % dims_[1],
                        cz = c / dims_[0] / dims_[1];
      for (std::size_t z = cz > 0 ? cz - 1 : 0; z <= std::min(cz + 1, dims_[2] - 1); ++z) {
        for (std::size_t y = cy > 0 ? cy - 1 : 0; y <= std::min(cy + 1, dims_[1] - 1); ++y) {
          for (std::size_t x = cx > 0 ? cx - 1 : 0; x <= std::min(cx + 1, dims_[0] - 1); ++x) {
            near_[(z * dims_[1] + y) * dims_[0] + x] = 1;
          }
        }
      }
    }
  }

  bool empty() const { return points_.empty(); }

  bool within(const Vec3& x, Scalar r) const {
    if (points_.empty()) return false;
    if (everywhere_ || !(r >= 0) || !std::isfinite(r) || !x.allFinite()) return true;
    for (int d = 0; d < 3; ++d) {
      if (x[d] < lo_[d] - r || x[d] > hi_[d] + r) return false;
    }
    const Scalar r2 = r * r;
    std::size_t from[3], to[3], own[3];
    bool inside = true;
    for (int d = 0; d < 3; ++d) {
      const Scalar u = (x[d] - lo_[d]) * inv_cell_;
      inside = inside && u >= 0 && u < Scalar(dims_[d]);
      own[d] = clamp_cell(u, d);
      from[d] = clamp_cell(u - r * inv_cell_, d);
      to[d] = clamp_cell(u + r * inv_cell_, d);
    }
    if (r > cell_) {
      // A radius wider than a cell reads a block of rows of the grid (each row one contiguous
      // run of points); only when the block has more rows than there are points is a scan of
      // every point cheaper. Testing every point for every such query (a hundredth of a level,
      // each against thousands of changed points) took as long as the rest of the test.
      if ((to[1] - from[1] + 1) * (to[2] - from[2] + 1) > points_.size()) {
        for (const Vec3& p : points_) {
          if (!((p - x).squaredNorm() > r2)) return true;
        }
        return false;
      }
    } else if (inside && !near_[(own[2] * dims_[1] + own[1]) * dims_[0] + own[0]]) {
      return false;
    }
    for (std::size_t z = from[2]; z <= to[2]; ++z) {
      for (std::size_t y = from[1]; y <= to[1]; ++y) {
        const std::size_t row = (z * dims_[1] + y) * dims_[0];
        for (std::uint32_t k = start_[row + from[0]]; k < start_[row + to[0] + 1]; ++k) {
          if (!((sorted_[k] - x).squaredNorm() > r2)) return true;
        }
      }
    }
    return false;
  }

 private:
  std::size_t clamp_cell(Scalar u, int d) const {
    if (!(u > 0)) return 0;
    if (!(u < Scalar(dims_[d]))) return dims_[d] - 1;  // also where u is too large to convert
    return std::size_t(u);
  }
  std::size_t cell_of(const Vec3& p) const {
    return (clamp_cell((p[2] - lo_[2]) * inv_cell_, 2) * dims_[1] +
            clamp_cell((p[1] - lo_[1]) * inv_cell_, 1)) *
               dims_[0] +
           clamp_cell((p[0] - lo_[0]) * inv_cell_, 0);
  }

  std::vector<Vec3> points_;
  bool everywhere_ = false;  ///< a non-finite point: everything is near
  Vec3 lo_ = Vec3::Zero(), hi_ = Vec3::Zero();
  Scalar cell_ = 1;
  Scalar inv_cell_ = 1;
  std::size_t dims_[3] = {1, 1, 1};
  std::vector<std::uint32_t> start_;  ///< points of cell c: sorted_[start_[c] .. start_[c + 1])
  std::vector<Vec3> sorted_;
  std::vector<std::uint8_t> near_;
};

/// The grid cell for a dependency test over radii `radii`: their 99th percentile, from a sample
/// (larger radii are rare and answered by testing every changed point).
Scalar typical_radius(const std::vector<float>& radii) {
  constexpr std::size_t kSample = 4096;
  std::vector<float> sample;
  const std::size_t step = std::max<std::size_t>(1, radii.size() / kSample);
  for (std::size_t i = 0; i < radii.size(); i += step) {
    if (std::isfinite(radii[i])) sample.push_back(radii[i]);
  }
  if (sample.empty()) return 0;
  const std::size_t at = sample.size() * 99 / 100;
  std::nth_element(sample.begin(), sample.begin() + std::ptrdiff_t(at), sample.end());
  return sample[at];
}

/// The i in 0..n - 1 for which test(i) holds, ascending. A test costs tens of nanoseconds: only
/// a large level is worth a parallel region (each thread one contiguous block, so the blocks join
/// in order).
template <class Test>
std::vector<Index> select(std::size_t n, const Test& test) {
  constexpr std::size_t kParallelMinPoints = 32768;
  std::vector<std::vector<Index>> parts(n > kParallelMinPoints ? omp_get_max_threads() : 1);
#pragma omp parallel num_threads(int(parts.size())) if (parts.size() > 1)
  {
    std::vector<Index>& mine = parts[std::size_t(omp_get_thread_num())];
#pragma omp for schedule(static)
    for (std::ptrdiff_t si = 0; si < std::ptrdiff_t(n); ++si) {
      if (test(std::size_t(si))) mine.push_back(Index(si));
    }
  }
  std::vector<Index> out;
  for (const std::vector<Index>& part : parts) out.insert(out.end(), part.begin(), part.end());
  return out;
}

/// Old and new positions of `indices` (the new one only where it moved).
std::vector<Vec3> where_they_are(const PointSet& before, const PointSet& after,
                                 const std::vector<Index>& indices) {
  std::vector<Vec3> out;
  out.reserve(2 * indices.size());
  for (const Index i : indices) {
    out.push_back(before.positions[i]);
    if (!same_bits(before.positions[i], after.positions[i])) out.push_back(after.positions[i]);
  }
  return out;
}

/// A level is worth an incremental step while at most this fraction of it depends on the change.
constexpr std::size_t kMaxIncrementalShare = 2;  // 1/2

std::atomic<std::size_t> lazy_normals_count{0};

/// `which` and its references in the kd-tree's leaf order, as a full synthesis computes them:
/// consecutive queries then read the same nodes (a quarter faster than in index order on the
/// Igea stand-in).
void sort_in_tree_order(const KnnIndex& index, std::vector<Index>& which,
                        std::vector<Vec3>& reference) {
  const std::vector<Index>& order = index.tree_order();
  std::vector<Index> rank(order.size());
  for (std::size_t t = 0; t < order.size(); ++t) rank[order[t]] = Index(t);
  std::vector<Index> by_rank(which.size());
  for (std::size_t j = 0; j < which.size(); ++j) by_rank[j] = Index(j);
  std::sort(by_rank.begin(), by_rank.end(),
            [&](Index a, Index b) { return rank[which[a]] < rank[which[b]]; });
  std::vector<Index> sorted(which.size());
  std::vector<Vec3> sorted_q(which.size());
  for (std::size_t j = 0; j < which.size(); ++j) {
    sorted[j] = which[by_rank[j]];
    sorted_q[j] = reference[by_rank[j]];
  }
  which = std::move(sorted);
  reference = std::move(sorted_q);
}

/// The points of `fine` (positions already new, `old` the same level before) whose normal must be
/// computed again: those synthesized again (`dirty`), and those whose k-neighbourhood held or
/// holds a moved point (radius old.normal_reach). Ascending within each of the two parts.
std::vector<Index> normals_to_redo(const PointSet& old, const std::vector<float>& old_normal_reach,
                                   const PointSet& fine, const std::vector<Index>& dirty,
                                   const std::vector<Index>& moved) {
  std::vector<Index> which = dirty;
  if (moved.empty()) return which;
  const ChangedPoints moved_points(where_they_are(old, fine, moved),
                                   typical_radius(old_normal_reach));
  std::vector<std::uint8_t> is_dirty(old.size(), 0);
  for (const Index i : dirty) is_dirty[i] = 1;
  const std::vector<Index> extra = select(old.size(), [&](std::size_t i) {
    return is_dirty[i] == 0 &&
           moved_points.within(old.positions[i], Scalar(old_normal_reach[i]));
  });
  which.insert(which.end(), extra.begin(), extra.end());
  return which;
}

}  // namespace

std::size_t lazy_normals_made() { return lazy_normals_count.load(); }

std::size_t LevelState::bytes() const {
  // A lazy level's normal_reach and tree are made by with_normals(): read once made. Its normals
  // are counted with the points (Model's caller counts positions and normals of every level).
  const bool made = normals_ready();
  const std::size_t normal_radii = made ? normal_reach.capacity() : 0;
  return (made && index ? index->bytes() : 0) + (reach.capacity() + normal_radii) * sizeof(float) +
         normals_q.capacity() * sizeof(Vec3);
}

const PointSet& LevelState::with_normals() const {
  if (!lazy) return points;
  // Made once, on an object nobody reads the normals of before: make_shared built it non-const.
  std::call_once(once_, [this] {
    const_cast<LevelState*>(this)->make_normals();
    made_.store(true, std::memory_order_release);
  });
  return points;
}

void LevelState::make_normals() {
  const std::size_t n = points.size();
  const std::shared_ptr<const LevelState> old = previous.lock();
  std::vector<Index> which;
  std::vector<Vec3> reference;
  const bool incremental = old && old->normals_ready() && old->points.size() == n &&
                           old->normal_reach.size() == n && old->points.normals.size() == n;
  // The tree: the previous version's updated (it answers as a fresh one), or a fresh one.
  if (incremental && old->index) {
    index = std::make_shared<const KnnIndex>(points.positions, *old->index, moved);
  } else if (!index) {
    index = std::make_shared<const KnnIndex>(points.positions);
  }
  if (incremental) {
    points.normals = old->points.normals;
    normal_reach = old->normal_reach;
    which = normals_to_redo(old->points, old->normal_reach, points, dirty, moved);
    reference.reserve(which.size());
    for (const Index i : which) reference.push_back(normals_q[i]);
    sort_in_tree_order(*index, which, reference);
  } else {
    points.normals.resize(n);
    normal_reach.resize(n);
  }
  const std::size_t count = incremental ? which.size() : n;
  if (count > 0) {
    std::vector<Scalar> radii(count);
    covariance_normals_at(points.positions, *index, incremental ? &which : nullptr,
                          incremental ? reference : normals_q, normal_k, points.normals, &radii);
    for (std::size_t j = 0; j < count; ++j) {
      normal_reach[incremental ? which[j] : j] = rounded_up_reach(radii[j]);
    }
  }
  lazy_normals_count += count;
  previous.reset();
  std::vector<Index>().swap(moved);
  std::vector<Index>().swap(dirty);
}

LevelChange level_change(const PointSet& before, const PointSet& after) {
  if (before.size() != after.size() || before.normals.size() != after.normals.size()) {
    throw InvalidInput("level_change: levels of different sizes");
  }
  LevelChange out;
  const bool normals = before.has_normals();
  for (std::size_t i = 0; i < before.size(); ++i) {
    const bool moved = !same_bits(before.positions[i], after.positions[i]);
    if (moved) out.moved.push_back(Index(i));
    if (moved || (normals && !same_bits(before.normals[i], after.normals[i]))) {
      out.changed.push_back(Index(i));
    }
  }
  return out;
}

std::shared_ptr<const LevelState> given_level(PointSet points, bool with_index,
                                              const LevelState* previous,
                                              const LevelChange* change) {
  auto out = std::make_shared<LevelState>();
  out->points = std::move(points);
  if (with_index) {
    if (previous != nullptr && previous->index && change != nullptr &&
        previous->points.size() == out->points.size()) {
      out->index =
          std::make_shared<const KnnIndex>(out->points.positions, *previous->index, change->moved);
    } else {
      out->index = std::make_shared<const KnnIndex>(out->points.positions);
    }
  }
  return out;
}

std::shared_ptr<const LevelState> with_level_attributes(
    const std::shared_ptr<const LevelState>& old, PointAttributes attributes) {
  auto out = std::make_shared<LevelState>();
  out->reach = old->reach;
  out->normal_k = old->normal_k;
  out->points.attributes = std::move(attributes);
  if (old->lazy) {
    // Positions only may be read before the normals are made: the new level makes its own from
    // old (make_normals copies a made level's, nothing moved) or as old would.
    out->lazy = true;
    out->points.positions = old->points.positions;
    out->normals_q = old->normals_q;
    out->previous = old;
    return out;
  }
  out->points.positions = old->points.positions;
  out->points.normals = old->points.normals;
  out->normal_reach = old->normal_reach;
  // The tree is shared: nothing moved (the index reads out's positions, equal to old's).
  if (old->index) out->index = std::make_shared<const KnnIndex>(out->points.positions, *old->index,
                                                                std::vector<Index>{});
  return out;
}

std::shared_ptr<const LevelState> synthesize_level_state(const LevelState& coarse,
                                                         const DetailLevel& details,
                                                         const LevelSynthesisOptions& options,
                                                         const MlsOptions& mls,
                                                         bool lazy_normals) {
  const PointSet& coarse_points = coarse.with_normals();
  const MlsSurface surface =
      coarse.index ? MlsSurface(coarse_points, coarse.index, mls) : MlsSurface(coarse_points, mls);
  auto out = std::make_shared<LevelState>();
  const std::size_t n = details.size();
  PointSet& points = out->points;
  points.positions.resize(n);
  out->reach.resize(n);
  std::vector<Vec3> normals_q;
  synthesize_points(surface, details, options, nullptr, points.positions, nullptr, normals_q,
                    &out->reach);
  points.attributes = synthesize_attributes(coarse.points.attributes, details,
                                            options.scale_attributes ? options.band_factor : 1);
  if (lazy_normals) {
    // Its tree too: only its normals query it.
    out->lazy = true;
    out->normal_k = options.normal_k;
    out->normals_q = std::move(normals_q);
    return out;
  }
  // Section 5: normals by covariance (Eq. 1) on the new points, oriented like n(q); the tree
  // stays with the level (the next level's MLS surface and later edits query it).
  out->index = std::make_shared<const KnnIndex>(points.positions);
  if (n > 0) {
    points.normals.resize(n);
    std::vector<Scalar> radii(n);
    covariance_normals_at(points.positions, *out->index, nullptr, normals_q, options.normal_k,
                          points.normals, &radii);
    out->normal_reach.resize(n);
    for (std::size_t i = 0; i < n; ++i) out->normal_reach[i] = rounded_up_reach(radii[i]);
  }
  return out;
}

namespace {

/// The normals of the eager step: of the points synthesized again, and of those whose
/// k-neighbourhood held or holds a moved point; the latter need their n(q), which synthesizing
/// them again gives (their position comes out the same: nothing they read changed). Returns the
/// points whose normal was computed, ascending.
std::vector<Index> redo_normals(const MlsSurface& surface, const DetailLevel& details,
                                const LevelSynthesisOptions& options, const LevelState& old_fine,
                                const std::vector<Index>& dirty, const std::vector<Index>& moved,
                                std::vector<Vec3> normals_q, LevelState& fine) {
  PointSet& points = fine.points;
  const std::vector<Vec3>& old_positions = old_fine.points.positions;
  std::vector<Index> which =
      normals_to_redo(old_fine.points, old_fine.normal_reach, points, dirty, moved);
  const std::vector<Index> extra(which.begin() + std::ptrdiff_t(dirty.size()), which.end());
  if (!extra.empty()) {
    std::vector<Vec3> extra_q;
    synthesize_points(surface, details, options, &extra, points.positions, nullptr, extra_q,
                      nullptr);
    // The dependency of the top of incremental.h: nothing these points read changed, so their
    // positions come out bit for bit as they were. One that moved would make this level differ
    // from a full synthesis (and be stored so): always checked, a compare per point redone.
    for (const Index i : extra) {
      MPS_CHECK(same_bits(points.positions[i], old_positions[i]),
                "point " + std::to_string(i) + " outside the edit's reach moved");
    }
    normals_q.insert(normals_q.end(), extra_q.begin(), extra_q.end());
  }
  sort_in_tree_order(*fine.index, which, normals_q);
  std::vector<Scalar> radii(which.size());
  if (!which.empty()) {
    covariance_normals_at(points.positions, *fine.index, &which, normals_q, options.normal_k,
                          points.normals, &radii);
  }
  for (std::size_t j = 0; j < which.size(); ++j) {
    fine.normal_reach[which[j]] = rounded_up_reach(radii[j]);
  }
  std::sort(which.begin(), which.end());
  return which;
}

}  // namespace

LevelStep resynthesize_level_state(const LevelState& old_coarse, const LevelState& new_coarse,
                                   const LevelChange& coarse_change,
                                   const std::shared_ptr<const LevelState>& old_fine_ptr,
                                   const DetailLevel& details, const LevelSynthesisOptions& options,
                                   const MlsOptions& mls, bool lazy_normals) {
  LevelStep step;
  const LevelState& old_fine = *old_fine_ptr;
  const std::size_t n = old_fine.points.size();
  const bool usable = lazy_normals ? old_fine.lazy && old_fine.normals_q.size() == n
                                   : !old_fine.lazy && old_fine.normal_reach.size() == n;
  if (!usable || !old_fine.synthesized() || (!lazy_normals && !old_fine.index) ||
      details.size() != n ||
      old_coarse.points.size() != new_coarse.points.size() ||
      coarse_change.changed.size() * kMaxIncrementalShare > old_coarse.points.size()) {
    return step;
  }
  const std::vector<Vec3>& old_positions = old_fine.points.positions;

  // The points whose synthesis read a changed point of the coarser level, where it was or is.
  std::vector<Index> dirty;
  {
    const ChangedPoints changed(
        where_they_are(old_coarse.points, new_coarse.points, coarse_change.changed),
        typical_radius(old_fine.reach));
    dirty = select(n, [&](std::size_t i) {
      return changed.within(old_positions[i], Scalar(old_fine.reach[i]));
    });
  }
  if (dirty.size() * kMaxIncrementalShare > n) return step;

  auto fine = std::make_shared<LevelState>();
  fine->points.positions = old_positions;
  // Attributes depend on the coarser level's attributes and the band factor, not on positions.
  fine->points.attributes = synthesize_attributes(
      new_coarse.points.attributes, details, options.scale_attributes ? options.band_factor : 1);
  fine->reach = old_fine.reach;
  PointSet& points = fine->points;
  const PointSet& coarse_points = new_coarse.with_normals();
  const MlsSurface surface = new_coarse.index ? MlsSurface(coarse_points, new_coarse.index, mls)
                                              : MlsSurface(coarse_points, mls);
  std::vector<Vec3> normals_q;
  synthesize_points(surface, details, options, &dirty, points.positions, nullptr, normals_q,
                    &fine->reach);
  std::vector<Index> moved;
  for (const Index i : dirty) {
    if (!same_bits(points.positions[i], old_positions[i])) moved.push_back(i);
  }
  step.stats.origin = LevelOrigin::kIncremental;
  step.stats.points = n;
  step.stats.synthesized = dirty.size();

  if (lazy_normals) {
    // n(q) of the others is the previous version's: nothing their synthesis reads changed. The
    // kd-tree waits for the normals too (the only ones to query it).
    fine->lazy = true;
    fine->normal_k = options.normal_k;
    fine->normals_q = old_fine.normals_q;
    for (std::size_t j = 0; j < dirty.size(); ++j) fine->normals_q[dirty[j]] = normals_q[j];
    fine->previous = old_fine_ptr;
    fine->moved = moved;
    fine->dirty = std::move(dirty);
    step.change.changed = moved;
    step.change.moved = std::move(moved);
    step.stats.changed = step.change.changed.size();
    step.level = std::move(fine);
    return step;
  }

  fine->index = std::make_shared<const KnnIndex>(points.positions, *old_fine.index, moved);
  points.normals = old_fine.points.normals;
  fine->normal_reach = old_fine.normal_reach;
  const std::vector<Index> which =
      redo_normals(surface, details, options, old_fine, dirty, moved, std::move(normals_q), *fine);
  step.change.moved = std::move(moved);
  for (const Index i : which) {
    if (!same_bits(points.positions[i], old_positions[i]) ||
        !same_bits(points.normals[i], old_fine.points.normals[i])) {
      step.change.changed.push_back(i);
    }
  }
  step.stats.normals = which.size();
  step.stats.changed = step.change.changed.size();
  step.level = std::move(fine);
  return step;
}

}  // namespace mps::detail
