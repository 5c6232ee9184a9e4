#pragma once
// The plan of a stream: a StreamLevels request checked against one Model and resolved into what
// the stream sends (levels, mode, encodings, chunk size), and what a stream of that plan holds of
// the memory budget. The stream itself (stream.h) only carries the plan out.

#include <cstddef>
#include <cstdint>
#include <optional>
#include <vector>

#include "mps/editing.h"
#include "mps/v1/mps.pb.h"
#include "mps/wire/codec.h"
#include "stream_region.h"

namespace mps::server {

/// A validated StreamLevels request against one Model.
struct StreamPlan {
  int start_level = 0;
  int target_level = 0;
  v1::TransferMode mode = v1::TRANSFER_MODE_POINTS;
  /// Levels up to this one go as points; finer ones as details (details mode).
  int last_points_level = 0;
  /// The request's band factors make the levels above the anchor synthesized for this stream.
  bool live = false;
  SynthesisOptions synthesis;  ///< effective: committed factors times requested ones
  /// How the levels sent as points travel (DRACO, RAW_FLOAT64 or RAW_FLOAT32), negotiated from
  /// the request's accepted encodings.
  v1::LevelEncoding points_encoding = v1::LEVEL_ENCODING_DRACO;
  wire::PointEncoding points;  ///< Draco's settings, when points_encoding is DRACO
  /// Quantization.spacing_relative: coarser levels get fewer position bits (points mode).
  bool spacing_relative = false;
  wire::DetailEncoding details;
  /// Details mode, quantized, any_order: each detail level's tuples grouped by t0 (MPD3) and the
  /// client's levels in that order; delta_tilde only where Eq. 15 needs it.
  bool grouped_details = false;
  /// Bits of detail scalars over their range; 0 shares points mode's finest-level error over the
  /// levels (see DetailsBudget in stream_level_encoding.h).
  int detail_bits = 0;
  v1::Quantization quantization;  ///< defaults resolved
  std::size_t chunk_bytes = std::size_t(1) << 20;
  /// Later versions of this stream go as deltas against the version it sent last: the request
  /// follows and accepts them, points mode, no live band factors, and an encoding that maps each
  /// number on its own (lossless Draco, RAW_FLOAT64, RAW_FLOAT32; see accept_deltas in mps.proto).
  bool deltas = false;
  /// Only the points inside this region (StreamLevelsRequest.region), each level
  /// with its margin (region_margins, index = level); in points mode a follower's deltas are
  /// against the region's part of each level (RegionPointsSource). In details mode the levels
  /// are cut to the region's closure instead (stream_region_details.h).
  std::optional<StreamRegion> region;
  std::vector<Scalar> region_margins;
  /// Detail by need (StreamLevelsRequest.detail); points mode only, never deltas.
  std::optional<LevelOfDetail> detail;
};
/// `max_message_bytes` is the server's message limit (--max-message-mb): chunks are cut so that a
/// whole message, the chunk with its other fields, fits it.
StreamPlan plan_stream(const Model& model, const v1::StreamLevelsRequest& request,
                       std::size_t max_message_bytes = SIZE_MAX);

/// Room a streamed or exported message takes beside its chunk's data: the id, the version and
/// the chunk's other fields with their tags and lengths (under 200 bytes), rounded up.
inline constexpr std::size_t kChunkFramingBytes = 4096;

/// The most data a chunk of a message may carry: 1 MiB, or less where the message limit less
/// the framing (and the id the message repeats) is smaller.
std::size_t max_chunk_data(std::size_t max_message_bytes, std::size_t id_bytes);

/// What a stream holds beside its levels (for the memory budget): one chunk in its message and
/// one in gRPC's send buffer, and the header.
std::size_t stream_base_bytes(const StreamPlan& plan);

/// Working memory of encoding one level of `points` points for a stream (for the memory budget),
/// held only while the level is encoded: the encoder's copy of the level and its output, and the
/// entropy coder's symbol tables, which grow with 2^bits (points) or 2^detail_bits (details).
std::size_t level_encoding_bytes(const StreamPlan& plan, std::size_t points, bool details);

/// Most detail_bits a stream may ask for: the entropy coder's frequency table takes 16 bytes per
/// symbol of the range (detail_bits 30 cost 8 GiB for one stream).
inline constexpr int kMaxDetailBits = 20;

/// Most position_bits and normal_bits a stream may ask for, and the most the server gives a level
/// itself (details mode's base level). Draco's rANS coder holds a frequency table of every
/// prediction residual's value, about 4 bytes times 2^bits on a sparse level (bits 30 took
/// 4.26 GB for 537 points, measured; 24: 64 MiB, 20: 4 MiB). 20 bits are a millionth of the
/// level's box, finer than any scanner: lossless streams carry the stored doubles.
inline constexpr int kMaxQuantizationBits = 20;

}  // namespace mps::server
