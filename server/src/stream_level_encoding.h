#pragma once
// How each level of a stream is encoded: the bits of a level sent as points (spacing-relative
// bits, the raised base of a details stream), the steps of an ordered detail level, the error
// bound of a grouped one, and the cache keys that spell each encoding out.

#include <string>
#include <vector>

#include "mps/editing.h"
#include "mps/wire/codec.h"
#include "stream_plan.h"

namespace mps::server {

// The error budget of a quantized details-mode stream with detail_bits 0: the finest level
// should carry the error points mode has at position_bits, E = half a step of the finest level's
// box in RMS (3D). The errors of the levels add up (a coarse error rides along with the details,
// each level's quantization adds its own), so the variance E^2 is shared; the rate is smallest
// when each level's share is proportional to its point count. The points level the details start
// from gets the position bits that fit its share, the detail levels share what is left.
struct DetailsBudget {
  int base_bits = 0;              ///< bits of the last points level; 0 keeps position_bits
  int normal_bits = 0;            ///< at least these normal bits on that level
  std::vector<Scalar> level_rms;  ///< per level: the RMS its detail quantization may add
};
DetailsBudget details_budget(const Model& model, const StreamPlan& plan);

/// The Draco settings of `level` (of `points` points) sent as points.
wire::PointEncoding points_level_encoding(const Model& model, const StreamPlan& plan,
                                          const DetailsBudget& budget, int level,
                                          std::size_t points);

/// The encoding of an ordered detail level: its steps from detail_bits or the budget's share.
wire::DetailEncoding ordered_details_encoding(const Model& model, const StreamPlan& plan,
                                              const DetailsBudget& budget,
                                              const DetailLevel& details, int level);

/// The error bound of a grouped (closed-loop) detail level: the target level's is one Draco
/// download's at position_bits, a coarser one's that of spacing-relative bits.
Scalar grouped_bound(const Model& model, const StreamPlan& plan, int level);

/// Every parameter of an encoding, spelled out (doubles in hex: exact), as a cache key.
std::string points_key(const wire::PointEncoding& e);
std::string details_key(const wire::DetailEncoding& e);

}  // namespace mps::server
