#pragma once
// Statistics a user can read: per-point outcomes, points per level, bytes, time per stage.

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "mps/tiling.h"

namespace mps {

/// The outcomes of extracting one detail (Section 4.2), one X(name) each. This list is the only
/// place they are written out: the struct below, its sum, the wire's OutcomeCounts (whose field
/// names are these), the CLI's JSON and the bench all expand it, and a test checks that every
/// one reaches the wire and back (wire_codec_test, OutcomeTable). Each name's meaning:
///   converged            non-orthogonal projection met Eq. 14's tolerance
///   damped               needed the backtracking of Case 1
///   jittered             needed at least one jitter restart (Case 2)
///   gave_up              no restart met the tolerance; best iterate kept
///   outside_triangle     r has a negative barycentric coordinate
///   boundary_case        base triangle chosen by the boundary rule
///   sphere_retry         the regular case succeeded only on a wider neighbourhood: the sphere of
///                        the paper, or DetailOptions::wide_neighbourhood_k nearest points
///   projection_failed    Psi did not converge; q is its last iterate
/// Beyond the paper (each point also counts in `converged` or `gave_up`):
///   robust_solve         Eqs. 8-9 needed Newton's method or a continuation
///   alternative_triangle T replaced by a triangle whose plane passes near q
///   projection_rescued   Psi needed damping, Newton or a continuation
///   exhaustive_triangle  T was found by the exhaustive search of an enclosing triangle (each
///                        point also counts in `sphere_retry` when that search ran on a wider
///                        neighbourhood)
///   corrected            the synthesized detail missed p by more than
///                        DetailOptions::correction_tolerance: the tuple carries a correction
///                        (DetailLevel::corrected)
#define MPS_DETAIL_OUTCOMES(X) \
  X(converged)                 \
  X(damped)                    \
  X(jittered)                  \
  X(gave_up)                   \
  X(outside_triangle)          \
  X(boundary_case)             \
  X(sphere_retry)              \
  X(projection_failed)         \
  X(robust_solve)              \
  X(alternative_triangle)      \
  X(projection_rescued)        \
  X(exhaustive_triangle)       \
  X(corrected)

/// Outcome counts of extracting details. A point can carry several flags; each is counted
/// separately.
struct DetailOutcomeCounts {
#define MPS_OUTCOME_FIELD(name) std::size_t name = 0;
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_FIELD)
#undef MPS_OUTCOME_FIELD

  DetailOutcomeCounts& operator+=(const DetailOutcomeCounts& o);
  bool operator==(const DetailOutcomeCounts&) const = default;
};

/// The number of outcomes in MPS_DETAIL_OUTCOMES.
inline constexpr int kDetailOutcomeCount = 0
#define MPS_OUTCOME_ONE(name) +1
    MPS_DETAIL_OUTCOMES(MPS_OUTCOME_ONE)
#undef MPS_OUTCOME_ONE
    ;

/// Wall-clock seconds of one named stage.
struct StageTime {
  std::string stage;
  double seconds = 0;
};

/// Adds `seconds` to the entry of `stages` named `stage`, appending the entry on first use (so a
/// stage run once per level sums over the levels).
void add_stage(std::vector<StageTime>& stages, const std::string& stage, double seconds);

struct LevelStats {
  int level = 0;
  std::size_t points = 0;
  DetailOutcomeCounts outcomes;  ///< of the details of this level (empty for level 0)
  /// Points of this level (a coarser one) whose k-neighbourhood still fails Section 4.1's
  /// condition: refinement's budget ran out before it split them (CoarseningOptions::min_reduction).
  std::size_t failing_neighbourhoods = 0;
};

struct AnalysisStats {
  std::vector<LevelStats> levels;  ///< index = level, 0 coarsest
  std::size_t input_points = 0;
  std::size_t input_bytes = 0;      ///< positions (and normals) as float32
  std::size_t structure_bytes = 0;  ///< level 0 plus all detail tuples, as stored
  std::vector<StageTime> stages;
  double total_seconds = 0;
  /// Why the hierarchy has the depth it has, in one sentence.
  std::string depth;
  /// How the analysis was tiled (tiling.h); empty when it ran on the whole model as one tile.
  TileLayout tiles;
  /// A re-analysis after points were added or erased (points_change.h, issue 27): the points the
  /// change added to, and removed from, the finest level it started from (0 and 0 otherwise).
  std::size_t points_added = 0;
  std::size_t points_removed = 0;
  DetailOutcomeCounts totals() const;
};

struct SynthesisStats {
  std::size_t points = 0;
  std::size_t intersection_failures = 0;  ///< Eq. 15 did not converge; last iterate used
  std::vector<StageTime> stages;
  double total_seconds = 0;
};

/// How a level of an edited Model (editing.h) came from the version it was made from.
enum class LevelOrigin {
  kKept,         ///< the previous version's level, shared: nothing it depends on changed
  kGiven,        ///< the level the edit gave (the deformed level), or the hierarchy's base
  kIncremental,  ///< only the points whose synthesis reads a changed coarser point were redone
  kFull,         ///< synthesized in full (most of it depends on the change, or nothing to reuse)
};

struct LevelResynthesis {
  int level = 0;
  LevelOrigin origin = LevelOrigin::kFull;
  std::size_t points = 0;       ///< of the level
  std::size_t synthesized = 0;  ///< points whose position was synthesized
  std::size_t normals = 0;      ///< points whose normal was computed
  /// Points whose position or normal differ (bit for bit) from the previous version's.
  std::size_t changed = 0;
};

}  // namespace mps
