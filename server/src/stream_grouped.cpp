#include "stream_grouped.h"

#include <cstdio>
#include <utility>

#include "mps/error.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "mps/wire/raw.h"

namespace mps::server {

GroupedDetailsSource::GroupedDetailsSource(const StreamContext& context,
                                           const v1::StreamHeader& header)
    : context_(context) {
  wire::from_proto(header.synthesis(), &client_synthesis_, &client_options_);
}

void GroupedDetailsSource::start_from(const LevelPayload& base) {
  client_coarse_ = base.encoding == v1::LEVEL_ENCODING_DRACO
                       ? wire::decode_points(base.data)
                       : wire::decode_raw_points(base.data, base.points, base.has_normals,
                                                 raw_precision(base.encoding));
  context_.payloads.add_kept(base.points * 2 * sizeof(Vec3));
}

const wire::BoundedDetails& GroupedDetailsSource::made() {
  if (!made_) {
    if (!client_coarse_) throw InvalidInput("stream: no coarser level for grouped details");
    made_ = wire::encode_bounded_details(
        grouped_->details, *client_coarse_,
        wire::reordered(context_.model.level(level_), grouped_->new_index).positions,
        client_synthesis_, client_options_, level_, encoding_, bound_);
  }
  return *made_;
}

std::optional<LevelPayload> GroupedDetailsSource::payload(int level) {
  const StreamPlan& plan = context_.plan;
  level_ = level;
  made_.reset();
  grouped_ =
      wire::group_by_t0(context_.model.hierarchy().details[std::size_t(level)], coarse_new_index_);
  const DetailLevel& details = grouped_->details;
  // Steps come from the level's bound (encode_bounded_details); delta_tilde where Eq. 15 needs it.
  encoding_ = plan.details;
  encoding_.with_delta_tilde = plan.details.with_delta_tilde || details.has_delta_tilde();
  bound_ = grouped_bound(context_.model, plan, level);
  char key[96];
  std::snprintf(key, sizeof key, "details grouped bound %a %s", bound_,
                encoding_.with_delta_tilde ? "+tilde" : "-tilde");
  key_ = key;
  LevelPayload out;
  out.level = level;
  out.encoding = v1::LEVEL_ENCODING_DETAILS;
  out.points = details.size();
  out.owner =
      context_.payloads.cached(level, key_, level_encoding_bytes(plan, details.size(), true),
                               [&] { return made().payload; });
  out.data = *out.owner;
  out.ready_ms = context_.ms_since_start();
  return out;
}

void GroupedDetailsSource::sent(const LevelPayload& payload) {
  const std::size_t points = payload.points;
  if (payload.level < context_.plan.target_level) {
    const auto client_level = context_.payloads.cached(
        payload.level, key_ + " client level", level_encoding_bytes(context_.plan, points, true),
        [&] { return wire::encode_raw_points(made().client_level, wire::RawPrecision::kFloat64); });
    client_coarse_ =
        wire::decode_raw_points(*client_level, points, true, wire::RawPrecision::kFloat64);
    context_.payloads.set_kept(points * 2 * sizeof(Vec3));
  }
  coarse_new_index_ = std::move(grouped_->new_index);
}

}  // namespace mps::server
