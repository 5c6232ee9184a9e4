#pragma once
// The payload source of region streams, and whether a new version reaches a follower's region
// (mps.proto StreamRegion).

#include <cstdint>
#include <optional>

#include "stream_region.h"
#include "stream_source.h"

namespace mps::server {

class PointsSource;
struct PointsLevel;

/// Whether version `next` changes what a region stream of `plan` sends (see StreamRegion in
/// mps.proto): a point of a streamed level that moved (or whose normal changed, when the stream
/// carries normals) and lies inside the region, with its level's margin, before or after. Always
/// true when `next` is another hierarchy (analysed again). In details mode the levels from the
/// last points level on are compared over the region's closure (reaches_region_details).
bool reaches_region(const Model& last, const Model& next, const StreamPlan& plan);

/// What the plan's region and level of detail keep of `level`.
LevelFilter level_filter(const StreamPlan& plan, int level);

/// Levels sent as points, cut to the plan's region and level of detail: each level as PointsSource prepares it
/// (live synthesis included), its points inside the region encoded like a whole level's. The
/// payloads of the snapshot's levels are cached under the region's key (with the point count in
/// front of the bytes, so a hit needs no pass over the level).
/// With `before` (a follower that accepts deltas, plan.deltas: a region without a level of
/// detail), a level goes as a delta against the region's part of `before`'s level, which the
/// client holds, when both parts have as many points (point i of one against point i of the
/// other: applied, the client's level is the fresh region's, bit for bit); else whole.
class RegionPointsSource : public LevelPayloadSource {
 public:
  RegionPointsSource(const StreamContext& context, PointsSource& points,
                     const Model* before = nullptr, std::uint64_t base_version = 0)
      : context_(context), points_(points), before_(before), base_version_(base_version) {}
  std::optional<LevelPayload> payload(int level) override;

 private:
  std::optional<LevelPayload> delta(const PointsLevel& prepared, const LevelFilter& filter,
                                    const std::string& key);

  const StreamContext& context_;
  PointsSource& points_;
  const Model* before_;
  std::uint64_t base_version_;
  std::uint64_t sent_points_ = 0;  ///< StreamLevelOfDetail.point_budget
  bool over_budget_ = false;
};

}  // namespace mps::server
