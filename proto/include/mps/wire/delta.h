#pragma once
// Deltas of one level between two versions, for followed streams that accept them
// (StreamLevelsRequest.accept_deltas in mps.proto): the indices of the points whose values
// changed, ascending, and their new values. Encoded as a Draco point cloud with an index attribute
// (codec.h: encode_delta) or as raw numbers (raw.h: encode_raw_delta).

#include <string>
#include <vector>

#include "mps/point_set.h"

namespace mps::wire {

struct PointDelta {
  std::vector<Index> indices;  ///< ascending, each below the level's size
  /// points.positions[j] (and normals[j]) of point indices[j]; with channels (issue 26),
  /// points.attributes their values of point indices[j].
  PointSet points;

  std::size_t size() const { return indices.size(); }
};

/// The points of `after` whose position, or (with `with_normals`) normal, differs bit for bit
/// from `before`'s; the delta carries normals when `with_normals` and `after` has them.
/// InvalidInput unless both have the same size (and, with `with_normals`, both or neither have
/// normals: without, only positions are read).
PointDelta point_delta(const PointSet& before, const PointSet& after, bool with_normals);

/// The same with the attribute channels `attributes` (issue 26, by name, in that order): a point
/// whose values of one of them differ, bit for bit, is in the delta too, which carries the
/// channels of every point it lists. InvalidInput on a channel one of the levels lacks (or of
/// other types or components).
PointDelta point_delta(const PointSet& before, const PointSet& after, bool with_normals,
                       const std::vector<std::string>& attributes);

/// Replaces the delta's points of `level`. InvalidInput on an index out of range or not
/// ascending, on sizes that differ, or on normals in the delta that the level lacks (or the
/// reverse), or on channels in the delta that the level lacks (by name, type and components):
/// a delta must describe the level it is applied to.
void apply_point_delta(PointSet& level, const PointDelta& delta);

}  // namespace mps::wire
