#pragma once
// proto <-> core conversions, in one place for the server and the client. Every function that
// reads a request validates it and throws mps::InvalidInput with a user-facing message.

#include <google/protobuf/repeated_field.h>

#include <vector>

#include "mps/editing.h"
#include "mps/hierarchy.h"
#include "mps/stats.h"
#include "mps/v1/mps.pb.h"

namespace mps::wire {

/// Analysis options from a request; zero fields and UNSPECIFIED enums keep
/// mps::AnalysisOptions' defaults.
AnalysisOptions analysis_options(const v1::AnalysisOptions& proto);
SynthesisVariant synthesis_variant(v1::SynthesisVariant proto);
v1::SynthesisVariant to_proto(SynthesisVariant variant);
DetailScaling detail_scaling(v1::DetailScaling proto);
v1::DetailScaling to_proto(DetailScaling scaling);

void to_proto(const DetailOutcomeCounts& counts, v1::OutcomeCounts* out);
/// The summary of an analysis (levels, bytes, outcomes, timings).
void to_proto(const AnalysisStats& stats, v1::AnalysisSummary* out);
/// The tiles of AnalysisSummary, one entry per cell that holds points on some level; and back
/// (each level's tiles in the summary's order, each with the points' box over all its levels).
void to_proto(const TileLayout& tiles, v1::AnalysisSummary* out);
TileLayout tile_layout(const v1::AnalysisSummary& proto);
/// The smallest AnalysisOptions.tile_points a request may ask for: smaller tiles would be mostly
/// halo.
inline constexpr std::uint64_t kMinTilePoints = 1000;
/// The inverse, for statistics kept in a store: what the summary carries (every outcome of
/// MPS_DETAIL_OUTCOMES; exhaustive_triangle reads as 0 from statistics stored before it had a
/// field).
DetailOutcomeCounts outcome_counts(const v1::OutcomeCounts& proto);
AnalysisStats analysis_stats(const v1::AnalysisSummary& proto);

/// The affine [A | t] of a request: every row of A present, every number finite.
Affine3x4 affine(const v1::AffineTransform& proto);
void to_proto(const Affine3x4& m, v1::AffineTransform* out);
/// A point of a request (`what` names it in errors); the message must be present and finite.
Vec3 vec3(const v1::Vector3& proto, bool present, const char* what);
void to_proto(const Vec3& v, v1::Vector3* out);

/// google.protobuf.Duration <-> seconds.
void to_proto(double seconds, google::protobuf::Duration* out);
double seconds(const google::protobuf::Duration& duration);

NormalMode normal_mode(v1::NormalMode proto);
v1::NormalMode to_proto(NormalMode mode);

/// Band factors from a request: finite, at most `max_count` entries.
std::vector<Scalar> band_factors(const google::protobuf::RepeatedField<double>& values,
                                 std::size_t max_count);

/// The parameters a client needs to synthesize levels of `hierarchy` exactly as the server does.
void to_proto(const Hierarchy& hierarchy, const SynthesisOptions& synthesis,
              v1::SynthesisParameters* out);
/// The inverse: an empty hierarchy (no base, no details) carrying the MLS parameters, scaling and
/// normal k, and the synthesis options (variant, band factors).
void from_proto(const v1::SynthesisParameters& proto, Hierarchy* hierarchy,
                SynthesisOptions* synthesis);

/// Issue 26: an attribute channel's name, type and components (its values are not sent).
void to_proto(const PointAttribute& attribute, v1::AttributeSummary* out);
/// The layout (channels without values) of a stream header's attributes; InvalidInput on a type,
/// component count or name no channel can have.
PointAttributes attribute_layout(
    const google::protobuf::RepeatedPtrField<v1::AttributeSummary>& proto);

}  // namespace mps::wire
