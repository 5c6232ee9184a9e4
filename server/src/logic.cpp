#include "logic.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <new>
#include <optional>
#include <string>
#include <utility>

#include "fault_points.h"
#include "mps/error.h"
#include "mps/io.h"
#include "mps/wire/convert.h"
#include "mps/wire/delta.h"
#include "mps/wire/detail_order.h"
#include "mps/wire/raw.h"

namespace mps::server {
namespace {

using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point start) {
  return std::chrono::duration<double, std::milli>(Clock::now() - start).count();
}

int checked_level(const Model& model, std::int64_t level, const char* what) {
  if (level < 0 || level >= model.level_count()) {
    throw InvalidInput(std::string(what) + " " + std::to_string(level) +
                       " is out of range: the hierarchy has levels 0.." +
                       std::to_string(model.level_count() - 1));
  }
  return static_cast<int>(level);
}

// The error budget of a quantized details-mode stream with detail_bits 0: the finest level
// should carry the error points mode has at position_bits, E = half a step of the finest level's
// box in RMS (3D). The errors of the levels add up (a coarse error rides along with the details,
// each level's quantization adds its own), so the variance E^2 is shared; the rate is smallest
// when each level's share is proportional to its point count. The points level the details start
// from gets the position bits that fit its share, the detail levels share what is left.
struct DetailsBudget {
  int base_bits = 0;              ///< bits of the last points level; 0 keeps position_bits
  int normal_bits = 0;            ///< at least these normal bits on that level
  std::vector<Scalar> level_rms;  ///< per level: the RMS its detail quantization may add
};

DetailsBudget details_budget(const Model& model, const StreamPlan& plan) {
  DetailsBudget out;
  out.level_rms.assign(std::size_t(model.level_count()), 0);
  if (plan.mode != v1::TRANSFER_MODE_DETAILS || plan.details.lossless || plan.detail_bits != 0 ||
      plan.target_level <= plan.last_points_level) {
    return out;
  }
  const auto half_step = [](Scalar side, int bits) {
    return 0.5 * side / Scalar((std::uint64_t(1) << bits) - 1);
  };
  const Scalar target = half_step(
      bounding_box(model.level(plan.target_level).positions).largest_side(),
      plan.points.position_bits);
  const Scalar variance = target * target;
  Scalar total = 0;
  for (int l = plan.last_points_level; l <= plan.target_level; ++l) {
    total += Scalar(model.level(l).size());
  }
  const PointSet& base = model.level(plan.last_points_level);
  const Scalar base_side = bounding_box(base.positions).largest_side();
  const Scalar base_rms = std::sqrt(variance * Scalar(base.size()) / total);
  int bits = plan.points.position_bits;
  while (bits < kMaxQuantizationBits && half_step(base_side, bits) > base_rms) ++bits;
  out.base_bits = bits;
  // The MLS surfaces of synthesis weigh the base's normals: an angular error theta moves the
  // surface by about theta times the neighbourhood's size, so normals get about the position
  // precision too (measured: 10-bit normals tripled the error of the first detail level).
  out.normal_bits = std::min(bits - 2, kMaxQuantizationBits);
  const Scalar base_error = half_step(base_side, bits);
  const Scalar left = std::max(variance - base_error * base_error, 0.01 * variance);
  const Scalar detail_points = total - Scalar(base.size());
  for (int l = plan.last_points_level + 1; l <= plan.target_level; ++l) {
    out.level_rms[std::size_t(l)] = std::sqrt(left * Scalar(model.level(l).size()) / detail_points);
  }
  return out;
}

// Grouped details (details mode with any_order) are encoded in closed loop against the levels as
// the client holds them (wire::encode_bounded_details), so a level's error does not ride on into
// the next: each level gets a bound of its own. The target level's is what one Draco download at
// position_bits has (half a quantization step of its box, per coordinate); a coarser level gets
// the bits of points mode's spacing_relative (the same error relative to its point spacing).
// Position bits of the base level beyond its spacing bits.
constexpr int kGroupedBaseExtraBits = 1;

int spacing_bits(const Model& model, const StreamPlan& plan, int level) {
  const double ratio =
      double(model.level(plan.target_level).size()) / double(model.level(level).size());
  return std::max(
      1, plan.points.position_bits - int(std::lround(0.5 * std::log2(std::max(ratio, 1.0)))));
}

Scalar grouped_bound(const Model& model, const StreamPlan& plan, int level) {
  const int bits = spacing_bits(model, plan, level);
  return 0.5 * bounding_box(model.level(level).positions).largest_side() /
         Scalar((std::uint64_t(1) << bits) - 1);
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
      case v1::LEVEL_ENCODING_DETAILS: details = true; break;
      default: throw InvalidInput("unknown level encoding " + std::to_string(e));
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

// Points whose position an edit changed (bit for bit: an identity moves none).
std::size_t moved_points(const PointSet& before, const PointSet& after) {
  std::size_t moved = 0;
  for (std::size_t i = 0; i < before.size(); ++i) {
    if (before.positions[i] != after.positions[i]) ++moved;
  }
  return moved;
}

// Every parameter of an encoding, spelled out (doubles in hex: exact), as a cache key.
std::string points_key(const wire::PointEncoding& e) {
  char buf[96];
  std::snprintf(buf, sizeof buf, "points p%d b%d n%d s%d %s %s", int(e.precision),
                e.position_bits, e.normal_bits, e.speed, e.with_normals ? "+normals" : "-normals",
                e.any_order ? "any-order" : "ordered");
  return buf;
}

std::string details_key(const wire::DetailEncoding& e) {
  char buf[160];
  std::snprintf(buf, sizeof buf, "details %s b%a d%a t%a %s", e.lossless ? "lossless" : "quantized",
                e.beta_step, e.delta_step, e.tilde_step, e.with_delta_tilde ? "+tilde" : "-tilde");
  return buf;
}

// A delta's payload as the payload cache holds it: a tag byte (0: a delta, 1: the level goes
// whole, most of it changed), the count of points it carries (8 bytes, little endian), then the
// payload proper.
class DeltaPayload {
 public:
  explicit DeltaPayload(PayloadCache::Payload framed) : framed_(std::move(framed)) {}
  static std::string whole() { return std::string(1, '\1'); }
  static std::string of(std::size_t points, const std::string& payload) {
    std::string out(9, '\0');
    for (int b = 0; b < 8; ++b) out[std::size_t(1 + b)] = char((points >> (8 * b)) & 0xFF);
    return out + payload;
  }
  bool is_whole() const { return framed_->empty() || (*framed_)[0] != '\0'; }
  std::size_t points() const {
    std::size_t n = 0;
    for (int b = 0; b < 8; ++b) {
      n |= std::size_t(static_cast<unsigned char>((*framed_)[std::size_t(1 + b)])) << (8 * b);
    }
    return n;
  }
  std::string_view payload() const { return std::string_view(*framed_).substr(9); }

 private:
  PayloadCache::Payload framed_;
};

// Band factors equal as committed: missing entries are 1.
bool same_factors(const std::vector<Scalar>& a, const std::vector<Scalar>& b) {
  for (std::size_t i = 0; i < std::max(a.size(), b.size()); ++i) {
    if ((i < a.size() ? a[i] : 1) != (i < b.size() ? b[i] : 1)) return false;
  }
  return true;
}

}  // namespace

grpc::Status error_status(grpc::StatusCode code, const std::string& message,
                          v1::ErrorInfo info) {
  if (info.reason() == v1::ErrorInfo::REASON_UNSPECIFIED) {
    using Info = v1::ErrorInfo;
    switch (code) {
      case grpc::StatusCode::INVALID_ARGUMENT: info.set_reason(Info::INVALID_REQUEST); break;
      case grpc::StatusCode::NOT_FOUND: info.set_reason(Info::HIERARCHY_NOT_FOUND); break;
      case grpc::StatusCode::ABORTED: info.set_reason(Info::CONCURRENT_CHANGE); break;
      case grpc::StatusCode::RESOURCE_EXHAUSTED: info.set_reason(Info::LIMIT_EXCEEDED); break;
      case grpc::StatusCode::CANCELLED:
      case grpc::StatusCode::DEADLINE_EXCEEDED: info.set_reason(Info::CALL_CANCELLED); break;
      case grpc::StatusCode::UNAUTHENTICATED: info.set_reason(Info::AUTHENTICATION_REQUIRED); break;
      case grpc::StatusCode::PERMISSION_DENIED: info.set_reason(Info::ROLE_NOT_PERMITTED); break;
      default: info.set_reason(Info::SERVER_ERROR); break;
    }
  }
  // A safety net under the messages that echo an input short (echoed): whatever a message
  // quotes, the trailers stay far below the client's metadata limit.
  constexpr std::size_t kMaxMessageBytes = 1024;
  const std::string text = echoed(message, kMaxMessageBytes);
  info.set_id(echoed(info.id()));
  v1::RpcStatus status;
  status.set_code(static_cast<int>(code));
  status.set_message(text);
  status.add_details()->PackFrom(info);
  return {code, text, status.SerializeAsString()};
}

namespace {
// 1e+300 rather than std::to_string's 301 digits.
std::string short_number(double v) {
  char text[32];
  std::snprintf(text, sizeof text, "%.6g", v);
  return text;
}
}  // namespace

void check_edit_extent(const PointSet& points, const BoundingBox& reference, int level,
                       const char* what) {
  const Vec3 center = reference.center();
  // A flat or single-point reference still gets a reach of kEditReachDiagonals length units.
  const Scalar diagonal = std::max(reference.extent().norm(), Scalar(1));
  const Scalar reach = kEditReachDiagonals * diagonal;
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Vec3& p = points.positions[i];
    // Written so that NaN fails it too.
    if (!(p.allFinite() && (p - center).lpNorm<Eigen::Infinity>() <= reach)) {
      throw InvalidInput(std::string(what) + " would put point " + std::to_string(i) +
                         " of level " + std::to_string(level) + " at (" + short_number(p.x()) +
                         ", " + short_number(p.y()) + ", " + short_number(p.z()) +
                         "), farther than " +
                         std::to_string(int(kEditReachDiagonals)) +
                         " bounding-box diagonals from the model's centre; the hierarchy is "
                         "unchanged");
    }
    if (points.has_normals() && !points.normals[i].allFinite()) {
      throw InvalidInput(std::string(what) + " leaves point " + std::to_string(i) +
                         " of level " + std::to_string(level) +
                         " without a finite normal; the hierarchy is unchanged");
    }
  }
}

