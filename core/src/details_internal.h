#pragma once
// Detail extraction for analysis (internal to mps_core): the fast variant's corrections fitted over
// the coarser level as fast synthesis rebuilds it, which differs from the exact one by up to the
// correction tolerance at each level, so that the fast variant stays exact level after level
// instead of compounding those differences.

#include <vector>

#include "mps/details.h"
#include "mps/mls.h"

namespace mps::detail {

/// extract_details() with the fast variant synthesized over `fast_coarse` (the same points as
/// `coarse`, as fast synthesis rebuilds them) instead of `coarse`. The public extract_details()
/// is this with fast_coarse = coarse.
DetailExtraction extract_details(const std::vector<Vec3>& fine, const MlsSurface& coarse,
                                 const MlsSurface& fast_coarse, const DetailOptions& options);

}  // namespace mps::detail
