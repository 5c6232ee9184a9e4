#include "mps/wire/convert.h"

#include <cmath>
#include <string>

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
  // The fast variant needs delta_tilde; it is stored either way (DetailOptions' default).
  return options;
}

SynthesisVariant synthesis_variant(v1::SynthesisVariant proto) {
  switch (proto) {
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

void to_proto(const DetailOutcomeCounts& c, v1::OutcomeCounts* out) {
  out->set_converged(c.converged);
  out->set_damped(c.damped);
  out->set_jittered(c.jittered);
  out->set_gave_up(c.gave_up);
  out->set_outside_triangle(c.outside_triangle);
  out->set_boundary_case(c.boundary_case);
  out->set_sphere_retry(c.sphere_retry);
  out->set_projection_failed(c.projection_failed);
  out->set_robust_solve(c.robust_solve);
  out->set_alternative_triangle(c.alternative_triangle);
  out->set_projection_rescued(c.projection_rescued);
  out->set_corrected(c.corrected);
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
    s->set_seconds(stage.seconds);
  }
  out->set_total_seconds(stats.total_seconds);
  out->set_depth(stats.depth);
}

namespace {
void require_finite(const google::protobuf::RepeatedField<double>& values, const char* what) {
  for (double v : values) {
    if (!std::isfinite(v)) throw InvalidInput(std::string(what) + " has a non-finite number");
  }
}
}  // namespace

Affine3x4 affine(const google::protobuf::RepeatedField<double>& values) {
  if (values.size() != 12) {
    throw InvalidInput("transform needs 12 numbers (row-major 3x4), got " +
                       std::to_string(values.size()));
  }
  require_finite(values, "transform");
  Affine3x4 m;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) m(r, c) = values[r * 4 + c];
  }
  return m;
}

Vec3 vec3(const google::protobuf::RepeatedField<double>& values, const char* what) {
  if (values.size() != 3) {
    throw InvalidInput(std::string(what) + " needs 3 numbers, got " +
                       std::to_string(values.size()));
  }
  require_finite(values, what);
  return Vec3(values[0], values[1], values[2]);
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
  mls->set_normal_mode(static_cast<std::uint32_t>(hierarchy.mls.normal_mode));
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
  if (mls.k() < 1 || mls.normal_mode() > 2 || proto.normal_k() < 1) {
    throw InvalidInput("stream header: invalid synthesis parameters");
  }
  hierarchy->mls.k = mls.k();
  hierarchy->mls.support_fraction = mls.support_fraction();
  hierarchy->mls.normal_mode = static_cast<NormalMode>(mls.normal_mode());
  hierarchy->mls.max_projection_iterations = static_cast<int>(mls.max_projection_iterations());
  hierarchy->mls.projection_tolerance = mls.projection_tolerance();
  hierarchy->mls.max_intersection_iterations =
      static_cast<int>(mls.max_intersection_iterations());
  hierarchy->mls.intersection_tolerance = mls.intersection_tolerance();
  hierarchy->normal_k = proto.normal_k();
  synthesis->variant = synthesis_variant(proto.variant());
  synthesis->band_factors.assign(proto.band_factors().begin(), proto.band_factors().end());
}

}  // namespace mps::wire
