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

/// Analysis options from a request; zero fields keep mps::AnalysisOptions' defaults.
AnalysisOptions analysis_options(const v1::AnalysisOptions& proto);
SynthesisVariant synthesis_variant(v1::SynthesisVariant proto);
v1::SynthesisVariant to_proto(SynthesisVariant variant);
DetailScaling detail_scaling(v1::DetailScaling proto);
v1::DetailScaling to_proto(DetailScaling scaling);

void to_proto(const DetailOutcomeCounts& counts, v1::OutcomeCounts* out);
/// The summary of an analysis (levels, bytes, outcomes, timings).
void to_proto(const AnalysisStats& stats, v1::AnalysisSummary* out);

/// A row-major 3x4 affine from exactly 12 finite numbers.
Affine3x4 affine(const google::protobuf::RepeatedField<double>& values);
/// A point from exactly 3 finite numbers.
Vec3 vec3(const google::protobuf::RepeatedField<double>& values, const char* what);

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

}  // namespace mps::wire
