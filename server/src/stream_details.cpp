#include "stream_details.h"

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
  out.owner = context_.payloads.cached(level, details_key(encoding),
                                       level_encoding_bytes(plan, details.size(), true),
                                       [&] { return wire::encode_details(details, encoding); });
  out.data = *out.owner;
  out.ready_ms = context_.ms_since_start();
  return out;
}

}  // namespace mps::server
