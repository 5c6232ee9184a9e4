#pragma once
// The decoding stages of a detail payload (detail_codec.cpp), each checking its own bounds and
// throwing InvalidInput: decode_details runs them in order, and the stage fuzzer
// (fuzz/fuzz_detail_stages.cpp) calls each on its own, after a header. Internal to mps_wire.

#include <draco/core/decoder_buffer.h>

#include <array>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <string_view>
#include <vector>

#include "detail_format.h"
#include "mps/point_set.h"
#include "mps/synthesis.h"
#include "mps/wire/codec.h"

namespace mps::wire::detail_stages {

/// The header, as both sides know it once it is written or read.
struct DetailHeader {
  bool grouped = false;  ///< MPD3: t0 non-decreasing, travelling as counts per coarse point
  std::uint8_t flags = 0;
  std::uint64_t points = 0;
  Scalar beta_step = 0, delta_step = 0, tilde_step = 0;
  /// The corrections' step: their own (kFlagCorrectionStep) or beta_step.
  Scalar correction_step = 0;

  bool lossless() const { return (flags & detail_format::kFlagLossless) != 0; }
  bool tilde() const { return (flags & detail_format::kFlagTilde) != 0; }
  bool corrections() const { return (flags & detail_format::kFlagCorrections) != 0; }
  bool nearest() const { return (flags & detail_format::kFlagNearestRanks) != 0; }
  bool own_correction_step() const { return (flags & detail_format::kFlagCorrectionStep) != 0; }
  bool relative_beta() const { return (flags & detail_format::kFlagRelativeBeta) != 0; }
};

/// The triangle indices as symbols: per vertex k, its ranks (0: escape) and the explicit values
/// of the escapes. Grouped payloads have no t0 ranks: t0 travels as counts.
struct TriangleSymbols {
  std::array<std::vector<std::uint32_t>, 3> ranks, explicit_values;
};

/// Magic, flags, point count and steps; `in` starts at bytes[0]. Checks the flags against the
/// magic, the count against the payload's size and the steps (finite, positive).
DetailHeader read_header(std::string_view bytes, draco::DecoderBuffer& in,
                         std::size_t coarse_points, const PointSet* coarse);
/// MPD3's t0 of each point, from the counts per coarse point.
std::vector<Index> read_grouped_t0(draco::DecoderBuffer& in, const DetailHeader& h,
                                   std::size_t coarse_points);
/// The rank streams (and their escapes) of the vertices that travel as ranks; `measured(k)`
/// after vertex k's.
TriangleSymbols read_triangle_symbols(draco::DecoderBuffer& in, const DetailHeader& h,
                                      const std::function<void(int)>& measured);
/// The triangles, replaying the encoder's contexts; every index checked against the coarser
/// level. `grouped_t0`: read_grouped_t0's, for an MPD3 header (else empty).
std::vector<std::array<Index, 3>> decode_triangles(const TriangleSymbols& s,
                                                   const std::vector<Index>& grouped_t0,
                                                   const DetailHeader& h, std::size_t coarse_points,
                                                   const PointSet* coarse);
/// `count` scalars as write_scalars wrote them, each checked finite (divided by `scale`'s, when
/// given).
std::vector<DetailScalar> read_scalars(draco::DecoderBuffer& in, std::size_t count, bool lossless,
                                       Scalar step, const char* what,
                                       const std::vector<Scalar>* scale = nullptr);
/// beta1 and beta2 into `out` (relative to out.triangles' tangent grids under kFlagRelativeBeta);
/// `measured` after each.
void read_betas(draco::DecoderBuffer& in, const DetailHeader& h, const PointSet* coarse,
                DetailLevel& out, const std::function<void(std::size_t&)>& measured,
                DetailFieldBytes& sizes);
/// The corrected indices and corrections into `out` (none without kFlagCorrections); under
/// kFlagRelativeBeta scaled by out.triangles' frames.
void read_corrections(draco::DecoderBuffer& in, const DetailHeader& h, const PointSet* coarse,
                      DetailLevel& out);

}  // namespace mps::wire::detail_stages
