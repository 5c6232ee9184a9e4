#include "mps/wire/convert.h"

#include <algorithm>
#include <cmath>
#include <iterator>
#include <map>
#include <string>
#include <tuple>
#include <vector>

#include "mps/error.h"

namespace mps::wire {

AnalysisOptions analysis_options(const v1::AnalysisOptions& proto) {
  AnalysisOptions options;
  if (proto.levels() != 0) {
    if (proto.levels() > 32) {
      throw InvalidInput("levels must be in 1..32 (0: automatic), got " +
                         std::to_string(proto.levels()));
    }
    options.levels = static_cast<int>(proto.levels());
  }
  options.coarsest_points = proto.coarsest_points();
  if (options.levels > 0 && options.coarsest_points > 0) {
    throw InvalidInput("set levels or coarsest_points, not both");
  }
  if (proto.min_level_points() != 0) options.min_level_points = proto.min_level_points();
  if (proto.mls_k() != 0) {
    if (proto.mls_k() < 4 || proto.mls_k() > 64) {
      throw InvalidInput("mls_k must be in 4..64, got " + std::to_string(proto.mls_k()));
    }
    options.mls.k = proto.mls_k();
  }
  options.details.scaling = detail_scaling(proto.scaling());
  if (proto.tile_points() != 0 && proto.tile_points() < kMinTilePoints) {
    throw InvalidInput("tile_points must be at least " + std::to_string(kMinTilePoints) +
                       " (0: the server's default), got " + std::to_string(proto.tile_points()));
  }
  options.tiling.tile_points = proto.tile_points();
  // The fast variant needs delta_tilde; it is stored either way (DetailOptions' default).
  return options;
}

SynthesisVariant synthesis_variant(v1::SynthesisVariant proto) {
  switch (proto) {
    case v1::SYNTHESIS_VARIANT_UNSPECIFIED:
    case v1::SYNTHESIS_VARIANT_EXACT: return SynthesisVariant::kExact;
    case v1::SYNTHESIS_VARIANT_FAST: return SynthesisVariant::kFast;
    default: throw InvalidInput("unknown synthesis variant " + std::to_string(int(proto)));
  }
}

v1::SynthesisVariant to_proto(SynthesisVariant variant) {
  return variant == SynthesisVariant::kFast ? v1::SYNTHESIS_VARIANT_FAST
                                            : v1::SYNTHESIS_VARIANT_EXACT;
}

DetailScaling detail_scaling(v1::DetailScaling proto) {
  switch (proto) {
    case v1::DETAIL_SCALING_UNSPECIFIED:
    case v1::DETAIL_SCALING_NONE: return DetailScaling::kNone;
    case v1::DETAIL_SCALING_AREA: return DetailScaling::kArea;
    case v1::DETAIL_SCALING_LENGTH: return DetailScaling::kLength;
    default: throw InvalidInput("unknown detail scaling " + std::to_string(int(proto)));
  }
}

v1::DetailScaling to_proto(DetailScaling scaling) {
  switch (scaling) {
    case DetailScaling::kArea: return v1::DETAIL_SCALING_AREA;
    case DetailScaling::kLength: return v1::DETAIL_SCALING_LENGTH;
    case DetailScaling::kNone: break;
  }
  return v1::DETAIL_SCALING_NONE;
}

NormalMode normal_mode(v1::NormalMode proto) {
  switch (proto) {
    case v1::NORMAL_MODE_UNSPECIFIED:
    case v1::NORMAL_MODE_AUTO: return NormalMode::kAuto;
    case v1::NORMAL_MODE_COVARIANCE: return NormalMode::kCovariance;
    case v1::NORMAL_MODE_WEIGHTED_AVERAGE: return NormalMode::kWeightedAverage;
    default: throw InvalidInput("unknown normal mode " + std::to_string(int(proto)));
  }
}

v1::NormalMode to_proto(NormalMode mode) {
  switch (mode) {
    case NormalMode::kCovariance: return v1::NORMAL_MODE_COVARIANCE;
    case NormalMode::kWeightedAverage: return v1::NORMAL_MODE_WEIGHTED_AVERAGE;
    case NormalMode::kAuto: break;
  }
  return v1::NORMAL_MODE_AUTO;
}

void to_proto(double seconds, google::protobuf::Duration* out) {
  // Durations here are non-negative elapsed times; nanos rounded to the nearest.
  const double whole = std::floor(seconds);
  std::int64_t s = static_cast<std::int64_t>(whole);
  std::int32_t nanos = static_cast<std::int32_t>(std::lround((seconds - whole) * 1e9));
  if (nanos >= 1'000'000'000) {
    ++s;
    nanos -= 1'000'000'000;
  }
  out->set_seconds(s);
  out->set_nanos(nanos);
}

double seconds(const google::protobuf::Duration& duration) {
  return double(duration.seconds()) + 1e-9 * double(duration.nanos());
}

void to_proto(const DetailOutcomeCounts& c, v1::OutcomeCounts* out) {
#define MPS_OUTCOME_TO_PROTO(name) out->set_##name(c.name);
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_TO_PROTO)
#undef MPS_OUTCOME_TO_PROTO
}

