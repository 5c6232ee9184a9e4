#include "stream_details.h"

#include "stream_attributes.h"

namespace mps::server {

std::optional<LevelPayload> OrderedDetailsSource::payload(int level) {
  const StreamPlan& plan = context_.plan;
  const DetailLevel& details = context_.model.hierarchy().details[std::size_t(level)];
  const wire::DetailEncoding encoding =
      ordered_details_encoding(context_.model, plan, context_.budget, details, level);
  LevelPayload out;
  out.level = level;
  out.encoding = v1::LEVEL_ENCODING_DETAILS;
  out.points = details.size();
  const std::size_t work = level_encoding_bytes(plan, details.size(), true);
  out.owner = context_.payloads.cached(level, details_key(encoding), work,
                                       [&] { return wire::encode_details(details, encoding); });
  if (!plan.points.attributes.empty()) {
    // The tuples, then the residuals of the channels over them as the client decodes them.
    const PayloadCache::Payload tuples = out.owner;
    out.owner = context_.payloads.cached(
        level, details_key(encoding) + attributes_key(plan.points.attributes), work, [&] {
          return *tuples + detail_attribute_block(context_.model, plan, level, *tuples);
        });
    out.attribute_bytes = out.owner->size() - tuples->size();
  }
  out.data = *out.owner;
  out.ready_ms = context_.ms_since_start();
  return out;
}

}  // namespace mps::server
