#pragma once
// The order of a level's details on the wire when the client accepts its points in any order
// (StreamLevelsRequest.any_order in details mode): each level's tuples grouped by t0, so that
// encode_details writes t0 as counts per coarse point (MPD3), and the finer level's triangles
// renumbered into that order. The client's levels are then permutations of the server's.

#include <vector>

#include "mps/details.h"
#include "mps/hierarchy.h"
#include "mps/point_set.h"

namespace mps::wire {

struct GroupedDetails {
  /// The tuples in their new order, triangle indices in the coarser level's new order; corrected
  /// points renumbered and ascending again.
  DetailLevel details;
  /// new_index[i]: the position of the level's point i in the new order.
  std::vector<Index> new_index;
};

/// Orders `details` by (t0, t1, t2) after renumbering the triangles by `coarse_new_index` (the
/// coarser level's GroupedDetails::new_index; empty when it kept its order), ties by the
/// original order. Deterministic. InvalidInput on a triangle index outside `coarse_new_index`.
GroupedDetails group_by_t0(const DetailLevel& details, const std::vector<Index>& coarse_new_index);

/// `points` in a new order: out[new_index[i]] = points[i] (normals too).
PointSet reordered(const PointSet& points, const std::vector<Index>& new_index);

/// Zeroes delta_tilde wherever it is not needed (exact variant): where exact synthesis on
/// `coarse`, Eq. 15 started at r instead of at delta_tilde, still lands within `tolerance` of
/// `expected` (the level as synthesized with delta_tilde, in the details' order). A zero
/// delta_tilde costs a fraction of a bit (encode_details). `synthesis` gives the MLS options,
/// scaling and normal k. Returns how many points keep theirs.
std::size_t drop_unneeded_delta_tilde(DetailLevel& details, const PointSet& coarse,
                                      const std::vector<Vec3>& expected,
                                      const Hierarchy& synthesis, Scalar tolerance);

}  // namespace mps::wire