void to_proto(const AnalysisStats& stats, v1::AnalysisSummary* out) {
  out->clear_levels();
  DetailOutcomeCounts totals;
  for (const LevelStats& level : stats.levels) {
    v1::LevelSummary* l = out->add_levels();
    l->set_level(static_cast<std::uint32_t>(level.level));
    l->set_points(level.points);
    to_proto(level.outcomes, l->mutable_outcomes());
    l->set_failing_neighbourhoods(level.failing_neighbourhoods);
    totals += level.outcomes;
  }
  out->set_input_points(stats.input_points);
  out->set_input_bytes(stats.input_bytes);
  out->set_structure_bytes(stats.structure_bytes);
  to_proto(totals, out->mutable_totals());
  out->clear_stages();
  for (const StageTime& stage : stats.stages) {
    v1::StageTiming* s = out->add_stages();
    s->set_stage(stage.stage);
    to_proto(stage.seconds, s->mutable_duration());
  }
  to_proto(stats.total_seconds, out->mutable_total_duration());
  out->set_depth(stats.depth);
  to_proto(stats.tiles, out);
  out->set_points_added(stats.points_added);
  out->set_points_removed(stats.points_removed);
}

namespace {

void box_to_proto(const BoundingBox& box, v1::BoundingBox* out) {
  to_proto(box.min, out->mutable_min());
  to_proto(box.max, out->mutable_max());
}

BoundingBox bounding_box_of(const v1::BoundingBox& proto) {
  return {Vec3(proto.min().x(), proto.min().y(), proto.min().z()),
          Vec3(proto.max().x(), proto.max().y(), proto.max().z())};
}

BoundingBox merged(const BoundingBox& a, const BoundingBox& b) {
  return {a.min.cwiseMin(b.min), a.max.cwiseMax(b.max)};
}

}  // namespace

void to_proto(const TileLayout& tiles, v1::AnalysisSummary* out) {
  out->clear_tiles();
  if (tiles.empty()) return;
  out->set_tile_points(tiles.tile_points);
  box_to_proto(tiles.root, out->mutable_tile_root());
  out->set_tile_computed(tiles.tile_computed);
  out->set_recomputed_wider(tiles.recomputed_wider);
  out->set_recomputed_whole(tiles.recomputed_whole);
  out->set_tile_jobs(tiles.jobs);
  out->set_tile_jobs_reused(tiles.jobs_reused);
  // One entry per cell that holds points on some level, finest level's cells first.
  const std::size_t levels = tiles.levels.size();
  std::vector<const LevelTile*> first;  // the cell's finest appearance
  std::vector<std::vector<std::uint64_t>> points;
  std::vector<BoundingBox> bounds;
  // Each cell's entry by its coordinates: a model of 10^4 tiles lists them in n log n.
  std::map<std::tuple<int, std::uint32_t, std::uint32_t, std::uint32_t>, std::size_t> index;
  for (std::size_t l = levels; l-- > 0;) {
    for (const LevelTile& t : tiles.levels[l]) {
      if (t.points == 0) continue;
      const auto [it, added] =
          index.try_emplace(std::tuple(t.cell.depth, t.cell.x, t.cell.y, t.cell.z), first.size());
      const std::size_t i = it->second;
      if (added) {
        first.push_back(&t);
        points.emplace_back(levels, 0);
        bounds.push_back(t.bounds);
      }
      points[i][l] = t.points;
      bounds[i] = merged(bounds[i], t.bounds);
    }
  }
  for (std::size_t i = 0; i < first.size(); ++i) {
    v1::TileSummary* t = out->add_tiles();
    t->set_depth(std::uint32_t(first[i]->cell.depth));
    t->set_x(first[i]->cell.x);
    t->set_y(first[i]->cell.y);
    t->set_z(first[i]->cell.z);
    box_to_proto(cell_box(tiles.root, first[i]->cell), t->mutable_box());
    box_to_proto(bounds[i], t->mutable_bounds());
    for (const std::uint64_t p : points[i]) t->add_points(p);
    t->set_analysed_by(first[i]->analysed_by);
  }
}

