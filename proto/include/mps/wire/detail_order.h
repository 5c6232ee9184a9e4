#pragma once
// The order of a level's details on the wire when the client accepts its points in any order
// (StreamLevelsRequest.any_order in details mode): each level's tuples grouped by t0, so that
// encode_details writes t0 as counts per coarse point (MPD3), and the finer level's triangles
// renumbered into that order. The client's levels are then permutations of the server's.

#include <string>
#include <vector>

#include "mps/details.h"
#include "mps/hierarchy.h"
#include "mps/point_set.h"
#include "mps/wire/codec.h"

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

/// What encode_bounded_details made.
struct BoundedDetails {
  std::string payload;    ///< MPD3, t1 and t2 as ranks among the client's nearest coarse points
  PointSet client_level;  ///< the level as the client synthesizes it from the payload
  std::size_t tilde_kept = 0;         ///< points whose delta_tilde is sent
  std::size_t corrections_added = 0;  ///< corrections beyond the analysis's own
  Scalar max_error = 0;  ///< largest coordinate error of client_level against the target
};

/// Closed-loop encoding of grouped details (group_by_t0) for a client that holds the coarser
/// level as `client_coarse` and synthesizes with `synthesis` and `options` (as
/// synthesize_received_level): the payload is decoded and synthesized here as the client will,
/// and every point that lands farther than `bound` (in any coordinate) from `target` (the level
/// as the server holds it, in the details' order) gets its delta_tilde back (the exact variant
/// sends none elsewhere) or, failing that, a correction (DetailLevel::corrected) quantized finely
/// enough to bring it within the bound. Coarser levels' errors therefore do not add up. The
/// guarantee holds for a client whose synthesis is bit-identical to this process's (the same
/// mps_core), as lossless details mode already requires.
BoundedDetails encode_bounded_details(const DetailLevel& details, const PointSet& client_coarse,
                                      const std::vector<Vec3>& target, const Hierarchy& synthesis,
                                      const SynthesisOptions& options, int level,
                                      DetailEncoding encoding, Scalar bound);

}  // namespace mps::wire