namespace {

// The box every edit's result is checked against: level 0 as analysed, which no edit changes
// (the Model's levels carry the edits; the hierarchy it shares does not), so a series of edits
// cannot walk the model away step by step.
BoundingBox edit_reference(const Model& model) {
  return bounding_box(model.hierarchy().base.positions);
}

// Every level of an edit's result passes check_edit_extent: a synthesized finer level can leave
// the reach even when the edited level stays inside it (band factor 1e100).
std::shared_ptr<const Model> checked_model(Model model, const BoundingBox& reference,
                                           const char* what) {
  for (int l = 0; l < model.level_count(); ++l) {
    check_edit_extent(model.level(l), reference, l, what);
  }
  return std::make_shared<const Model>(std::move(model));
}

}  // namespace

grpc::Status to_status(std::exception_ptr error) {
  try {
    std::rethrow_exception(std::move(error));
  } catch (const ServiceError& e) {
    return error_status(e.code(), e.what(), e.info());
  } catch (const Cancelled&) {
    return error_status(grpc::StatusCode::CANCELLED, "cancelled");
  } catch (const InvalidInput& e) {
    return error_status(grpc::StatusCode::INVALID_ARGUMENT, e.what());
  } catch (const std::bad_alloc&) {
    return error_status(grpc::StatusCode::RESOURCE_EXHAUSTED, "the server ran out of memory");
  } catch (const StoreCorrupt& e) {
    // A damaged database: no retry helps; the message names the file and what to do.
    return error_status(grpc::StatusCode::DATA_LOSS, e.what(),
                        error_info(v1::ErrorInfo::SERVER_ERROR));
  } catch (const StoreUnavailable& e) {
    // A lost store connection is transient: the change did not happen, and a retry may succeed.
    return error_status(grpc::StatusCode::UNAVAILABLE, e.what(),
                        error_info(v1::ErrorInfo::SERVER_ERROR));
  } catch (const std::exception& e) {
    return error_status(grpc::StatusCode::INTERNAL, std::string("internal error: ") + e.what());
  } catch (...) {
    return error_status(grpc::StatusCode::INTERNAL, "internal error");
  }
}