TileLayout tile_layout(const v1::AnalysisSummary& proto) {
  TileLayout tiles;
  if (proto.tiles_size() == 0) return tiles;
  tiles.tile_points = proto.tile_points();
  tiles.root = bounding_box_of(proto.tile_root());
  tiles.tile_computed = proto.tile_computed();
  tiles.recomputed_wider = proto.recomputed_wider();
  tiles.recomputed_whole = proto.recomputed_whole();
  tiles.jobs = proto.tile_jobs();
  tiles.jobs_reused = proto.tile_jobs_reused();
  tiles.levels.resize(std::size_t(proto.levels_size()));
  for (const v1::TileSummary& t : proto.tiles()) {
    const TileCell cell{int(t.depth()), t.x(), t.y(), t.z()};
    for (int l = 0; l < t.points_size() && l < proto.levels_size(); ++l) {
      if (t.points(l) == 0) continue;
      tiles.levels[std::size_t(l)].push_back(
          {cell, t.points(l), bounding_box_of(t.bounds()), t.analysed_by()});
    }
  }
  return tiles;
}

DetailOutcomeCounts outcome_counts(const v1::OutcomeCounts& p) {
  DetailOutcomeCounts c;
#define MPS_OUTCOME_FROM_PROTO(name) c.name = p.name();
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_FROM_PROTO)
#undef MPS_OUTCOME_FROM_PROTO
  return c;
}

AnalysisStats analysis_stats(const v1::AnalysisSummary& proto) {
  AnalysisStats stats;
  for (const v1::LevelSummary& l : proto.levels()) {
    LevelStats level;
    level.level = int(l.level());
    level.points = l.points();
    level.outcomes = outcome_counts(l.outcomes());
    level.failing_neighbourhoods = l.failing_neighbourhoods();
    stats.levels.push_back(level);
  }
  stats.input_points = proto.input_points();
  stats.input_bytes = proto.input_bytes();
  stats.structure_bytes = proto.structure_bytes();
  for (const v1::StageTiming& s : proto.stages()) {
    stats.stages.push_back({s.stage(), seconds(s.duration())});
  }
  stats.total_seconds = seconds(proto.total_duration());
  stats.depth = proto.depth();
  stats.tiles = tile_layout(proto);
  stats.points_added = proto.points_added();
  stats.points_removed = proto.points_removed();
  return stats;
}

namespace {
void require_finite(const google::protobuf::RepeatedField<double>& values, const char* what) {
  for (double v : values) {
    if (!std::isfinite(v)) throw InvalidInput(std::string(what) + " has a non-finite number");
  }
}

Vec3 finite_vec3(const v1::Vector3& v, const std::string& what) {
  const Vec3 out(v.x(), v.y(), v.z());
  if (!out.allFinite()) throw InvalidInput(what + " has a non-finite number");
  return out;
}
}  // namespace

Affine3x4 affine(const v1::AffineTransform& proto) {
  if (!proto.has_row_x() || !proto.has_row_y() || !proto.has_row_z()) {
    throw InvalidInput("transform needs the three rows row_x, row_y, row_z of its matrix");
  }
  Affine3x4 m;
  m.row(0).head<3>() = finite_vec3(proto.row_x(), "transform").transpose();
  m.row(1).head<3>() = finite_vec3(proto.row_y(), "transform").transpose();
  m.row(2).head<3>() = finite_vec3(proto.row_z(), "transform").transpose();
  m.col(3) = finite_vec3(proto.translation(), "transform");  // absent: zero
  return m;
}

void to_proto(const Affine3x4& m, v1::AffineTransform* out) {
  to_proto(Vec3(m.row(0).head<3>().transpose()), out->mutable_row_x());
  to_proto(Vec3(m.row(1).head<3>().transpose()), out->mutable_row_y());
  to_proto(Vec3(m.row(2).head<3>().transpose()), out->mutable_row_z());
  to_proto(Vec3(m.col(3)), out->mutable_translation());
}

Vec3 vec3(const v1::Vector3& proto, bool present, const char* what) {
  if (!present) throw InvalidInput(std::string(what) + " is required");
  return finite_vec3(proto, what);
}

