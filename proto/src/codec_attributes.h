#pragma once
// Attribute channels in the point payloads of codec.cpp (issue 26): colour as a Draco COLOR
// attribute, every other channel as a GENERIC one, after POSITION and NORMAL, in the order the
// encoding names them. The payload carries no names: the decoder takes them, with the types and
// components, from a layout the stream header gives (StreamHeader.attributes).

#include <draco/compression/expert_encode.h>
#include <draco/point_cloud/point_cloud.h>

#include <string>
#include <vector>

#include "mps/point_set.h"

namespace mps::wire::detail {

/// Adds `names`' channels of `points` to `pc` (its point count set) in that order; the ids of the
/// float channels are appended to `float_ids` (for quantization). Float64 channels travel as
/// float32 when `float64_as_float32` (Draco quantizes float32 only). Throws InvalidInput on a
/// name `points` lacks.
void add_attributes(draco::PointCloud& pc, const PointSet& points,
                    const std::vector<std::string>& names, bool float64_as_float32,
                    std::vector<int>* float_ids);

/// The attributes of `pc` beside POSITION, NORMAL and GENERIC id `skip_unique_id` (none: -1),
/// in attribute order, named, typed and shaped as `layout` (whose values are ignored): InvalidInput
/// when their count or components differ, or a value does not fit its channel's type.
PointAttributes read_attributes(const draco::PointCloud& pc, const PointAttributes& layout,
                                const char* what);

}  // namespace mps::wire::detail
