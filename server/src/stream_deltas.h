#pragma once
// Levels sent as deltas: the points that changed against the level the client holds, from the
// version this stream sent last (plan.deltas, of the same hierarchy); a level of which more than
// half changed goes whole, as points. A region follower's levels (stream_region_source.h) go the
// same way, compared over the region's part of each level.

#include <cstdint>
#include <functional>
#include <optional>
#include <string>

#include "mps/wire/delta.h"
#include "stream_points.h"

namespace mps::server {

/// One level's change as a follower receives it: the changed points, and how many points the
/// level has now (the delta's points are at most half of them, or the level goes whole).
struct LevelDelta {
  wire::PointDelta delta;
  std::size_t level_points = 0;
};

/// The delta payload of `prepared` against version `base_version`, which the client holds:
/// `make` computes the change (or nothing, when the level as sent cannot be compared point by
/// point, e.g. a region's part of it that gained or lost points), once per `key` in the payload
/// cache. Nothing when the level goes whole: `make` gave nothing or more than half changed.
std::optional<LevelPayload> delta_payload(const StreamContext& context,
                                          const PointsLevel& prepared, const std::string& key,
                                          std::uint64_t base_version,
                                          const std::function<std::optional<LevelDelta>()>& make);

class DeltaSource : public LevelPayloadSource {
 public:
  /// `before` is the model the client holds, of version `base_version`.
  DeltaSource(const StreamContext& context, PointsSource& points, const Model& before,
              std::uint64_t base_version)
      : context_(context), points_(points), before_(before), base_version_(base_version) {}

  std::optional<LevelPayload> payload(int level) override;

 private:
  const StreamContext& context_;
  PointsSource& points_;
  const Model& before_;
  std::uint64_t base_version_;
};

}  // namespace mps::server
