#pragma once
// Draco encoding of what travels on the wire: point sets (a level's positions and normals, Draco
// point clouds) and detail levels (the tuples of Section 4.2, symbol streams entropy-coded with
// Draco's rANS coder). Sequential encoding only, so the i-th point stays the i-th point (details
// reference coarse-level indices), and nothing is ever deduplicated.
//
// Every decoder treats its input as hostile: a truncated or corrupted payload, a wrong attribute
// layout or an out-of-range index raises mps::InvalidInput with a message naming the problem.

#include <cstddef>
#include <string>
#include <string_view>
#include <vector>

#include "mps/details.h"
#include "mps/point_set.h"
#include "mps/wire/delta.h"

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
  /// Send the set's normals, when it has them.
  bool with_normals = true;
  /// The points may come back in another order (kQuantized only): Draco's kd-tree encoding,
  /// which codes positions as a spatial subdivision instead of one prediction per point, in
  /// about 60 % of the sequential bytes. Sequential otherwise, keeping the order indices need.
  bool any_order = false;
  /// Issue 26: the set's attribute channels to send, by name, in payload order after POSITION and
  /// NORMAL: colour as COLOR, every other channel as GENERIC, in its storage type (integers
  /// exact). Empty: none, the payloads of before byte for byte.
  std::vector<std::string> attributes = {};
  /// kQuantized: bits of Draco's quantization of float channels over their range (1..30; float64
  /// ones travel as float32); 0 sends them exact. With any_order, a set with an unquantized float
  /// channel keeps the sequential encoding (Draco's kd-tree takes integers or quantized values).
  int attribute_bits = 0;
};

/// A Draco point cloud with POSITION and, when present and asked for, NORMAL, in point order
/// (unless encoding.any_order).
/// Deterministic: the same points and encoding give the same bytes.
std::string encode_points(const PointSet& points, const PointEncoding& encoding = {});

/// Decodes a Draco point cloud or mesh (its vertices, in the decoded order). Normals are kept when
/// the payload has a 3-component NORMAL attribute. Does not check finiteness (callers that take
/// untrusted input run validate_point_set).
PointSet decode_points(std::string_view bytes);
/// Same, with the attribute channels `layout` lists (names, types, components; values ignored),
/// which the payload must carry in that order (encode_points with PointEncoding::attributes):
/// InvalidInput when its channels do not match.
PointSet decode_points(std::string_view bytes, const PointAttributes& layout);

/// A delta as a Draco point cloud: POSITION and NORMAL (when the delta has normals) as
/// encode_points writes them with `encoding`, plus a GENERIC attribute of one uint32 per point, its
/// index in the level (Draco's integer coding compresses the ascending indices). Exact only with
/// Precision::kFloat64 or kFloat32 (quantization would be over the delta's own box). An empty
/// delta is an empty payload. Issue 26: the channels `encoding.attributes` names follow the index,
/// from delta.points.attributes (float channels exact; a delta with none is the payload of
/// before, byte for byte).
std::string encode_delta(const PointDelta& delta, const PointEncoding& encoding);

/// The inverse (an empty payload is an empty delta); InvalidInput on a payload without the index
/// attribute or with `delta_points` other than its point count.
PointDelta decode_delta(std::string_view bytes, std::size_t delta_points);
/// Issue 26: a delta whose payload carries the channels `layout` lists (encode_delta with
/// PointEncoding::attributes naming them: after the index, as encode_points writes them), read
/// into delta.points.attributes as decode_points reads them. An empty layout is decode_delta.
PointDelta decode_delta(std::string_view bytes, std::size_t delta_points,
                        const PointAttributes& layout);

