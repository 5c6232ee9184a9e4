#pragma once
// Incremental synthesis: after an edit of one level, each finer level is synthesized again only
// at the points whose synthesis reads something the edit changed; the others keep their floats,
// which are the ones full synthesis computes (every point is a function of what it reads).
// Internal to mps_core: Model (editing.h) keeps one LevelState per level.
//
// What a point of level l reads (the dependency, from the code):
//  - its position p: the three base-triangle vertices of level l-1 (r, the delta scaling, the
//    correction frame) and, for every MLS frame evaluated at some x (n(r), each Eq. 15 step and
//    its bracketed fallback, n(q) of the fast variant), the positions and normals of the k
//    nearest points of x in level l-1 (MlsSurface sums over them alone; the kd-tree behind it
//    and its neighbour cache answer as a function of the positions only). All of them lie in a
//    ball about p of radius LevelState::reach, recorded as the point is synthesized. The
//    k-neighbourhood of x stays the same set, with the same values, when no changed point of
//    level l-1 was or is within it: so p is unchanged unless some changed point of level l-1,
//    at its old or at its new position, lies within reach of p.
//  - its normal: the positions of its own k nearest points in level l (covariance, Eq. 1) and
//    the sign of n(q) of its own synthesis. Unless its position was synthesized again, it changes
//    only when a moved point of level l was or is within its neighbourhood's radius
//    (LevelState::normal_reach); then n(q) is recomputed by synthesizing the point again (its
//    position comes out as it was).
// Level l + 1 then depends on the points of level l whose position or normal changed.

#include <cstddef>
#include <memory>
#include <vector>

#include "mps/details.h"
#include "mps/knn.h"
#include "mps/stats.h"
#include "mps/synthesis.h"

namespace mps::detail {

/// One level of a Model: its points, the kd-tree of their positions (null for a level below the
/// anchor, which nothing queries), and, for a synthesized level, the dependency radii.
struct LevelState {
  PointSet points;
  std::shared_ptr<const KnnIndex> index;  ///< over points.positions
  /// Per point, rounded up: the radius about it of a ball holding every point of the coarser
  /// level its synthesis read (+inf where a distance was not finite). Empty for a given level.
  std::vector<float> reach;
  /// Per point, rounded up: the radius of its covariance normal's k-neighbourhood in this level.
  /// Empty for a given level.
  std::vector<float> normal_reach;

  bool synthesized() const { return reach.size() == points.size() && !points.empty(); }
  std::size_t bytes() const;
};

/// What differs, bit for bit, between two versions of one level (ascending indices).
struct LevelChange {
  std::vector<Index> moved;    ///< position differs
  std::vector<Index> changed;  ///< position or normal differs (moved included)
};
LevelChange level_change(const PointSet& before, const PointSet& after);

/// A level given as such (the base, a deformed level), with a kd-tree when `with_index`: updated
/// from previous->index (the same level before the edit, `change` its difference) when there is
/// one, else built.
std::shared_ptr<const LevelState> given_level(PointSet points, bool with_index,
                                              const LevelState* previous = nullptr,
                                              const LevelChange* change = nullptr);

/// Level l synthesized in full from `coarse` (level l - 1, with its index) and D^l.
std::shared_ptr<const LevelState> synthesize_level_state(const LevelState& coarse,
                                                         const DetailLevel& details,
                                                         const LevelSynthesisOptions& options,
                                                         const MlsOptions& mls);

struct LevelStep {
  std::shared_ptr<const LevelState> level;  ///< null: the caller synthesizes the level in full
  LevelChange change;                       ///< against old_fine
  LevelResynthesis stats;
};

/// Level l after the edit `coarse_change` of level l - 1 (old_coarse -> new_coarse): old_fine's
/// points that depend on a changed point are synthesized again (see the top of this file). Null
/// when old_fine holds no dependency radii, or when more than half of the level depends on the
/// change: then a full synthesis costs less than this one's bookkeeping (a rigid motion of the
/// whole coarser level, a band that changes everywhere).
LevelStep resynthesize_level_state(const LevelState& old_coarse, const LevelState& new_coarse,
                                   const LevelChange& coarse_change, const LevelState& old_fine,
                                   const DetailLevel& details, const LevelSynthesisOptions& options,
                                   const MlsOptions& mls);

}  // namespace mps::detail
