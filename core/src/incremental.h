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

#include <atomic>
#include <cstddef>
#include <memory>
#include <mutex>
#include <vector>

#include "mps/details.h"
#include "mps/knn.h"
#include "mps/stats.h"
#include "mps/synthesis.h"

namespace mps::detail {

/// One level of a Model: its points, the kd-tree of their positions (null for a level below the
/// anchor, which nothing queries), and, for a synthesized level, the dependency radii.
///
/// A level made with lazy normals (the finest, under SynthesisOptions::lazy_normals) holds
/// positions and, per point, n(q) of its synthesis; its covariance normals (normal_reach, tree) are
/// made by the first with_normals(), from the previous version's normals where that version is
/// still held and has made them (only the points that depend on the edit), else in full. Either
/// way bit for bit what an eager synthesis computes: each normal is a function of its
/// k-neighbourhood and its n(q).
struct LevelState {
  LevelState() = default;
  LevelState(const LevelState&) = delete;
  LevelState& operator=(const LevelState&) = delete;

  /// Positions; normals too, but on a lazy level until with_normals() made them: only
  /// with_normals() may read points.normals there.
  PointSet points;
  /// Over points.positions; on a lazy level made with its normals (only they query it), and
  /// only with_normals() may read it there.
  std::shared_ptr<const KnnIndex> index;
  /// Per point, rounded up: the radius about it of a ball holding every point of the coarser
  /// level its synthesis read (+inf where a distance was not finite). Empty for a given level.
  std::vector<float> reach;
  /// Per point, rounded up: the radius of its covariance normal's k-neighbourhood in this level.
  /// Empty for a given level (and for a lazy one until its normals are made).
  std::vector<float> normal_reach;
  /// A lazy level's n(q) of every point (the normals' orientation references); empty otherwise.
  std::vector<Vec3> normals_q;
  std::size_t normal_k = 12;  ///< of a lazy level's normals
  /// A lazy level made incrementally: the previous version's level (while someone holds it), the
  /// points that moved against it and those synthesized again. Read and dropped by with_normals.
  std::weak_ptr<const LevelState> previous;
  std::vector<Index> moved, dirty;

  bool lazy = false;  ///< normals made by with_normals()
  /// The points with their normals, made here on a lazy level's first call (thread-safe).
  const PointSet& with_normals() const;
  /// Whether points.normals may be read without with_normals() (never waits).
  bool normals_ready() const { return !lazy || made_.load(std::memory_order_acquire); }
  bool synthesized() const { return reach.size() == points.size() && !points.empty(); }
  std::size_t bytes() const;

 private:
  void make_normals();
  mutable std::once_flag once_;
  mutable std::atomic<bool> made_{false};
};

/// Points whose normals a lazy level made, in this process (for tests: what a stream that did
/// not ask for normals must not have added to).
std::size_t lazy_normals_made();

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

/// The level `old` with `attributes` in place of its own (issue 26, attribute edits): its
/// positions, normals, kd-tree (shared) and dependency radii are old's, bit for bit. A lazy level
/// stays lazy: its normals are then old's once old has made them, else made as old would make
/// them.
std::shared_ptr<const LevelState> with_level_attributes(
    const std::shared_ptr<const LevelState>& old, PointAttributes attributes);

/// Level l synthesized in full from `coarse` (level l - 1, with its index and normals) and D^l;
/// its normals made lazily when `lazy_normals`.
std::shared_ptr<const LevelState> synthesize_level_state(const LevelState& coarse,
                                                         const DetailLevel& details,
                                                         const LevelSynthesisOptions& options,
                                                         const MlsOptions& mls,
                                                         bool lazy_normals = false);

struct LevelStep {
  std::shared_ptr<const LevelState> level;  ///< null: the caller synthesizes the level in full
  LevelChange change;                       ///< against old_fine
  LevelResynthesis stats;
};

/// Level l after the edit `coarse_change` of level l - 1 (old_coarse -> new_coarse): old_fine's
/// points that depend on a changed point are synthesized again (see the top of this file). Null
/// when old_fine holds no dependency radii, or when more than half of the level depends on the
/// change: then a full synthesis costs less than this one's bookkeeping (a rigid motion of the
/// whole coarser level, a band that changes everywhere). With `lazy_normals` (old_fine must be
/// lazy too, else null) the level's normals are left to its with_normals(): change.changed then
/// lists the moved points only, and stats.normals is 0.
LevelStep resynthesize_level_state(const LevelState& old_coarse, const LevelState& new_coarse,
                                   const LevelChange& coarse_change,
                                   const std::shared_ptr<const LevelState>& old_fine,
                                   const DetailLevel& details, const LevelSynthesisOptions& options,
                                   const MlsOptions& mls, bool lazy_normals = false);

}  // namespace mps::detail