PointSet decode_upload(std::string_view bytes, v1::PayloadFormat format, const Limits& limits) {
  if (bytes.empty()) throw InvalidInput("the upload is empty");
  PointSet points;
  switch (format) {
    case v1::PAYLOAD_FORMAT_UNSPECIFIED:
    case v1::PAYLOAD_FORMAT_DRACO: points = wire::decode_points(bytes); break;
    case v1::PAYLOAD_FORMAT_PLY: points = read_point_set(bytes, FileFormat::kPly); break;
    default: throw InvalidInput("unknown payload format " + std::to_string(int(format)));
  }
  if (points.size() > limits.max_upload_points) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the upload has " + std::to_string(points.size()) +
                           " points; the server's limit is " +
                           std::to_string(limits.max_upload_points),
                       limit_info("max-upload-points", limits.max_upload_points));
  }
  validate_point_set(points, 16, "uploaded point set");
  return points;
}

std::size_t estimated_model_bytes(const PointSet& input) {
  // Levels shrink by about 3 each: sum ~1.5 N points of positions + normals (48 bytes), plus the
  // structure (~28 bytes per point) and the kd-trees and dependency radii that make edits
  // incremental (~47 bytes a level point, 64 per input point measured on a bumpy sphere).
  return input.size() * (3 * sizeof(Vec3) / 2 * 2 + 28 + 64);
}

std::size_t estimated_analysis_bytes(const PointSet& input) {
  // Per point, and per analysis for the threads it runs on (its own and its OpenMP team) and
  // what the call costs beside (measured with mps-load, 32 clients of ~3,000-point models at a
  // 48 MiB budget: 1 MiB let the peak RSS reach 50.3 MiB, 2 MiB kept it at 46.4 MiB).
  return input.size() * 400 + (std::size_t(2) << 20);
}

AnalysisOutcome run_analysis(const PointSet& input, const v1::AnalysisOptions& options,
                             const ProgressCallback& progress) {
  const AnalysisOptions core_options = wire::analysis_options(options);
  SynthesisOptions synthesis;
  synthesis.variant = wire::synthesis_variant(options.variant());
  const auto start = Clock::now();
  AnalysisResult result = analyze(input, core_options, progress);
  auto hierarchy = std::make_shared<const Hierarchy>(std::move(result.hierarchy));
  const auto build = Clock::now();
  auto model = std::make_shared<const Model>(hierarchy, synthesis);
  AnalysisOutcome out;
  out.model = std::move(model);
  out.stats = std::move(result.stats);
  out.stats.stages.push_back({"build version", ms_since(build) / 1000});
  out.stats.total_seconds = ms_since(start) / 1000;
  return out;
}

