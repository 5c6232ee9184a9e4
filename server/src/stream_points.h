#pragma once
// Levels sent as points: the snapshot's own levels (payloads shared through the cache), or,
// with live band factors, the levels above the anchor synthesized for this stream alone.

#include <cstddef>
#include <memory>
#include <optional>
#include <string>

#include "stream_source.h"

namespace mps::server {

class GroupedDetailsSource;

/// A level as points, ready to encode.
struct PointsLevel {
  int level = 0;
  std::shared_ptr<const PointSet> points;
  wire::PointEncoding encoding;
  bool with_normals = false;
  double ready_ms = 0;
  double synthesis_ms = 0;
  bool own = false;  ///< synthesized for this stream: not cached
};

/// Level `level` of `model`; without normals where they are not wanted and the model has not made
/// them (a positions-only stream never waits for lazily made normals, unless it carries
/// attribute channels).
std::shared_ptr<const PointSet> held_points(const Model& model, int level, bool with_normals,
                                            bool with_attributes = false);

/// `points` (the level's, or a region's part of them: stream_region_source.h) in the plan's
/// points encoding, with the level's settings.
std::string encode_level_points(const StreamPlan& plan, const PointsLevel& level,
                                const PointSet& points);

class PointsSource : public LevelPayloadSource {
 public:
  /// `closed_loop`: the grouped details that start from the last points level, as the client
  /// decodes it (null without grouped details).
  PointsSource(const StreamContext& context, GroupedDetailsSource* closed_loop)
      : context_(context), closed_loop_(closed_loop) {}

  std::optional<LevelPayload> payload(int level) override;
  void sent(const LevelPayload& payload) override;

  /// The level's points and encoding (synthesized first where the stream is live); nothing for a
  /// live level below the start level.
  std::optional<PointsLevel> prepare(int level);
  /// The level's payload in the plan's points encoding.
  LevelPayload encode(const PointsLevel& level);

 private:
  std::shared_ptr<const PointSet> synthesize(int level, double* synthesis_ms);

  const StreamContext& context_;
  GroupedDetailsSource* closed_loop_;
  std::shared_ptr<const PointSet> previous_;  ///< the last level made (live synthesis)
};

}  // namespace mps::server
