#include "stream_points.h"

#include <utility>
#include <vector>

#include "logic.h"
#include "mps/wire/raw.h"
#include "stream_grouped.h"

namespace mps::server {

std::shared_ptr<const PointSet> PointsSource::synthesize(int level, double* synthesis_ms) {
  const Model& model = context_.model;
  const auto t = StreamContext::Clock::now();
  // The synthesis's working memory: the level, its kd-tree and the coarser one's MLS.
  context_.payloads.hold(model.point_count(level) * 160);
  std::vector<PointSet> next =
      synthesize_levels(model.hierarchy(), level - 1, *previous_, context_.plan.synthesis, level);
  auto points = std::make_shared<const PointSet>(std::move(next.back()));
  *synthesis_ms = StreamContext::ms_since(t);
  // The request's band factors are an edit that is not stored: the same reach holds.
  check_edit_extent(*points, edit_reference(model), level, "the requested band factors");
  return points;
}

std::shared_ptr<const PointSet> held_points(const Model& model, int level, bool with_normals,
                                            bool with_attributes) {
  // Attributes come with the level (a lazily made finest level makes them with its normals).
  if (with_normals || with_attributes || model.normals_ready(level)) {
    return model.level_ptr(level);
  }
  // A positions-only stream never waits for normals that a model makes lazily (the finest
  // level's, SynthesisOptions::lazy_normals): it reads a copy of the positions instead, which
  // takes the room the model's footprint counts for the normals not made yet.
  auto out = std::make_shared<PointSet>();
  out->positions = *model.positions_ptr(level);
  return out;
}

std::optional<PointsLevel> PointsSource::prepare(int level) {
  const StreamPlan& plan = context_.plan;
  const bool live = plan.live && level > context_.model.anchor_level();
  PointsLevel out;
  out.level = level;
  out.own = live;
  out.points = live ? synthesize(level, &out.synthesis_ms) : held_points(context_.model, level, plan.points.with_normals,
                                 !plan.points.attributes.empty());
  previous_ = out.points;
  if (live) context_.payloads.set_kept(out.points->size() * 2 * sizeof(Vec3));
  if (level < plan.start_level) return std::nullopt;
  out.ready_ms = context_.ms_since_start();
  out.encoding =
      points_level_encoding(context_.model, plan, context_.budget, level, out.points->size());
  out.with_normals = out.points->has_normals() && out.encoding.with_normals;
  return out;
}

std::string encode_level_points(const StreamPlan& plan, const PointsLevel& level,
                                const PointSet& points) {
  if (plan.points_encoding == v1::LEVEL_ENCODING_DRACO) {
    return wire::encode_points(points, level.encoding);
  }
  const wire::RawPrecision precision = raw_precision(plan.points_encoding);
  if (level.with_normals) return wire::encode_raw_points(points, precision);
  PointSet positions;
  positions.positions = points.positions;
  return wire::encode_raw_points(positions, precision);
}

LevelPayload PointsSource::encode(const PointsLevel& level) {
  const StreamPlan& plan = context_.plan;
  const PointSet& points = *level.points;
  const auto encode = [&] { return encode_level_points(plan, level, points); };
  // Levels synthesized for this stream alone (live band factors) are its own.
  const std::string key =
      points_key(level.encoding) + " e" + std::to_string(int(plan.points_encoding));
  const std::size_t work = level_encoding_bytes(plan, points.size(), false);
  LevelPayload out;
  out.level = level.level;
  out.encoding = plan.points_encoding;
  out.points = points.size();
  out.has_normals = level.with_normals;
  out.owner = level.own ? context_.payloads.own(work, encode)
                        : context_.payloads.cached(level.level, key, work, encode);
  out.data = *out.owner;
  out.ready_ms = level.ready_ms;
  out.synthesis_ms = level.synthesis_ms;
  return out;
}

std::optional<LevelPayload> PointsSource::payload(int level) {
  const std::optional<PointsLevel> prepared = prepare(level);
  if (!prepared) return std::nullopt;
  return encode(*prepared);
}

void PointsSource::sent(const LevelPayload& payload) {
  if (closed_loop_ != nullptr && payload.level == context_.plan.last_points_level) {
    closed_loop_->start_from(payload);
  }
}

}  // namespace mps::server