void check_band_reach(const Model& model, const std::vector<Scalar>& factors, const char* what) {
  const BoundingBox reference = edit_reference(model);
  const Scalar reach =
      kEditReachDiagonals * std::max(reference.extent().norm(), Scalar(1));
  const Hierarchy& hierarchy = model.hierarchy();
  for (std::size_t band = 0; band < factors.size(); ++band) {
    const int level = int(band) + 1;
    if (level >= model.level_count()) break;
    const Scalar f = std::abs(factors[band]);
    if (!std::isfinite(f)) {
      throw InvalidInput(std::string(what) + ": the factor of band " + std::to_string(band) +
                         " is not finite; the hierarchy is unchanged");
    }
    if (f <= 1) continue;  // no farther than the details as analysed
    // The band's largest detail, scaled as synthesis scales it on the coarser level as it is.
    const DetailLevel& details = hierarchy.details[std::size_t(level)];
    const PointSet& coarse = model.level(level - 1);
    Scalar largest = 0;
    for (std::size_t i = 0; i < details.size(); ++i) {
      const auto& t = details.triangles[i];
      if (t[0] >= coarse.size() || t[1] >= coarse.size() || t[2] >= coarse.size()) continue;
      const Scalar d = std::abs(Scalar(details.delta[i]) *
                                detail_scale(coarse.positions[t[0]], coarse.positions[t[1]],
                                             coarse.positions[t[2]], hierarchy.scaling));
      if (std::isfinite(d)) largest = std::max(largest, d);
    }
    if (largest > 0 && f * largest > 4 * reach) {
      throw InvalidInput(std::string(what) + ": factor " + short_number(factors[band]) +
                         " of band " + std::to_string(band) + " would move points of level " +
                         std::to_string(level) + " " + short_number(f * largest) +
                         " from the coarser surface, farther than " +
                         std::to_string(int(kEditReachDiagonals)) +
                         " bounding-box diagonals from the model's centre (this band's factors "
                         "must stay within +-" +
                         short_number(4 * reach / largest) + "); the hierarchy is unchanged");
    }
  }
}

