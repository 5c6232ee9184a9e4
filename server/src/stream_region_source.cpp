#include "stream_region_source.h"

#include <cstdint>
#include <cstring>
#include <memory>
#include <string>
#include <utility>

#include "stream_deltas.h"
#include "stream_points.h"
#include "stream_region_details.h"

namespace mps::server {
namespace {

// Whether point i of a level changed between `a` and `b` where the filter keeps points.
bool changed_inside(const std::vector<Vec3>& a, const std::vector<Vec3>& b, std::size_t i,
                    const LevelFilter& filter) {
  return filter.keeps(a[i]) || filter.keeps(b[i]);
}

// Whether level `level` of `next` differs from `last`'s where the filter keeps points
// (positions, and normals when `normals`).
bool level_reaches(const Model& last, const Model& next, int level, const LevelFilter& filter,
                   bool normals) {
  if (filter.keeps_nothing()) return false;
  const auto a = last.positions_ptr(level);
  const auto b = next.positions_ptr(level);
  if (a->size() != b->size()) return true;
  const bool same_positions = a == b;
  for (std::size_t i = 0; i < a->size() && !same_positions; ++i) {
    if ((*a)[i] != (*b)[i] && changed_inside(*a, *b, i, filter)) return true;
  }
  if (!normals) return false;
  const auto pa = last.level_ptr(level);
  const auto pb = next.level_ptr(level);
  if (pa == pb || pa->normals.size() != pb->normals.size()) return pa != pb;
  for (std::size_t i = 0; i < pa->size(); ++i) {
    if (pa->normals[i] != pb->normals[i] && changed_inside(*a, *b, i, filter)) return true;
  }
  return false;
}

}  // namespace

LevelFilter level_filter(const StreamPlan& plan, int level) {
  LevelFilter filter;
  if (plan.region) {
    filter.region = &*plan.region;
    filter.margin = plan.region_margins[std::size_t(level)];
  }
  if (plan.detail) {
    filter.center = plan.detail->camera;
    filter.radius = plan.detail->radii[std::size_t(level)];
  }
  return filter;
}

bool reaches_region(const Model& last, const Model& next, const StreamPlan& plan) {
  if (!plan.region && !plan.detail) return true;
  if (last.hierarchy_ptr() != next.hierarchy_ptr() ||
      last.level_count() != next.level_count()) {
    return true;
  }
  // Details mode: the levels from the last points level on are the region's closure.
  const bool details = plan.mode == v1::TRANSFER_MODE_DETAILS;
  if (details && reaches_region_details(last, next, plan)) return true;
  const int last_level = details ? plan.last_points_level - 1 : plan.target_level;
  for (int level = plan.start_level; level <= last_level; ++level) {
    if (level_reaches(last, next, level, level_filter(plan, level), plan.points.with_normals)) {
      return true;
    }
  }
  return false;
}

std::optional<LevelPayload> RegionPointsSource::payload(int level) {
  const std::optional<PointsLevel> prepared = points_.prepare(level);
  if (!prepared) return std::nullopt;
  const StreamPlan& plan = context_.plan;
  LevelFilter filter = level_filter(plan, level);
  if (over_budget_) filter.radius = 0;  // nothing more (StreamLevelOfDetail.point_budget)
  const auto encode = [&] {
    const PointSet inside = points_in_region(*prepared->points, filter);
    // No points: an empty payload, in every encoding (Draco has no empty point cloud).
    if (inside.empty()) return with_point_count(0, std::string());
    return with_point_count(inside.size(), encode_level_points(plan, *prepared, inside));
  };
  const std::string key = points_key(prepared->encoding) + " e" +
                          std::to_string(int(plan.points_encoding)) + " " + region_key(filter);
  if (before_ != nullptr) {
    if (std::optional<LevelPayload> out = delta(*prepared, filter, key)) return out;
  }
  // The whole level's work bounds the region's.
  const std::size_t work = level_encoding_bytes(plan, prepared->points->size(), false);
  LevelPayload out;
  out.level = level;
  out.encoding = plan.points_encoding;
  out.has_normals = prepared->with_normals;
  out.owner = prepared->own ? context_.payloads.own(work, encode)
                            : context_.payloads.cached(level, key, work, encode);
  out.points = point_count_of(*out.owner);
  const std::uint64_t budget = plan.detail ? plan.detail->point_budget : 0;
  if (budget != 0 && (over_budget_ || sent_points_ + out.points > budget)) {
    // This level and every finer one come empty (StreamLevelOfDetail.point_budget).
    over_budget_ = true;
    out.owner = std::make_shared<const std::string>(with_point_count(0, std::string()));
    out.points = 0;
  }
  sent_points_ += out.points;
  out.data = std::string_view(*out.owner).substr(kPointCountBytes);
  out.ready_ms = prepared->ready_ms;
  out.synthesis_ms = prepared->synthesis_ms;
  return out;
}

// The region's part of the level against the same part of the level the client holds (their
// points in level order, each filtered by its own position: a point that moved across the
// border changes the count, and the level goes whole).
std::optional<LevelPayload> RegionPointsSource::delta(const PointsLevel& prepared,
                                                      const LevelFilter& filter,
                                                      const std::string& key) {
  const StreamPlan& plan = context_.plan;
  const std::vector<std::string>& channels = plan.points.attributes;
  const auto make = [&]() -> std::optional<LevelDelta> {
    const std::shared_ptr<const PointSet> held =
        held_points(*before_, prepared.level, plan.points.with_normals, !channels.empty());
    const PointSet then = points_in_region(*held, filter);
    const PointSet now = points_in_region(*prepared.points, filter);
    if (then.size() != now.size()) return std::nullopt;
    LevelDelta change;
    change.level_points = now.size();
    if (held != prepared.points) {
      change.delta = wire::point_delta(then, now, prepared.with_normals, channels);
    }
    return change;
  };
  return delta_payload(context_, prepared, key, base_version_, make);
}

}  // namespace mps::server
