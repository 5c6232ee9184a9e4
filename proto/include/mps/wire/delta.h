#pragma once
// Deltas of one level between two versions, for followed streams that accept them
// (StreamLevelsRequest.accept_deltas in mps.proto): the indices of the points whose values
// changed, ascending, and their new values. Encoded as a Draco point cloud with an index attribute
// (codec.h: encode_delta) or as raw numbers (raw.h: encode_raw_delta).

#include <vector>

#include "mps/point_set.h"

namespace mps::wire {

struct PointDelta {
  std::vector<Index> indices;  ///< ascending, each below the level's size
  PointSet points;             ///< points.positions[j] (and normals[j]) of point indices[j]

  std::size_t size() const { return indices.size(); }
};

/// The points of `after` whose position, or (with `with_normals`) normal, differs bit for bit
/// from `before`'s; the delta carries normals when `with_normals` and `after` has them.
/// InvalidInput unless both have the same size (and, with `with_normals`, both or neither have
/// normals: without, only positions are read).
PointDelta point_delta(const PointSet& before, const PointSet& after, bool with_normals);

/// Replaces the delta's points of `level`. InvalidInput on an index out of range or not
/// ascending, on sizes that differ, or on normals in the delta that the level lacks (or the
/// reverse): a delta must describe the level it is applied to.
void apply_point_delta(PointSet& level, const PointDelta& delta);

}  // namespace mps::wire
