#pragma once
// Detail extraction for analysis (internal to mps_core): the fast variant's corrections fitted over
// the coarser level as fast synthesis rebuilds it, which differs from the exact one by up to the
// correction tolerance at each level, so that the fast variant stays exact level after level
// instead of compounding those differences.

#include <vector>

#include "mps/details.h"
#include "mps/mls.h"

namespace mps::detail {

/// An extraction of `n` details with every per-point array sized (the fast variant's too when
/// `fast`), the corrections empty.
DetailExtraction sized_extraction(std::size_t n, bool fast);

/// The counts of each outcome flag (DetailOutcomeFlag) over the points.
DetailOutcomeCounts count_outcomes(const std::vector<std::uint16_t>& outcome);

/// extract_details() with the fast variant synthesized over `fast_coarse` (the same points as
/// `coarse`, as fast synthesis rebuilds them) instead of `coarse`. The public extract_details()
/// is this with fast_coarse = coarse. With `reach` (resized to the fine points), reach[i] is the
/// radius about fine[i] of a ball holding every coarse point and every k-neighbourhood that the
/// synthesis of detail i read, in both variants (rounded up, see rounded_up_reach): a tiled
/// analysis keeps a detail computed over a tile's context only where that ball lies inside it.
DetailExtraction extract_details(const std::vector<Vec3>& fine, const MlsSurface& coarse,
                                 const MlsSurface& fast_coarse, const DetailOptions& options,
                                 std::vector<float>* reach = nullptr);

}  // namespace mps::detail
