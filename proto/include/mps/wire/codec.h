#pragma once
// Draco encoding of what travels on the wire: point sets (a level's positions and normals) and
// detail levels (the tuples of Section 4.2). Sequential encoding only, so the i-th point stays the
// i-th point (details reference coarse-level indices), and nothing is ever deduplicated.
//
// Every decoder treats its input as hostile: a truncated or corrupted payload, a wrong attribute
// layout or an out-of-range index raises mps::InvalidInput with a message naming the problem.

#include <cstddef>
#include <string>
#include <string_view>
#include <vector>

#include "mps/details.h"
#include "mps/point_set.h"

namespace mps::wire {

/// How point coordinates are stored.
enum class Precision {
  kFloat64,    ///< raw doubles: decoding gives back the exact values (the wire's lossless mode)
  kFloat32,    ///< raw floats: what other Draco tools read (e.g. .drc files for draco_decoder)
  kQuantized,  ///< Draco quantization: positions over the set's bounding box, octahedral normals
};

struct PointEncoding {
  Precision precision = Precision::kQuantized;
  /// Bits per position coordinate over the bounding box's largest side (kQuantized only, 1..30).
  /// Each coordinate is then within 0.5 / (2^bits - 1) of the largest side.
  int position_bits = 14;
  /// Bits of the octahedral normal quantization (kQuantized only, 1..30).
  int normal_bits = 10;
  /// Draco's encoding speed, 0 (best compression) .. 10 (fastest).
  int speed = 5;
};

/// A Draco point cloud with POSITION and, when present, NORMAL, in point order.
std::string encode_points(const PointSet& points, const PointEncoding& encoding = {});

/// Decodes a Draco point cloud or mesh (its vertices, in the decoded order). Normals are kept when
/// the payload has a 3-component NORMAL attribute. Does not check finiteness (callers that take
/// untrusted input run validate_point_set).
PointSet decode_points(std::string_view bytes);

struct DetailEncoding {
  /// Float32 scalars stored raw: decoding gives back the stored tuples bit for bit.
  bool lossless = false;
  /// Quantization bits of beta1, beta2 (together, over their range), when not lossless (1..30).
  int beta_bits = 16;
  /// Quantization bits of delta and delta_tilde (each over its range), when not lossless (1..30).
  int delta_bits = 16;
  /// Send delta_tilde (only the fast synthesis variant needs it).
  bool with_delta_tilde = false;
  /// Draco's encoding speed, 0 .. 10.
  int speed = 5;
};

/// The tuples of one level as a Draco point cloud of generic attributes, one entry per fine
/// point. Triangle indices go through a move-to-front list of recently used coarse points
/// (consecutive fine points share base-triangle vertices, so most indices are a small rank):
/// per point the 3 ranks (0 = not in the list) and the 3 explicit indices where the rank is 0
/// (delta-coded against the previous explicit index, else 0). Then (beta1, beta2), delta, and
/// delta_tilde when asked (and stored). Indices are always exact.
std::string encode_details(const DetailLevel& details, const DetailEncoding& encoding = {});

/// Decodes detail tuples; every triangle index must be below `coarse_points` (the size of the
/// coarser level they reference).
DetailLevel decode_details(std::string_view bytes, std::size_t coarse_points);

/// Splits a payload into consecutive slices of at most `max_bytes` (at least one slice, possibly
/// empty).
/// Bits that quantize detail scalars to about the precision of positions quantized with
/// `position_bits` over a box of largest side `side`: a beta error moves r by beta_step times the
/// triangle's edge (the mean edge is used: the bound holds for the RMS), a delta error moves the
/// point by itself. `coarse` is the level the triangles
/// index.
DetailEncoding matched_detail_encoding(const DetailLevel& details, const PointSet& coarse,
                                       Scalar side, int position_bits);

std::vector<std::string_view> split_chunks(std::string_view payload, std::size_t max_bytes);

}  // namespace mps::wire
