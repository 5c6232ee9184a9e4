#pragma once
// Statistics a user can read: per-point outcomes, points per level, bytes, time per stage.

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

namespace mps {

/// Outcome of extracting one detail (Section 4.2). A point can carry several flags; each is
/// counted separately.
struct DetailOutcomeCounts {
  std::size_t converged = 0;         ///< non-orthogonal projection met Eq. 14's tolerance
  std::size_t damped = 0;            ///< needed the backtracking of Case 1
  std::size_t jittered = 0;          ///< needed at least one jitter restart (Case 2)
  std::size_t gave_up = 0;           ///< no restart met the tolerance; best iterate kept
  std::size_t outside_triangle = 0;  ///< r has a negative barycentric coordinate
  std::size_t boundary_case = 0;     ///< base triangle chosen by the boundary rule
  /// The regular case succeeded only on a wider neighbourhood: the sphere of the paper, or
  /// DetailOptions::wide_neighbourhood_k nearest points.
  std::size_t sphere_retry = 0;
  std::size_t projection_failed = 0; ///< Psi did not converge; q is its last iterate
  // Beyond the paper (each point also counts in `converged` or `gave_up` above):
  std::size_t robust_solve = 0;          ///< Eqs. 8-9 needed Newton's method or a continuation
  std::size_t alternative_triangle = 0;  ///< T replaced by a triangle whose plane passes near q
  std::size_t projection_rescued = 0;    ///< Psi needed damping, Newton or a continuation
  /// T was found by the exhaustive search of an enclosing triangle (each point also counts in
  /// `sphere_retry` when that search ran on a wider neighbourhood).
  std::size_t exhaustive_triangle = 0;
  /// The synthesized detail missed p by more than DetailOptions::correction_tolerance: the tuple
  /// carries a correction (DetailLevel::corrected).
  std::size_t corrected = 0;

  DetailOutcomeCounts& operator+=(const DetailOutcomeCounts& o);
};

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
