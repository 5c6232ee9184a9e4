#pragma once
// Levels sent as deltas: the points that changed against the level the client holds, from the
// version this stream sent last (plan.deltas, of the same hierarchy); a level of which more than
// half changed goes whole, as points.

#include <cstdint>
#include <optional>

#include "stream_points.h"

namespace mps::server {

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
