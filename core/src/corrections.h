#pragma once
// The corrections of DetailLevel (exactness by construction), for the fast variant over a coarser
// level that fast synthesis rebuilds: internal to mps_core (analysis).

#include <vector>

#include "mps/details.h"
#include "mps/mls.h"

namespace mps::detail {

/// Residual p - p' in the frame of a correction (detail::correction_frame), as stored.
std::array<DetailScalar, 3> local_correction(const Mat3& frame, const Vec3& residual);

/// Fast synthesis of each detail over `fast_coarse` (the coarser level as the fast variant
/// rebuilds it, which differs from the exact one by up to the correction tolerance at each level),
/// and the fast corrections refitted to it, so that the fast variant stays exact level after level
/// instead of compounding those differences. Points the fast variant misses by more than the
/// tolerance join details.corrected, with an exact correction fitted against `exact_coarse` and
/// `exact_synthesized` (each fine point as exact synthesis rebuilds it), which is updated. Returns
/// the fine points as fast synthesis rebuilds them; `fast_normals_q` gets their n(q).
std::vector<Vec3> fit_fast_corrections(const MlsSurface& exact_coarse, const MlsSurface& fast_coarse,
                                       const std::vector<Vec3>& fine, const DetailOptions& options,
                                       DetailLevel& details, std::vector<Vec3>& exact_synthesized,
                                       std::vector<Vec3>& fast_normals_q);

}  // namespace mps::detail