void to_proto(const Vec3& v, v1::Vector3* out) {
  out->set_x(v.x());
  out->set_y(v.y());
  out->set_z(v.z());
}

std::vector<Scalar> band_factors(const google::protobuf::RepeatedField<double>& values,
                                 std::size_t max_count) {
  if (static_cast<std::size_t>(values.size()) > max_count) {
    throw InvalidInput("got " + std::to_string(values.size()) + " band factors for " +
                       std::to_string(max_count) + " bands");
  }
  require_finite(values, "band factors");
  return {values.begin(), values.end()};
}

void to_proto(const Hierarchy& hierarchy, const SynthesisOptions& synthesis,
              v1::SynthesisParameters* out) {
  out->set_scaling(to_proto(hierarchy.scaling));
  out->set_variant(to_proto(synthesis.variant));
  v1::MlsParameters* mls = out->mutable_mls();
  mls->set_k(static_cast<std::uint32_t>(hierarchy.mls.k));
  mls->set_support_fraction(hierarchy.mls.support_fraction);
  mls->set_normal_mode(to_proto(hierarchy.mls.normal_mode));
  mls->set_max_projection_iterations(
      static_cast<std::uint32_t>(hierarchy.mls.max_projection_iterations));
  mls->set_projection_tolerance(hierarchy.mls.projection_tolerance);
  mls->set_max_intersection_iterations(
      static_cast<std::uint32_t>(hierarchy.mls.max_intersection_iterations));
  mls->set_intersection_tolerance(hierarchy.mls.intersection_tolerance);
  out->set_normal_k(static_cast<std::uint32_t>(hierarchy.normal_k));
  out->clear_band_factors();
  for (Scalar f : synthesis.band_factors) out->add_band_factors(f);
}

void from_proto(const v1::SynthesisParameters& proto, Hierarchy* hierarchy,
                SynthesisOptions* synthesis) {
  hierarchy->scaling = detail_scaling(proto.scaling());
  const v1::MlsParameters& mls = proto.mls();
  if (mls.k() < 1 || proto.normal_k() < 1) {
    throw InvalidInput("stream header: invalid synthesis parameters");
  }
  hierarchy->mls.k = mls.k();
  hierarchy->mls.support_fraction = mls.support_fraction();
  hierarchy->mls.normal_mode = normal_mode(mls.normal_mode());
  hierarchy->mls.max_projection_iterations = static_cast<int>(mls.max_projection_iterations());
  hierarchy->mls.projection_tolerance = mls.projection_tolerance();
  hierarchy->mls.max_intersection_iterations =
      static_cast<int>(mls.max_intersection_iterations());
  hierarchy->mls.intersection_tolerance = mls.intersection_tolerance();
  hierarchy->normal_k = proto.normal_k();
  synthesis->variant = synthesis_variant(proto.variant());
  synthesis->band_factors.assign(proto.band_factors().begin(), proto.band_factors().end());
}

void to_proto(const PointAttribute& attribute, v1::AttributeSummary* out) {
  out->set_name(attribute.name);
  out->set_type(std::string(attribute_type_name(attribute.type)));
  out->set_components(std::uint32_t(attribute.components));
}

PointAttributes attribute_layout(
    const google::protobuf::RepeatedPtrField<v1::AttributeSummary>& proto) {
  constexpr AttributeType kTypes[] = {
      AttributeType::kUint8,  AttributeType::kInt8,  AttributeType::kUint16,
      AttributeType::kInt16,  AttributeType::kUint32, AttributeType::kInt32,
      AttributeType::kFloat32, AttributeType::kFloat64};
  PointAttributes out;
  for (const v1::AttributeSummary& a : proto) {
    const AttributeType* type = std::find_if(std::begin(kTypes), std::end(kTypes),
                                             [&](AttributeType t) { return attribute_type_name(t) == a.type(); });
    if (type == std::end(kTypes)) {
      throw InvalidInput("stream header: attribute '" + a.name() + "' has an unknown type '" +
                         a.type() + "'");
    }
    if (a.components() < 1 || a.components() > 4) {
      throw InvalidInput("stream header: attribute '" + a.name() + "' has " +
                         std::to_string(a.components()) + " components");
    }
    out.push_back(PointAttribute{a.name(), *type, int(a.components()), {}});
  }
  validate_attributes(out, 0, "stream header");
  return out;
}

}  // namespace mps::wire
