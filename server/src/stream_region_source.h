#pragma once
// The payload source of region streams, and whether a new version reaches a follower's region
// (mps.proto StreamRegion).

#include <cstdint>
#include <optional>

#include "stream_region.h"
#include "stream_source.h"

namespace mps::server {

class PointsSource;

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
class RegionPointsSource : public LevelPayloadSource {
 public:
  RegionPointsSource(const StreamContext& context, PointsSource& points)
      : context_(context), points_(points) {}
  std::optional<LevelPayload> payload(int level) override;

 private:
  const StreamContext& context_;
  PointsSource& points_;
  std::uint64_t sent_points_ = 0;  ///< StreamLevelOfDetail.point_budget
  bool over_budget_ = false;
};

}  // namespace mps::server
