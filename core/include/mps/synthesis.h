#pragma once
// Synthesis (Section 5): rebuild a finer level from the coarser one and the stored details.

#include <cstddef>
#include <vector>

#include "mps/details.h"
#include "mps/mls.h"
#include "mps/stats.h"

namespace mps {

enum class SynthesisVariant {
  kExact,  ///< q by intersecting the line (r, n(r)) with S_{P^{l-1}} (Eq. 15,
           ///< MlsSurface::intersect_line from r + delta_tilde n(r))
  kFast,   ///< q = r + delta_tilde n(r) (needs stored delta_tilde)
};

struct LevelSynthesisOptions {
  SynthesisVariant variant = SynthesisVariant::kExact;
  /// Band scaling: multiplies delta of this level (1 reproduces the input, 0 puts the points on
  /// the coarser MLS surface).
  Scalar band_factor = 1;
  /// Issue 26: band_factor also multiplies this level's attribute residuals (false: attributes
  /// are rebuilt as stored, whatever the band factor).
  bool scale_attributes = false;
  DetailScaling scaling = DetailScaling::kNone;
  /// k of the covariance normals computed on the synthesized points.
  std::size_t normal_k = 12;
  /// Levels of fewer details are synthesized on one thread: a few hundred points (an incremental
  /// step's) take less than a parallel region costs on a loaded machine.
  std::size_t parallel_min_points = 1024;
};

struct LevelSynthesis {
  PointSet points;                 ///< positions and covariance normals of P^l
  std::vector<Vec3> base_points;   ///< q for each point (on S_{P^{l-1}})
  std::size_t intersection_failures = 0;
};

/// The frame of a detail's correction (DetailLevel::corrected) on base triangle (p0, p1, p2):
/// columns e1 = (p1 - p0) / |p1 - p0|, n_T x e1 and n_T, each times the mean edge length, so that
/// a correction follows the triangle through a deformation. A degenerate triangle (no n_T) gives
/// the coordinate axes times its longest edge (times 1 when its vertices coincide). Synthesis
/// adds f F c to the point, f the band factor.
Mat3 correction_frame(const Vec3& p0, const Vec3& p1, const Vec3& p2);

/// P^l from S_{P^{l-1}} and D^l. Throws InvalidInput if a triangle index is out of range of the
/// coarse level, or kFast is asked without stored delta_tilde.
LevelSynthesis synthesize_level(const MlsSurface& coarse, const DetailLevel& details,
                                const LevelSynthesisOptions& options = {});

}  // namespace mps
