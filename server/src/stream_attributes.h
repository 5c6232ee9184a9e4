#pragma once
// Which of a level's attributes a stream carries (issue 26): StreamLevelsRequest.attributes and
// attribute_bits resolved against the model's channels into the plan's Draco settings, and the
// channels the stream header announces.

#include <string>
#include <string_view>
#include <vector>

#include "mps/v1/mps.pb.h"
#include "stream_plan.h"

namespace mps::server {

/// Resolves the request's selection into plan.points (attributes, attribute_bits, with_normals).
/// Nothing changes without a selection. Throws InvalidInput on a name the model lacks, "normals"
/// with positions_only, attribute bits out of range, or channels in an encoding that carries none
/// (raw) or a mode that does not carry them yet. Runs after the points encoding is negotiated.
void plan_attributes(const Model& model, const v1::StreamLevelsRequest& request,
                     StreamPlan& plan);

/// The residuals of the plan's channels of level `level` (details mode) over the beta
/// interpolation of the tuples of `tuples` (its encode_details payload) as the client decodes
/// them, so that its synthesis rebuilds every value bit for bit, in wire::encode_attribute_residuals's
/// block.
std::string detail_attribute_block(const Model& model, const StreamPlan& plan, int level,
                                   std::string_view tuples);

/// A cache key's suffix for the channels `names`.
std::string attributes_key(const std::vector<std::string>& names);

/// StreamHeader.attributes: the channels plan.points.attributes names, as the model holds them.
void header_attributes(const Model& model, const StreamPlan& plan, v1::StreamHeader* header);

}  // namespace mps::server
