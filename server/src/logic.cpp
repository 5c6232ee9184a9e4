#include "logic.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <new>
#include <optional>
#include <string>
#include <utility>

#include "attribute_edit.h"
#include "mps/error.h"
#include "mps/io.h"
#include "mps/wire/convert.h"

namespace mps::server {
namespace {

using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point start) {
  return std::chrono::duration<double, std::milli>(Clock::now() - start).count();
}

}  // namespace

int checked_level(const Model& model, std::int64_t level, const char* what) {
  if (level < 0 || level >= model.level_count()) {
    throw InvalidInput(std::string(what) + " " + std::to_string(level) +
                       " is out of range: the hierarchy has levels 0.." +
                       std::to_string(model.level_count() - 1));
  }
  return static_cast<int>(level);
}

namespace {

// Points whose position an edit changed (bit for bit: an identity moves none).
std::size_t moved_points(const PointSet& before, const PointSet& after) {
  std::size_t moved = 0;
  for (std::size_t i = 0; i < before.size(); ++i) {
    if (before.positions[i] != after.positions[i]) ++moved;
  }
  return moved;
}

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

BoundingBox edit_reference(const Model& model) {
  return bounding_box(model.hierarchy().base.positions);
}

namespace {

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

namespace {

/// Bytes of the attribute values of `points` (8 per value, as PointAttribute holds them).
std::size_t attribute_bytes(const PointSet& points) {
  std::size_t values = 0;
  for (const PointAttribute& a : points.attributes) values += a.values.size();
  return values * sizeof(double);
}

}  // namespace

std::size_t estimated_model_bytes(const PointSet& input) {
  // Levels shrink by about 3 each: sum ~1.5 N points of positions + normals (48 bytes), plus the
  // structure (~28 bytes per point) and the kd-trees and dependency radii that make edits
  // incremental (~47 bytes a level point, 64 per input point measured on a bumpy sphere).
  // Attributes (issue 26): ~1.5 N points' values in the levels and ~1.5 N residuals (two per
  // value for float channels): 4x the input's attribute bytes, an estimate not measured.
  return input.size() * (3 * sizeof(Vec3) / 2 * 2 + 28 + 64) + 4 * attribute_bytes(input);
}

std::size_t estimated_analysis_bytes(const PointSet& input, std::size_t tile_points,
                                     int tile_threads) {
  // Per point, and per analysis for the threads it runs on (its own and its OpenMP team) and
  // what the call costs beside (measured with mps-load, 32 clients of ~3,000-point models at a
  // 48 MiB budget: 1 MiB let the peak RSS reach 50.3 MiB, 2 MiB kept it at 46.4 MiB).
  // Attributes (issue 26): the levels' copies and their means and residuals while they are made,
  // 4x the input's attribute bytes (an estimate, not measured).
  const std::size_t whole = input.size() * 400 + 4 * attribute_bytes(input) + (std::size_t(2) << 20);
  // Each tile job beyond the first that runs at once holds its tile's working set too: 86 MiB
  // more peak RSS for a second 250,000-point tile of happy-1m (mps-tiling-bench --tile-threads 2),
  // about 350 bytes a tile point.
  if (tile_points == 0 || input.size() <= tile_points || tile_threads <= 1) return whole;
  return whole + std::size_t(tile_threads - 1) * tile_points * 350;
}

AnalysisOutcome run_analysis(const PointSet& input, const v1::AnalysisOptions& options,
                             const ProgressCallback& progress,
                             std::shared_ptr<TileJobRunner> runner) {
  AnalysisOptions core_options = wire::analysis_options(options);
  core_options.tiling.runner = std::move(runner);
  return run_analysis(input, core_options, wire::synthesis_variant(options.variant()), progress);
}

AnalysisOutcome run_analysis(const PointSet& input, const AnalysisOptions& core_options,
                             SynthesisVariant variant, const ProgressCallback& progress) {
  SynthesisOptions synthesis;
  synthesis.variant = variant;
  // The finest level's normals are made when a stream, fetch or export first asks for them: a
  // positions-only follower never waits for them (issue 28).
  synthesis.lazy_normals = true;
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
      // Issue 26: only a hierarchy with attributes has residuals to scale.
      const bool scale_attributes =
          request.band_scaling().scale_attributes() && model.hierarchy().base.has_attributes();
      if (!same_factors(factors, model.synthesis_options().band_factors) ||
          scale_attributes != model.synthesis_options().scale_attributes) {
        check_band_reach(model, factors, "the band factors");
        // Each level is checked as it is made, and the caller's presence between levels: a
        // refused or abandoned scale stops there (and its caller releases the writer lock).
        const auto check = [&](int level, const PointSet& made) {
          check_edit_extent(made, reference, level, "the band factors");
          if (control.level_made) control.level_made(level);
          if (control.cancelled && control.cancelled()) throw Cancelled();
        };
        out.model = std::make_shared<const Model>(
            model.with_band_scaling(std::move(factors), scale_attributes, check));
      }
      break;
    }
    case v1::EditRequest::kAttributes: {
      // Issue 26: values alone; every level's positions stay (nothing is deferred or checked).
      AttributeEditOutcome edit = apply_attribute_edit(model, request.attributes());
      out.model = std::move(edit.model);
      out.attribute_points_changed = edit.changed;
      break;
    }
    case v1::EditRequest::OPERATION_NOT_SET:
      throw InvalidInput("the edit names no operation");
  }
  return out;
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
  for (const PointAttribute& a : view.input->attributes) {
    v1::AttributeSummary* summary = out->add_attributes();
    summary->set_name(a.name);
    summary->set_type(std::string(attribute_type_name(a.type)));
    summary->set_components(std::uint32_t(a.components));
  }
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
    out->set_band_scaling_scales_attributes(model->synthesis_options().scale_attributes);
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
