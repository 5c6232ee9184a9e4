#pragma once
// Editing a level: deformations of the coarse points whose details ride along on synthesis
// (Sections 5 and 6: Figures 7c and 9), and band scaling.

#include <cstddef>
#include <functional>
#include <memory>
#include <vector>

#include "mps/attributes.h"
#include "mps/hierarchy.h"
#include "mps/stats.h"

namespace mps {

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
  /// Copies share the levels (each copy holds its own small table of them).
  Model(const Model& other);
  Model(Model&& other) noexcept;
  Model& operator=(const Model& other);
  Model& operator=(Model&& other) noexcept;
  ~Model();
  /// The model whose levels 0..levels.size() - 1 are `levels` (the anchor is the last of them, as
  /// level(0..anchor_level()) of a model read them) and whose finer levels are synthesized with
  /// `synthesis`: what a store needs to bring a saved version back. Throws InvalidInput on a
  /// level count or point count that does not fit `hierarchy`.
  static Model restored(std::shared_ptr<const Hierarchy> hierarchy, SynthesisOptions synthesis,
                        std::vector<PointSet> levels);

  const Hierarchy& hierarchy() const;
  std::shared_ptr<const Hierarchy> hierarchy_ptr() const;
  int level_count() const;
  /// Points of level `level` (never waits; throws InvalidInput on a level out of range).
  std::size_t point_count(int level) const;
  /// The points of a level. On a deferred model (deformed_deferred) a level not made yet is
  /// waited for (or made here, when nobody has started finish()); what its synthesis or check
  /// threw is rethrown.
  const PointSet& level(int level) const;
  std::shared_ptr<const PointSet> level_ptr(int level) const;
  /// The positions of a level, without its normals: waits for a deferred level's positions but
  /// never for normals made lazily (SynthesisOptions::lazy_normals).
  std::shared_ptr<const std::vector<Vec3>> positions_ptr(int level) const;
  /// The attributes of a level, as positions_ptr: never waits for lazily made normals.
  std::shared_ptr<const PointAttributes> attributes_ptr(int level) const;
  /// Per point of a level synthesized from the one below it (those above the anchor), rounded up:
  /// the radius about the point of a ball that holds every point of level - 1 its synthesis read
  /// (base triangle, MLS neighbourhoods); +inf where a distance was not finite. Empty for a level
  /// given as such (the anchor and below). Region streams of details (mps.proto StreamRegion)
  /// send the coarser points these balls hold.
  std::shared_ptr<const std::vector<float>> synthesis_reach(int level) const;
  /// Per point of a synthesized level, rounded up: the radius of its covariance normal's
  /// k-neighbourhood in the level (makes a lazy level's normals first); empty for a given level.
  std::shared_ptr<const std::vector<float>> normal_reach(int level) const;
  /// Whether level(level) would answer without computing normals (false for a deferred level
  /// not made yet; never waits).
  bool normals_ready(int level) const;
  /// Points whose normals were computed lazily, in this process: a counter for tests.
  static std::size_t lazy_normals_made();
  /// Whether level(level) answers without waiting (always, but on a deferred model).
  bool level_ready(int level) const;
  /// Level the current finer levels are synthesized from.
  int anchor_level() const;
  const SynthesisOptions& synthesis_options() const;

  /// A new model whose level `level` is `points` (same count; normals are computed where missing
  /// and normalized where they differ from this model's) and whose finer levels are
  /// re-synthesized from it, incrementally where this model's finer levels were synthesized from
  /// `level` (the anchor is at or below it). Coarser levels are kept. An earlier deformation of a
  /// finer level is replaced (its levels are re-synthesized from the stored details, in full).
  Model deformed(int level, PointSet points) const;

  /// Sees each level a deferred model makes, as it is made and before anyone can read it; what
  /// it throws becomes the error of that level and of every finer one. A level whose normals are
  /// made lazily (SynthesisOptions::lazy_normals) is seen with its positions alone.
  using LevelCheck = std::function<void(int level, const PointSet& points)>;
  /// deformed(), deferred: the model returned holds levels 0..`level` (the coarser ones, the
  /// given one and its kd-tree), its anchor and factors at once, and the finer levels are made,
  /// coarsest first, by finish(), which the caller runs on a thread of its own. Readers of a
  /// finer level wait for it (level by level: a reader of level l waits for level l only), or
  /// run finish() themselves when nobody has started it. The levels are bit for bit those of
  /// deformed(). Throws what deformed() throws about `points` (before anything is deferred);
  /// errors of the synthesis itself, and what `check` throws, go to the readers of the level
  /// where they happened and of every finer one. Copies share the deferred work.
  Model deformed_deferred(int level, PointSet points, LevelCheck check = {}) const;
  /// Makes the levels a deferred model still lacks: returns at once when there are none, waits
  /// while another thread makes them. Never throws (errors go to the levels' readers).
  void finish() const;
  /// A new model with these committed band factors; the levels above the anchor are
  /// re-synthesized from the first whose band factor changed (factors of bands below the anchor
  /// have no effect until it moves down). `check`, when given, sees each re-synthesized level
  /// as it is made, before the next one: what it throws (a level out of reach, a caller gone)
  /// stops the synthesis and propagates.
  Model with_band_factors(std::vector<Scalar> factors, const LevelCheck& check = {}) const;
  /// with_band_factors() that also sets SynthesisOptions::scale_attributes (issue 26): with it
  /// the factors scale the attribute residuals too. A band whose factor is 1 is the same either
  /// way; the others above the anchor are synthesized again where the flag changes.
  Model with_band_scaling(std::vector<Scalar> factors, bool scale_attributes,
                          const LevelCheck& check = {}) const;

  /// Issue 26, attribute edits: a new model whose level `level` carries `attributes` (the
  /// level's own layout: the same channels with the same names, types and components, and
  /// values validate_attributes accepts) and whose finer levels' attributes are synthesized again
  /// from it with the stored attribute residuals (synthesize_attributes; the band factors scale
  /// them where SynthesisOptions::scale_attributes says so). Positions and normals of every level
  /// are this model's, bit for bit (kd-trees shared): nothing but attributes is computed. The
  /// anchor becomes max(anchor, level), so that the levels a version keeps (0..anchor) hold the
  /// edited values; an earlier attribute edit of a finer level gives way to what the residuals
  /// make of this one, as an earlier deformation of a finer level gives way to a deformation.
  /// Throws InvalidInput on a bad level or layout (the model is unchanged); waits for a
  /// deferred model's levels (and rethrows what one threw).
  Model with_attributes(int level, PointAttributes attributes) const;

  /// How each level of this model was made from the model it was derived from (every level
  /// kGiven or kFull for a model built from a hierarchy), index = level. Waits for a deferred
  /// model's levels (the stats of a level that failed are absent).
  const std::vector<LevelResynthesis>& resynthesis() const;
  /// Heap bytes beside the levels' points: the kd-trees and dependency radii kept for
  /// incremental edits (trees shared with other versions counted here too). Never waits: a
  /// deferred level not made yet counts as the level it replaces.
  std::size_t index_bytes() const;

 private:
  /// editing.cpp: the levels, their kd-trees and dependency radii, and the deferred work.
  struct State;
  explicit Model(std::unique_ptr<State> state);
  std::unique_ptr<State> s_;
};

}  // namespace mps
