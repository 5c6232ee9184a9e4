#pragma once
// The raw level encodings of mps.v1 (LEVEL_ENCODING_RAW_FLOAT32 / RAW_FLOAT64), for clients
// without Draco: no header, every point's x y z as IEEE-754 little-endian floats, then, when the
// level has normals, every point's nx ny nz the same way. Point order is kept.

#include <cstddef>
#include <string>
#include <string_view>

#include "mps/point_set.h"
#include "mps/wire/delta.h"

namespace mps::wire {

enum class RawPrecision {
  kFloat32,  ///< 4 bytes a number, rounded to nearest
  kFloat64,  ///< 8 bytes a number, exact
};

/// Bytes of a raw payload of `points` points.
std::size_t raw_points_bytes(std::size_t points, bool has_normals, RawPrecision precision);

/// Positions, then normals when `points` has them.
std::string encode_raw_points(const PointSet& points, RawPrecision precision);

/// The inverse. `point_count` and `has_normals` come from the level's chunk; InvalidInput when the
/// payload's size does not match them (whatever the count, however large). Does not check
/// finiteness.
PointSet decode_raw_points(std::string_view bytes, std::size_t point_count, bool has_normals,
                           RawPrecision precision);

/// A delta's raw payload: its indices as uint32 (little endian), then encode_raw_points of its
/// points (empty for an empty delta).
std::string encode_raw_delta(const PointDelta& delta, RawPrecision precision);

/// The inverse. `delta_points` and `has_normals` come from the level's chunk; InvalidInput when
/// the payload's size does not match them.
PointDelta decode_raw_delta(std::string_view bytes, std::size_t delta_points, bool has_normals,
                            RawPrecision precision);

}  // namespace mps::wire
