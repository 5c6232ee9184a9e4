#include "stream_plan.h"

#include <algorithm>
#include <string>
#include <utility>
#include <vector>

#include "logic.h"
#include "mps/error.h"
#include "mps/wire/convert.h"
#include "stream_attributes.h"

namespace mps::server {
namespace {

// Start and target level, the mode, and where the points end and the details begin. The checks
// run in this order in plan_stream: a request with several faults hears of the first.
void plan_levels(const Model& model, const v1::StreamLevelsRequest& request, StreamPlan& plan) {
  plan.start_level = checked_level(model, request.start_level(), "start level");
  plan.target_level = request.has_target_level()
                          ? checked_level(model, request.target_level(), "target level")
                          : model.level_count() - 1;
  if (plan.target_level < plan.start_level) {
    throw InvalidInput("target level " + std::to_string(plan.target_level) +
                       " is below the start level " + std::to_string(plan.start_level));
  }
  plan.mode =
      request.mode() == v1::TRANSFER_MODE_UNSPECIFIED ? v1::TRANSFER_MODE_POINTS : request.mode();
  if (plan.mode != v1::TRANSFER_MODE_POINTS && plan.mode != v1::TRANSFER_MODE_DETAILS) {
    throw InvalidInput("unknown transfer mode " + std::to_string(int(plan.mode)));
  }
  const int anchor = model.anchor_level();
  plan.last_points_level = plan.mode == v1::TRANSFER_MODE_POINTS
                               ? plan.target_level
                               : std::min(plan.target_level, std::max(plan.start_level, anchor));
}

// Effective band factors: committed times requested.
void plan_band_factors(const Model& model, const v1::StreamLevelsRequest& request,
                       StreamPlan& plan) {
  plan.synthesis = model.synthesis_options();
  const std::size_t bands = static_cast<std::size_t>(model.level_count() - 1);
  const std::vector<Scalar> requested = wire::band_factors(request.band_factors(), bands);
  plan.live = !requested.empty();
  if (!plan.live) return;
  std::vector<Scalar>& f = plan.synthesis.band_factors;
  f.resize(std::max(f.size(), requested.size()), Scalar(1));
  for (std::size_t i = 0; i < requested.size(); ++i) f[i] *= requested[i];
  check_band_reach(model, f, "the requested band factors");
}

// Lossless, or the bits of positions, normals and details with their defaults and limits.
void plan_quantization(const v1::Quantization& q, StreamPlan& plan) {
  plan.quantization.set_lossless(q.lossless());
  if (q.lossless()) {
    plan.points.precision = wire::Precision::kFloat64;
    plan.details.lossless = true;
    return;
  }
  plan.points.precision = wire::Precision::kQuantized;
  plan.points.position_bits = q.position_bits() != 0 ? int(q.position_bits()) : 14;
  plan.points.normal_bits = q.normal_bits() != 0 ? int(q.normal_bits()) : 10;
  plan.detail_bits = int(q.detail_bits());
  for (const auto& [bits, name] : {std::pair{plan.points.position_bits, "position_bits"},
                                   std::pair{plan.points.normal_bits, "normal_bits"}}) {
    if (bits < 1 || bits > kMaxQuantizationBits) {
      throw InvalidInput(std::string("quantization ") + name + " " + std::to_string(bits) +
                         " is out of range: the server's limit is 1.." +
                         std::to_string(kMaxQuantizationBits) +
                         " (0: the default; lossless for the stored values)");
    }
  }
  if (plan.detail_bits < 0 || plan.detail_bits > kMaxDetailBits) {
    throw InvalidInput("detail bits must be in 0.." + std::to_string(kMaxDetailBits) +
                       " (0: matched to the position bits)");
  }
  plan.quantization.set_position_bits(std::uint32_t(plan.points.position_bits));
  plan.quantization.set_normal_bits(std::uint32_t(plan.points.normal_bits));
  plan.quantization.set_detail_bits(std::uint32_t(plan.detail_bits));
}

// What the points carry (positions_only), and in which order (spacing_relative, any_order).
void plan_contents(const v1::StreamLevelsRequest& request, StreamPlan& plan) {
  const v1::Quantization& q = request.quantization();
  if (request.positions_only()) {
    if (plan.mode != v1::TRANSFER_MODE_POINTS) {
      throw InvalidInput("positions_only needs points mode: details mode synthesizes from normals");
    }
    plan.points.with_normals = false;
  }
  plan.spacing_relative =
      plan.mode == v1::TRANSFER_MODE_POINTS && !q.lossless() && q.spacing_relative();
  plan.quantization.set_spacing_relative(plan.spacing_relative);
  if (request.any_order()) {
    // Details mode: the levels sent as points keep their order (the details refer to it); the
    // detail levels come grouped by t0. Lossless levels keep their order in both modes.
    if (plan.mode == v1::TRANSFER_MODE_POINTS) {
      plan.points.any_order = true;
    } else {
      plan.grouped_details = !q.lossless();
    }
  }
}

// The encoding of the levels sent as points: the first accepted one that fits (see
// StreamLevelsRequest.accepted_encodings in mps.proto).
v1::LevelEncoding negotiate_points_encoding(const v1::StreamLevelsRequest& request,
                                            v1::TransferMode mode, bool lossless) {
  if (request.accepted_encodings().empty()) return v1::LEVEL_ENCODING_DRACO;
  v1::LevelEncoding chosen = v1::LEVEL_ENCODING_UNSPECIFIED;
  bool details = false;
  for (const int e : request.accepted_encodings()) {
    switch (e) {
      case v1::LEVEL_ENCODING_DRACO:
      case v1::LEVEL_ENCODING_RAW_FLOAT64:
        if (chosen == v1::LEVEL_ENCODING_UNSPECIFIED) chosen = v1::LevelEncoding(e);
        break;
      case v1::LEVEL_ENCODING_RAW_FLOAT32:
        // float32 would round the stored doubles: never for a lossless stream.
        if (chosen == v1::LEVEL_ENCODING_UNSPECIFIED && !lossless) chosen = v1::LevelEncoding(e);
        break;
      case v1::LEVEL_ENCODING_DETAILS:
        details = true;
        break;
      default:
        throw InvalidInput("unknown level encoding " + std::to_string(e));
    }
  }
  if (mode == v1::TRANSFER_MODE_DETAILS && !details) {
    throw InvalidInput("details mode needs LEVEL_ENCODING_DETAILS among the accepted encodings");
  }
  if (chosen == v1::LEVEL_ENCODING_UNSPECIFIED) {
    throw InvalidInput(lossless ? "a lossless stream needs LEVEL_ENCODING_DRACO or "
                                  "LEVEL_ENCODING_RAW_FLOAT64 among the accepted encodings"
                                : "no accepted encoding carries points: accept "
                                  "LEVEL_ENCODING_DRACO, RAW_FLOAT64 or RAW_FLOAT32");
  }
  return chosen;
}

// Details mode over a region sends the region's closure (see StreamRegion in mps.proto): what
// it does not cover yet is refused here.
void check_region_details(const StreamPlan& plan) {
  const auto refuse = [](const std::string& what) {
    throw InvalidInput("details mode over a region: " + what);
  };
  if (plan.detail) {
    refuse("a level of detail needs points mode (its details name base triangles of coarser "
           "points outside the levels it keeps)");
  }
  if (plan.grouped_details) {
    refuse("any_order (grouped details) is not supported over a region: ask without it");
  }
  if (plan.live) refuse("band_factors are not supported over a region (live synthesis)");
  if (!plan.points.attributes.empty()) refuse("attribute channels are not supported yet");
}

// The region and the level of detail (details mode: a region alone) (see StreamRegion and
// StreamLevelOfDetail in mps.proto).
void plan_region(const Model& model, const v1::StreamLevelsRequest& request, StreamPlan& plan) {
  plan.region = checked_region(request);
  plan.detail = checked_detail(model, request);
  if (!plan.region && !plan.detail) return;
  if (plan.mode != v1::TRANSFER_MODE_POINTS) check_region_details(plan);
  // A region follower in points mode takes deltas against the region's part of each level
  // (RegionPointsSource); a level of detail's budget and radii, and details mode, send whole.
  if (plan.detail) plan.deltas = false;
  if (plan.region) plan.region_margins = region_margins(model);
}

}  // namespace

std::size_t max_chunk_data(std::size_t max_message_bytes, std::size_t id_bytes) {
  constexpr std::size_t kMaxChunk = std::size_t(1) << 20;
  const std::size_t framing = kChunkFramingBytes + id_bytes;
  // Validated limits are at least 1 MiB, far above the framing; 1 KiB keeps a floor regardless.
  if (max_message_bytes <= framing + 1024) return 1024;
  return std::min(kMaxChunk, max_message_bytes - framing);
}

StreamPlan plan_stream(const Model& model, const v1::StreamLevelsRequest& request,
                       std::size_t max_message_bytes) {
  StreamPlan plan;
  plan_levels(model, request, plan);
  plan_band_factors(model, request, plan);
  const v1::Quantization& q = request.quantization();
  plan_quantization(q, plan);
  plan_contents(request, plan);
  plan.points_encoding = negotiate_points_encoding(request, plan.mode, q.lossless());
  plan_attributes(model, request, plan);
  plan.details.with_delta_tilde = plan.synthesis.variant == SynthesisVariant::kFast;
  // Deltas only where the client's values are a function of each point's own values (see
  // accept_deltas in mps.proto): quantized Draco quantizes over the level's box, which edits move.
  plan.deltas = request.accept_deltas() && request.follow() &&
                plan.mode == v1::TRANSFER_MODE_POINTS && !plan.live &&
                (plan.points_encoding != v1::LEVEL_ENCODING_DRACO || q.lossless()) &&
                // Deltas carry channels exact (issue 26); quantized float channels would be
                // quantized over the delta's own range.
                plan.points.attribute_bits == 0;
  plan_region(model, request, plan);
  // 1 MiB of data plus the message's other fields passed --max-message-mb 1 (1048614 bytes).
  const std::size_t max_chunk = max_chunk_data(max_message_bytes, request.id().size());
  plan.chunk_bytes = request.max_chunk_bytes() == 0
                         ? max_chunk
                         : std::clamp<std::size_t>(request.max_chunk_bytes(), 1024, max_chunk);
  return plan;
}

std::size_t stream_base_bytes(const StreamPlan& plan) {
  // A chunk in the message and its copy in gRPC's send buffer, and the header.
  return 2 * plan.chunk_bytes + (std::size_t(64) << 10);
}

std::size_t level_encoding_bytes(const StreamPlan& plan, std::size_t points, bool details) {
  // The encoder's copy of the level, its quantized values and residuals, its output: 160 bytes a
  // point at most (lossless).
  std::size_t bytes = points * 160;
  const bool quantized = !plan.quantization.lossless();
  if (!details && quantized && plan.points_encoding == v1::LEVEL_ENCODING_DRACO) {
    // Draco's rANS frequency tables (see kMaxQuantizationBits); details mode may raise its base
    // level's bits up to the cap.
    const int bits = plan.mode == v1::TRANSFER_MODE_DETAILS
                         ? kMaxQuantizationBits
                         : std::max(plan.points.position_bits, plan.points.normal_bits);
    bytes += std::size_t(8) << bits;
  }
  if (details && quantized) {
    // Symbols of up to 2^(bits + 1) after zigzag; matched steps stay near 16 bits.
    const int bits = plan.detail_bits != 0 ? plan.detail_bits : 16;
    bytes += std::size_t(16) << (bits + 1);
  }
  // Grouped details replay the client's synthesis of a level (its tuples, the level twice, the
  // kd-tree and MLS caches of its coarser level): about as much a point as an analysis.
  if (details && plan.grouped_details) bytes += points * 400;
  return bytes;
}

}  // namespace mps::server
