#pragma once
// Attribute residuals of a detail level on the wire (issue 26, details mode): the block that
// follows a level's detail tuples in its payload (LevelChunk.attribute_bytes says how long it is).
// The residuals are those of mps/attribute_details.h, computed over the tuples as the client
// decodes them, so that its synthesis rebuilds every value bit for bit.
//
// Layout ("MPA1"): the magic, a varint point count, a varint channel count, then per channel
// (in StreamHeader.attributes' order) a method byte and its values:
//  - 1, integer channels whose residuals are all within +-2^15: one symbol stream (a varint count
//    of points * components, then Draco's rANS symbols of the zigzagged residuals);
//  - 0, other integer channels: points * components zigzagged residuals as varints;
//  - 2, float channels: points * components pairs (r, e) of IEEE-754 float64, little endian.

#include <cstddef>
#include <string>
#include <string_view>
#include <vector>

#include "mps/attributes.h"

namespace mps::wire {

/// The block of `residuals` (one vector per channel of `layout`, as attribute_residuals gives
/// them) for a level of `points` points. Throws InvalidInput when the sizes do not fit.
std::string encode_attribute_residuals(const std::vector<std::vector<double>>& residuals,
                                       const PointAttributes& layout, std::size_t points);

/// The inverse, checked against `layout` and `points`: InvalidInput on a wrong magic, count,
/// method, a truncated block, trailing bytes, or a residual that is not finite (a float pair's e
/// may be +inf, its fallback).
std::vector<std::vector<double>> decode_attribute_residuals(std::string_view bytes,
                                                            const PointAttributes& layout,
                                                            std::size_t points);

}  // namespace mps::wire
