#pragma once
// Editing a level: deformations of the coarse points whose details ride along on synthesis
// (Sections 5 and 6: Figures 7c and 9), and band scaling.

#include <cstddef>
#include <memory>
#include <vector>

#include "mps/hierarchy.h"
#include "mps/stats.h"

namespace mps {

namespace detail {
struct LevelState;  // incremental.h
}  // namespace detail

/// x' = A x + t on every point; normals by the inverse transpose of A, renormalized.
/// Throws InvalidInput if A is singular or not finite.
void transform_points(PointSet& points, const Affine3x4& transform);

/// Region transform with smooth fall-off: x' = x + w(|x - c| / radius) (A x + t - x), with
/// w(s) = (1 - s^2)^3 for s < 1, else 0 (C2 at the rim). Normals are re-estimated by covariance
/// on the edited points, oriented like the old ones. Returns the number of points moved.
std::size_t transform_region(PointSet& points, const Affine3x4& transform, const Vec3& center,
                             Scalar radius, std::size_t normal_k = 12);

/// Explicit new positions for listed points; normals re-estimated as in transform_region.
/// Throws InvalidInput on an out-of-range or repeated index, or a non-finite position.
void set_positions(PointSet& points, const std::vector<Index>& indices,
                   const std::vector<Vec3>& positions, std::size_t normal_k = 12);

/// An immutable snapshot of an edited hierarchy: the stored details, the level the current
/// synthesis starts from (0, or the last deformed level), the committed band factors and every
/// level's current points. Copies share everything that an edit did not change, so keeping one
/// snapshot per version is cheap.
///
/// Edits are incremental: a model keeps each level's kd-tree and, per synthesized point, the
/// reach of what its synthesis read, so that deformed() synthesizes again only the points of the
/// finer levels that depend on a point the edit changed. Every level comes out bit for bit as a
/// full synthesis of the edited level would make it; where most of a level depends on the change
/// (a rigid motion of a whole level), that level is synthesized in full.
class Model {
 public:
  Model(std::shared_ptr<const Hierarchy> hierarchy, SynthesisOptions synthesis = {});
  /// The model whose levels 0..levels.size() - 1 are `levels` (the anchor is the last of them, as
  /// level(0..anchor_level()) of a model read them) and whose finer levels are synthesized with
  /// `synthesis`: what a store needs to bring a saved version back. Throws InvalidInput on a
  /// level count or point count that does not fit `hierarchy`.
  static Model restored(std::shared_ptr<const Hierarchy> hierarchy, SynthesisOptions synthesis,
                        std::vector<PointSet> levels);

  const Hierarchy& hierarchy() const { return *hierarchy_; }
  std::shared_ptr<const Hierarchy> hierarchy_ptr() const { return hierarchy_; }
  int level_count() const { return static_cast<int>(levels_.size()); }
  const PointSet& level(int level) const;
  std::shared_ptr<const PointSet> level_ptr(int level) const;
  /// Level the current finer levels are synthesized from.
  int anchor_level() const { return anchor_level_; }
  const SynthesisOptions& synthesis_options() const { return synthesis_; }

  /// A new model whose level `level` is `points` (same count; normals are computed where missing
  /// and normalized where they differ from this model's) and whose finer levels are
  /// re-synthesized from it, incrementally where this model's finer levels were synthesized from
  /// `level` (the anchor is at or below it). Coarser levels are kept. An earlier deformation of a
  /// finer level is replaced (its levels are re-synthesized from the stored details, in full).
  Model deformed(int level, PointSet points) const;
  /// A new model with these committed band factors; the levels above the anchor are
  /// re-synthesized from the first whose band factor changed (factors of bands below the anchor
  /// have no effect until it moves down).
  Model with_band_factors(std::vector<Scalar> factors) const;

  /// How each level of this model was made from the model it was derived from (every level
  /// kGiven or kFull for a model built from a hierarchy), index = level.
  const std::vector<LevelResynthesis>& resynthesis() const { return resynthesis_; }
  /// Heap bytes beside the levels' points: the kd-trees and dependency radii kept for
  /// incremental edits (trees shared with other versions counted here too).
  std::size_t index_bytes() const;

 private:
  Model() = default;  // for restored()
  /// Levels anchor_level_ + 1 .. finest synthesized in full from levels_[from - 1] on, from = the
  /// first of them (levels_ holds from levels).
  void synthesize_from(int from);
  std::shared_ptr<const Hierarchy> hierarchy_;
  SynthesisOptions synthesis_;
  int anchor_level_ = 0;
  std::vector<std::shared_ptr<const detail::LevelState>> levels_;
  std::vector<LevelResynthesis> resynthesis_;
};

}  // namespace mps