struct DetailEncoding {
  /// Float32 scalars stored as they are: decoding gives back the stored tuples bit for bit.
  bool lossless = false;
  /// Quantization steps of beta1 and beta2 (unitless), of delta (as stored: a length, or per
  /// DetailScaling a length per area or per length) and of delta_tilde, when not lossless. A
  /// value v travels as round(v / step) and decodes as that integer times the step: the error is
  /// within step / 2.
  Scalar beta_step = 1.0 / 4096;
  Scalar delta_step = 1e-4;
  Scalar tilde_step = 1e-4;
  /// Step of the corrections' components (units of the base triangle's mean edge); 0: beta_step.
  /// Written only in MPD3 payloads (grouped by t0); MPD2 always uses beta_step.
  Scalar correction_step = 0;
  /// MPD3 with the coarser level given: beta_step is a length, each point's beta step that
  /// divided by |p_t1 - p_t0| + |p_t2 - p_t0| (r within beta_step / 2 on any triangle).
  bool relative_beta = false;
  /// Send delta_tilde (the fast variant needs it; the exact one starts Eq. 15's intersection
  /// from it, so lossless streams send it whenever it is stored).
  bool with_delta_tilde = false;
};

/// Bytes of an encode_details payload per field (header: magic, flags, counts, steps and the
/// closing length; t0 includes MPD3's group counts; corrections: their indices and components).
struct DetailFieldBytes {
  std::size_t header = 0, t0 = 0, t1 = 0, t2 = 0, beta1 = 0, beta2 = 0, delta = 0, delta_tilde = 0,
              corrections = 0;
  std::size_t total() const {
    return header + t0 + t1 + t2 + beta1 + beta2 + delta + delta_tilde + corrections;
  }
};

/// The tuples of one level: a small header ("MPD2", flags, point count, steps) and symbol streams
/// entropy-coded by Draco's rANS symbol coder (draco::EncodeSymbols). Triangle indices go through
/// a context replayed by the decoder: every coarse point keeps a move-to-front list of the coarse
/// points it shared a base triangle with; t0 is coded as its rank among the previous triangle's
/// vertices and t0's neighbours, t1 and t2 as ranks among t0's neighbours, rank 0 escaping to an
/// explicit difference (t0 against the previous t0, t1 and t2 against t0). Indices are always
/// exact and point order is kept. Scalars are quantized with the encoding's steps, or stored as
/// their float32 bits when lossless.
///
/// Tuples whose t0 never decreases (grouped by t0, as group_by_t0 orders them) are written as
/// "MPD3": t0 then travels as the number of tuples of each coarse point (about 2 bits per coarse
/// point instead of about 11 per tuple in scan order); everything else is as in MPD2. Other
/// orders are written as MPD2, byte for byte as before. A delta_tilde of 0 starts Eq. 15 at r,
/// as if none were stored, and costs a fraction of a bit: a stream leaves out the ones it does
/// not need by zeroing them. `field_bytes`, when given, receives the payload's bytes per field.
std::string encode_details(const DetailLevel& details, const DetailEncoding& encoding = {},
                           DetailFieldBytes* field_bytes = nullptr,
                           const PointSet* coarse = nullptr);

/// Decodes detail tuples (MPD2 or MPD3); every triangle index must be below `coarse_points` (the
/// size of the coarser level they reference). `field_bytes`, when given, receives the payload's
/// bytes per field.
DetailLevel decode_details(std::string_view bytes, std::size_t coarse_points,
                           DetailFieldBytes* field_bytes = nullptr,
                           const PointSet* coarse = nullptr);

/// Steps of 2^bits - 1 levels over each scalar's range (beta1 and beta2 together), 1..30 bits.
DetailEncoding detail_encoding_for_bits(const DetailLevel& details, int bits);

/// delta_tilde's step relative to delta's in matched_detail_encoding.
inline constexpr Scalar kTildeStepFactor = 1;

/// Steps such that this level's quantization alone moves the synthesized points by `rms`
/// (absolute length, root mean square), shared equally between the three directions: a beta
/// error moves r by beta_step times the triangle's edges (their mean square over the level is
/// used), a delta error moves the point along the normal by itself (times delta's scale factor
/// of `scaling`). `coarse` is the level the triangles index. delta_tilde gets kTildeStepFactor
/// times delta's step: it only seeds the intersection.
DetailEncoding matched_detail_encoding(const DetailLevel& details, const PointSet& coarse,
                                       DetailScaling scaling, Scalar rms);

/// Splits a payload into consecutive slices of at most `max_bytes` (at least one slice, possibly
/// empty).
std::vector<std::string_view> split_chunks(std::string_view payload, std::size_t max_bytes);

}  // namespace mps::wire