EditOutcome apply_edit(const Model& model, const v1::EditRequest& request,
                       const EditControl& control) {
  EditOutcome out;
  const BoundingBox reference = edit_reference(model);
  // The edited level is checked before the finer levels are synthesized from it (no synthesis
  // on absurd coordinates), the result's every level after.
  const auto deform = [&](int level, PointSet points, const char* what) {
    check_edit_extent(points, reference, level, what);
    if (request.wait_for_levels()) {
      return checked_model(model.deformed(level, std::move(points)), reference, what);
    }
    // The finer levels are checked as they are made; the version is already committed then, so
    // the refusal names what a reader can do about it.
    out.deferred = true;
    return std::make_shared<const Model>(model.deformed_deferred(
        level, std::move(points), [reference, what](int l, const PointSet& made) {
          try {
            check_edit_extent(made, reference, l, what);
          } catch (const InvalidInput& e) {
            std::string message = e.what();
            const std::string unchanged = "; the hierarchy is unchanged";
            if (const auto at = message.rfind(unchanged); at != std::string::npos) {
              message.erase(at);
            }
            throw InvalidInput(message +
                               "; this version was made before its finer levels were checked "
                               "(revert it, or edit with wait_for_levels)");
          }
        }));
  };
  switch (request.operation_case()) {
    case v1::EditRequest::kAffine: {
      const int level = checked_level(model, request.affine().level(), "level");
      PointSet points = model.level(level);
      transform_points(points, wire::affine(request.affine().transform()));
      out.points_moved = moved_points(model.level(level), points);
      if (out.points_moved > 0) out.model = deform(level, std::move(points), "the transform");
      break;
    }
    case v1::EditRequest::kRegion: {
      const v1::RegionEdit& edit = request.region();
      const int level = checked_level(model, edit.level(), "level");
      if (!(edit.radius() > 0) || !std::isfinite(edit.radius())) {
        throw InvalidInput("region radius must be a positive number");
      }
      PointSet points = model.level(level);
      transform_region(points, wire::affine(edit.transform()),
                       wire::vec3(edit.center(), edit.has_center(), "center"), edit.radius(),
                       model.hierarchy().normal_k);
      out.points_moved = moved_points(model.level(level), points);
      if (out.points_moved > 0) {
        out.model = deform(level, std::move(points), "the region transform");
      }
      break;
    }
    case v1::EditRequest::kPositions: {
      const v1::PositionsEdit& edit = request.positions();
      const int level = checked_level(model, edit.level(), "level");
      if (edit.positions_size() != 3 * edit.indices_size()) {
        throw InvalidInput("positions needs 3 numbers per index");
      }
      std::vector<Index> indices(edit.indices().begin(), edit.indices().end());
      std::vector<Vec3> positions(indices.size());
      for (std::size_t i = 0; i < indices.size(); ++i) {
        positions[i] = Vec3(edit.positions(int(3 * i)), edit.positions(int(3 * i + 1)),
                            edit.positions(int(3 * i + 2)));
      }
      PointSet points = model.level(level);
      set_positions(points, indices, positions, model.hierarchy().normal_k);
      out.points_moved = moved_points(model.level(level), points);
      if (out.points_moved > 0) out.model = deform(level, std::move(points), "the new positions");
      break;
    }
    case v1::EditRequest::kBandScaling: {
      std::vector<Scalar> factors = wire::band_factors(
          request.band_scaling().factors(), static_cast<std::size_t>(model.level_count() - 1));
      if (!same_factors(factors, model.synthesis_options().band_factors)) {
        check_band_reach(model, factors, "the band factors");
        // Each level is checked as it is made, and the caller's presence between levels: a
        // refused or abandoned scale stops there (and its caller releases the writer lock).
        const auto check = [&](int level, const PointSet& made) {
          check_edit_extent(made, reference, level, "the band factors");
          if (control.level_made) control.level_made(level);
          if (control.cancelled && control.cancelled()) throw Cancelled();
        };
        out.model =
            std::make_shared<const Model>(model.with_band_factors(std::move(factors), check));
      }
      break;
    }
    case v1::EditRequest::OPERATION_NOT_SET:
      throw InvalidInput("the edit names no operation");
  }
  return out;
}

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
  plan.start_level = checked_level(model, request.start_level(), "start level");
  plan.target_level = request.has_target_level()
                          ? checked_level(model, request.target_level(), "target level")
                          : model.level_count() - 1;
  if (plan.target_level < plan.start_level) {
    throw InvalidInput("target level " + std::to_string(plan.target_level) +
                       " is below the start level " + std::to_string(plan.start_level));
  }
  plan.mode = request.mode() == v1::TRANSFER_MODE_UNSPECIFIED ? v1::TRANSFER_MODE_POINTS
                                                              : request.mode();
  if (plan.mode != v1::TRANSFER_MODE_POINTS && plan.mode != v1::TRANSFER_MODE_DETAILS) {
    throw InvalidInput("unknown transfer mode " + std::to_string(int(plan.mode)));
  }
  const int anchor = model.anchor_level();
  plan.last_points_level = plan.mode == v1::TRANSFER_MODE_POINTS
                               ? plan.target_level
                               : std::min(plan.target_level, std::max(plan.start_level, anchor));

  // Effective band factors: committed times requested.
  plan.synthesis = model.synthesis_options();
  const std::size_t bands = static_cast<std::size_t>(model.level_count() - 1);
  const std::vector<Scalar> requested = wire::band_factors(request.band_factors(), bands);
  plan.live = !requested.empty();
  if (plan.live) {
    std::vector<Scalar>& f = plan.synthesis.band_factors;
    f.resize(std::max(f.size(), requested.size()), Scalar(1));
    for (std::size_t i = 0; i < requested.size(); ++i) f[i] *= requested[i];
    check_band_reach(model, f, "the requested band factors");
  }

  const v1::Quantization& q = request.quantization();
  plan.quantization.set_lossless(q.lossless());
  if (q.lossless()) {
    plan.points.precision = wire::Precision::kFloat64;
    plan.details.lossless = true;
  } else {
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
  if (request.positions_only()) {
    if (plan.mode != v1::TRANSFER_MODE_POINTS) {
      throw InvalidInput("positions_only needs points mode: details mode synthesizes from normals");
    }
    plan.points.with_normals = false;
  }
  plan.spacing_relative = plan.mode == v1::TRANSFER_MODE_POINTS && !q.lossless() &&
                          q.spacing_relative();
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
  plan.points_encoding = negotiate_points_encoding(request, plan.mode, q.lossless());
  plan.details.with_delta_tilde = plan.synthesis.variant == SynthesisVariant::kFast;
  // Deltas only where the client's values are a function of each point's own values (see
  // accept_deltas in mps.proto): quantized Draco quantizes over the level's box, which edits move.
  plan.deltas = request.accept_deltas() && request.follow() &&
                plan.mode == v1::TRANSFER_MODE_POINTS && !plan.live &&
                (plan.points_encoding != v1::LEVEL_ENCODING_DRACO || q.lossless());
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

bool stream_version(const std::string& id, const Snapshot& snapshot, const StreamPlan& plan,
                    const Emit& emit, const std::function<bool()>& cancelled,
                    PayloadCache* cache, const Snapshot* base,
                    MemoryBudget::Reservation* reservation) {
  const Model& model = *snapshot.model;
  const Hierarchy& hierarchy = model.hierarchy();
  const auto start = Clock::now();
  const int anchor = model.anchor_level();

  v1::StreamLevelsResponse message;
  message.set_id(id);
  message.set_version(snapshot.version);
  v1::StreamHeader* header = message.mutable_header();
  header->set_level_count(std::uint32_t(model.level_count()));
  header->set_start_level(std::uint32_t(plan.start_level));
  header->set_target_level(std::uint32_t(plan.target_level));
  header->set_mode(plan.mode);
  for (int l = 0; l < model.level_count(); ++l) header->add_level_points(model.point_count(l));
  header->set_anchor_level(std::uint32_t(anchor));
  header->set_last_points_level(std::uint32_t(plan.last_points_level));
  wire::to_proto(hierarchy, plan.synthesis, header->mutable_synthesis());
  *header->mutable_quantization() = plan.quantization;
  header->set_points_encoding(plan.points_encoding);
  header->set_deltas(plan.deltas);
  if (!emit(message)) return false;
  // Deltas need the levels the client holds: base's, of the same hierarchy (an analysis makes
  // another one, with other levels).
  const Model* before = plan.deltas && base != nullptr && base->model &&
                                base->model->hierarchy_ptr() == model.hierarchy_ptr()
                            ? base->model.get()
                            : nullptr;

  struct DeltaInfo {
    std::uint64_t base_version = 0;
    std::size_t points = 0;
  };
  const auto send = [&](int level, v1::LevelEncoding encoding, std::size_t points,
                        bool has_normals, std::string_view payload, double ready_ms,
                        double synthesis_ms, DeltaInfo delta = {}) {
    const auto chunks = wire::split_chunks(payload, plan.chunk_bytes);
    v1::StreamLevelsResponse out;
    out.set_id(id);
    out.set_version(snapshot.version);
    v1::LevelChunk* chunk = out.mutable_chunk();
    chunk->set_level(std::uint32_t(level));
    chunk->set_encoding(encoding);
    chunk->set_point_count(points);
    chunk->set_chunk_count(std::uint32_t(chunks.size()));
    chunk->set_payload_bytes(payload.size());
    chunk->set_has_normals(has_normals);
    chunk->set_delta_base_version(delta.base_version);
    chunk->set_delta_points(delta.points);
    wire::to_proto(ready_ms / 1000, chunk->mutable_ready_after());
    wire::to_proto(synthesis_ms / 1000, chunk->mutable_synthesis_duration());
    for (std::size_t i = 0; i < chunks.size(); ++i) {
      chunk->set_chunk_index(std::uint32_t(i));
      chunk->set_data(chunks[i].data(), chunks[i].size());
      if (!emit(out)) return false;
    }
    if (fault::any_armed()) fault::hit("stream.sent-level-" + std::to_string(level), cancelled);
    return true;
  };

  // Quantized details mode aims at the finest level's error of points mode (see DetailsBudget).
  const DetailsBudget budget = details_budget(model, plan);

  // Payloads of the snapshot's own levels are the same bytes for every stream that asks for the
  // same encoding: encoded once, shared through the cache (encoding is deterministic).
  //
  // The stream's hold on the memory budget follows what it holds (a reservation of 160 bytes a
  // point of the largest level made every happy-1m stream hold 168 MiB for 5 MB payloads): its
  // message buffers always; a level's encoding work while it encodes (a cache miss, or a level
  // made for this stream alone); then the payload it sends, shared with the cache or its own;
  // and across levels what the next one is made from (`kept`: a live level, the client's level
  // of grouped details).
  std::size_t kept = 0;
  const auto hold = [&](std::size_t bytes) {
    if (reservation == nullptr) return;
    const std::size_t want = stream_base_bytes(plan) + kept + bytes;
    if (want > reservation->bytes()) {
      reservation->grow(want - reservation->bytes(), "a stream of '" + id + "'");
    } else {
      reservation->resize(want);
    }
  };
  const auto own = [&](std::size_t work, const std::function<std::string()>& encode) {
    hold(work);
    auto payload = std::make_shared<const std::string>(encode());
    hold(payload->size());
    return PayloadCache::Payload(std::move(payload));
  };
  const auto cached = [&](int level, std::string key, std::size_t work,
                          const std::function<std::string()>& encode) -> PayloadCache::Payload {
    if (cache == nullptr) return own(work, encode);
    PayloadCache::Payload payload =
        cache->get({id, snapshot.version, level, std::move(key)}, [&] {
          hold(work);
          return encode();
        });
    hold(payload->size());
    return payload;
  };

  // Live synthesis starts from the anchor (the last level the snapshot holds as such).
  const int first = plan.live ? std::min(plan.start_level, std::max(anchor, 0)) : plan.start_level;
  std::shared_ptr<const PointSet> previous;
  // Grouped details: where each point of the last detail level sent went in the client's order,
  // and that level as the client holds it; the synthesis parameters as the client reads them.
  std::vector<Index> coarse_new_index;
  std::optional<PointSet> client_coarse;
  Hierarchy client_synthesis;
  SynthesisOptions client_options;
  if (plan.grouped_details) {
    wire::from_proto(header->synthesis(), &client_synthesis, &client_options);
  }
  for (int level = first; level <= plan.target_level; ++level) {
    if (cancelled()) return false;
    if (level > plan.last_points_level) {
      std::optional<wire::GroupedDetails> grouped;
      if (plan.grouped_details) {
        grouped = wire::group_by_t0(hierarchy.details[std::size_t(level)], coarse_new_index);
      }
      const DetailLevel& details =
          grouped ? grouped->details : hierarchy.details[std::size_t(level)];
      wire::DetailEncoding encoding = plan.details;
      if (!encoding.lossless && !grouped) {  // grouped: steps from the level's bound
        const wire::DetailEncoding steps =
            plan.detail_bits != 0
                ? wire::detail_encoding_for_bits(details, plan.detail_bits)
                : wire::matched_detail_encoding(details, model.level(level - 1),
                                                hierarchy.scaling, budget.level_rms[level]);
        encoding.beta_step = steps.beta_step;
        encoding.delta_step = steps.delta_step;
        encoding.tilde_step = steps.tilde_step;
      }
      // The exact variant starts Eq. 15 from delta_tilde when it is stored: send it too, or the
      // client's intersection starts elsewhere (and may end on another sheet).
      encoding.with_delta_tilde = plan.details.with_delta_tilde || details.has_delta_tilde();
      if (!grouped) {
        const auto encode = [&] { return wire::encode_details(details, encoding); };
        const auto payload = cached(level, details_key(encoding),
                                    level_encoding_bytes(plan, details.size(), true), encode);
        if (!send(level, v1::LEVEL_ENCODING_DETAILS, details.size(), false, *payload,
                  ms_since(start), 0)) {
          return false;
        }
        continue;
      }
      // Closed loop: the payload is made against the coarser level as the client holds it, and
      // that client's level is kept (cached as raw float64) for the next level's payload.
      const Scalar bound = grouped_bound(model, plan, level);
      char key[96];
      std::snprintf(key, sizeof key, "details grouped bound %a %s", bound,
                    encoding.with_delta_tilde ? "+tilde" : "-tilde");
      std::optional<wire::BoundedDetails> made;
      const auto make = [&]() -> const wire::BoundedDetails& {
        if (!made) {
          if (!client_coarse) throw InvalidInput("stream: no coarser level for grouped details");
          made = wire::encode_bounded_details(
              details, *client_coarse,
              wire::reordered(model.level(level), grouped->new_index).positions, client_synthesis,
              client_options, level, encoding, bound);
        }
        return *made;
      };
      const auto payload = cached(level, key, level_encoding_bytes(plan, details.size(), true),
                                  [&] { return make().payload; });
      if (!send(level, v1::LEVEL_ENCODING_DETAILS, details.size(), false, *payload,
                ms_since(start), 0)) {
        return false;
      }
      if (level < plan.target_level) {
        const auto client_level = cached(
            level, std::string(key) + " client level",
            level_encoding_bytes(plan, details.size(), true), [&] {
              return wire::encode_raw_points(make().client_level, wire::RawPrecision::kFloat64);
            });
        client_coarse = wire::decode_raw_points(*client_level, details.size(), true,
                                                wire::RawPrecision::kFloat64);
        kept = details.size() * 2 * sizeof(Vec3);
      }
      coarse_new_index = std::move(grouped->new_index);
      continue;
    }
    std::shared_ptr<const PointSet> points;
    double synthesis_ms = 0;
    if (!plan.live || level <= anchor) {
      points = model.level_ptr(level);
    } else {
      const auto t = Clock::now();
      // The synthesis's working memory: the level, its kd-tree and the coarser one's MLS.
      hold(model.point_count(level) * 160);
      std::vector<PointSet> next =
          synthesize_levels(hierarchy, level - 1, *previous, plan.synthesis, level);
      points = std::make_shared<const PointSet>(std::move(next.back()));
      synthesis_ms = ms_since(t);
      // The request's band factors are an edit that is not stored: the same reach holds.
      check_edit_extent(*points, edit_reference(model), level, "the requested band factors");
    }
    previous = points;
    if (plan.live && level > anchor) kept = points->size() * 2 * sizeof(Vec3);
    if (level < plan.start_level) continue;
    const double ready_ms = ms_since(start);
    wire::PointEncoding encoding = plan.points;
    if (plan.spacing_relative && level < plan.target_level) {
      // Spacing grows as 1/sqrt(points) on a surface: half a bit less per doubling of it.
      const double ratio = double(model.level(plan.target_level).size()) / double(points->size());
      const int fewer = int(std::lround(0.5 * std::log2(std::max(ratio, 1.0))));
      encoding.position_bits = std::max(1, encoding.position_bits - fewer);
    }
    if (level == plan.last_points_level && budget.base_bits > 0 && !plan.grouped_details) {
      encoding.position_bits = budget.base_bits;
      encoding.normal_bits = std::max(encoding.normal_bits, budget.normal_bits);
    }
    if (level == plan.last_points_level && plan.grouped_details &&
        plan.target_level > plan.last_points_level) {
      // The closed loop corrects what the base's error does to the next level, but a finer base
      // leaves fewer points to correct; its normals weigh in every MLS surface built on it.
      encoding.position_bits =
          std::min(kMaxQuantizationBits, spacing_bits(model, plan, level) + kGroupedBaseExtraBits);
      encoding.normal_bits =
          std::max(encoding.normal_bits, std::min(encoding.position_bits - 2, 20));
    }
    const bool with_normals = points->has_normals() && encoding.with_normals;
    const auto raw_precision = plan.points_encoding == v1::LEVEL_ENCODING_RAW_FLOAT64
                                   ? wire::RawPrecision::kFloat64
                                   : wire::RawPrecision::kFloat32;
    if (before != nullptr) {
      // The changed points only, against the level the client holds (the same object when the
      // edit kept it: nothing to compare), encoded once per pair of versions and encoding.
      const std::shared_ptr<const PointSet> held = before->level_ptr(level);
      const auto encode_delta = [&] {
        const wire::PointDelta delta =
            held == points ? wire::PointDelta{} : wire::point_delta(*held, *points, with_normals);
        if (delta.size() * 2 > points->size()) return DeltaPayload::whole();
        return DeltaPayload::of(delta.size(), plan.points_encoding == v1::LEVEL_ENCODING_DRACO
                                                  ? wire::encode_delta(delta, encoding)
                                                  : wire::encode_raw_delta(delta, raw_precision));
      };
      const std::string key = points_key(encoding) + " e" +
                              std::to_string(int(plan.points_encoding)) + " delta from v" +
                              std::to_string(base->version);
      const DeltaPayload delta{
          cached(level, key, level_encoding_bytes(plan, points->size(), false), encode_delta)};
      if (!delta.is_whole()) {
        if (!send(level, plan.points_encoding, points->size(), with_normals, delta.payload(),
                  ready_ms, synthesis_ms, {base->version, delta.points()})) {
          return false;
        }
        continue;
      }
    }
    const auto encode = [&] {
      if (plan.points_encoding == v1::LEVEL_ENCODING_DRACO) {
        return wire::encode_points(*points, encoding);
      }
      if (with_normals) return wire::encode_raw_points(*points, raw_precision);
      PointSet positions;
      positions.positions = points->positions;
      return wire::encode_raw_points(positions, raw_precision);
    };
    // Levels synthesized for this stream alone (live band factors) are its own.
    const std::string key =
        points_key(encoding) + " e" + std::to_string(int(plan.points_encoding));
    const std::size_t work = level_encoding_bytes(plan, points->size(), false);
    const auto payload =
        plan.live && level > anchor ? own(work, encode) : cached(level, key, work, encode);
    if (!send(level, plan.points_encoding, points->size(), with_normals, *payload, ready_ms,
              synthesis_ms)) {
      return false;
    }
    if (plan.grouped_details && level == plan.last_points_level) {
      client_coarse =
          plan.points_encoding == v1::LEVEL_ENCODING_DRACO
              ? wire::decode_points(*payload)
              : wire::decode_raw_points(*payload, points->size(), with_normals, raw_precision);
      kept += points->size() * 2 * sizeof(Vec3);
    }
  }
  return true;
}

void fill_info(const EntryView& view, v1::HierarchyInfo* out, bool with_analysis) {
  // Not read since the restart (or evicted): what the store keeps beside it tells the rest.
  if (!view.input && view.summary) out->CopyFrom(*view.summary);
  out->set_id(view.id);
  out->set_name(view.name);
  out->set_version(view.snapshot.version);
  out->set_stored_bytes(view.stored_bytes);
  out->set_held_bytes(view.held_bytes);
  if (!view.damage.empty()) out->set_damage(view.damage);
  if (!view.input) {
    // A stored hierarchy that cannot be read has only its id, name and versions (List shows it
    // all the same).
    if (!view.summary) out->set_oldest_version(view.oldest_version);
    return;
  }
  out->set_oldest_version(view.oldest_version);
  out->set_input_points(view.input->size());
  out->set_input_has_normals(view.input->has_normals());
  const BoundingBox box = bounding_box(view.input->positions);
  wire::to_proto(box.min, out->mutable_bounding_box()->mutable_min());
  wire::to_proto(box.max, out->mutable_bounding_box()->mutable_max());
  if (const Model* model = view.snapshot.model.get()) {
    for (int l = 0; l < model->level_count(); ++l) {
      v1::LevelSummary* level = out->add_levels();
      level->set_level(std::uint32_t(l));
      level->set_points(model->point_count(l));
      if (view.analysis && std::size_t(l) < view.analysis->levels.size()) {
        wire::to_proto(view.analysis->levels[l].outcomes, level->mutable_outcomes());
      }
    }
    out->set_anchor_level(std::uint32_t(model->anchor_level()));
    for (Scalar f : model->synthesis_options().band_factors) out->add_band_factors(f);
    out->set_structure_bytes(model->hierarchy().structure_bytes());
  }
  if (with_analysis && view.analysis) {
    wire::to_proto(*view.analysis, out->mutable_analysis());
    out->mutable_analysis()->set_id(view.id);
  }
}

void list_page(const std::vector<EntryView>& views, const v1::ListRequest& request,
               v1::ListResponse* response, std::size_t max_bytes) {
  constexpr int kDefaultPageSize = 100;
  constexpr int kMaxPageSize = 1000;
  if (request.page_size() < 0) throw InvalidInput("page_size must not be negative");
  const int size = request.page_size() == 0 ? kDefaultPageSize
                                            : std::min(request.page_size(), kMaxPageSize);
  // The token is the creation order of the last hierarchy of the previous page: deletions and
  // uploads in between neither repeat nor skip a hierarchy that stays.
  std::uint64_t after = 0;
  if (!request.page_token().empty()) {
    const std::string& token = request.page_token();
    bool ok = token.size() > 1 && token[0] == 'p' &&
              token.find_first_not_of("0123456789", 1) == std::string::npos;
    if (ok) {
      try {
        after = std::stoull(token.substr(1));
      } catch (const std::exception&) {
        ok = false;
      }
    }
    if (!ok) {
      throw InvalidInput("page_token '" + echoed(token) + "' was not issued by this server");
    }
  }
  int added = 0;
  std::size_t bytes = 0;
  for (const EntryView& view : views) {
    if (view.order <= after) continue;
    v1::HierarchyInfo info;
    if (added < size) fill_info(view, &info, false);
    // A hierarchy's entry and its field tag and length; the page token takes under 32 bytes.
    const std::size_t entry = info.ByteSizeLong() + 16;
    if (added == size || (added > 0 && bytes + entry + 32 > max_bytes)) {
      // Appended, not "p" + std::to_string(after): GCC 12's -Wrestrict false positive.
      std::string token = "p";
      token += std::to_string(after);
      response->set_next_page_token(token);
      return;
    }
    *response->add_hierarchies() = std::move(info);
    bytes += entry;
    after = view.order;
    ++added;
  }
}

std::string export_level(const Model& model, int level, bool ascii, bool double_precision) {
  level = checked_level(model, level, "level");
  PlyWriteOptions options;
  options.binary = !ascii;
  options.double_precision = double_precision;
  return encode_ply(model.level(level), options);
}

std::size_t estimated_export_bytes(const Model& model, std::int64_t level, bool ascii) {
  if (level < 0 || level >= model.level_count()) return 0;
  // encode_ply reserves 48 bytes a point (6 values) in binary; ASCII takes up to 26 characters a
  // value, and the string may double its capacity once more as it grows.
  const std::size_t ply = model.point_count(int(level)) * (ascii ? 2 * 6 * 26 : 48) + 4096;
  return ply + 2 * std::min(ply, std::size_t(1) << 20);
}

}  // namespace mps::server
