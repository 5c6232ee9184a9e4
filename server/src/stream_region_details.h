#pragma once
// Details mode over a region (mps.proto StreamRegion): the region's closure, level by level, and
// the source that sends the points level and the detail levels cut to it.

#include <cstdint>
#include <optional>
#include <vector>

#include "stream_points.h"
#include "stream_region.h"
#include "stream_source.h"

namespace mps::server {

class PointsSource;

/// The points of levels first..target a details region stream sends (mps.proto StreamRegion):
/// kept[l - first], ascending indices of level l.
struct RegionClosure {
  int first = 0;
  std::vector<std::vector<Index>> kept;
  const std::vector<Index>& level(int l) const { return kept[std::size_t(l - first)]; }
};

/// The closure of `region` over `model`'s levels first..target (levels above first synthesized:
/// first at or above the anchor).
RegionClosure region_closure(const Model& model, const StreamRegion& region, int first,
                             int target);

/// What a client of the whole quantized ordered details stream of `plan` makes of levels
/// first..target (first = plan.last_points_level), as a model whose level 0 is `first_level`
/// (the points level as that client decodes it) and whose level i is level first + i
/// synthesized from the details as they decode: its reach balls are those of the client's
/// synthesis. A synthesis of those levels.
Model quantized_client_model(const Model& model, const StreamPlan& plan,
                             const DetailsBudget& budget, PointSet first_level);

/// The details of `details` whose points are `kept` (ascending), with triangle indices into
/// `coarse_kept` (ascending, holding every vertex they name) and corrections into `kept`:
/// positions in those lists. Throws std::logic_error on a vertex outside `coarse_kept`.
DetailLevel details_subset(const DetailLevel& details, const std::vector<Index>& kept,
                           const std::vector<Index>& coarse_kept);

/// Whether version `next` changes what the closure levels of a details region stream of `plan`
/// make at the client (its follower's test, mps.proto StreamRegion): always for a quantized
/// stream (its steps and Draco box are the whole levels') and for another anchor; else when the
/// closures differ, or a point of one, at some level first..target, has another position or
/// normal. Same hierarchy (the caller checks): the details are the same.
bool reaches_region_details(const Model& last, const Model& next, const StreamPlan& plan);

/// The levels of a details region stream: the last points level and the detail levels, each cut
/// to the closure (computed on the first payload the cache lacks: of the stored levels when
/// lossless, of the quantized client's otherwise), cached under the region's key.
class RegionDetailsSource : public LevelPayloadSource {
 public:
  RegionDetailsSource(const StreamContext& context, PointsSource& points)
      : context_(context), points_(points) {}
  std::optional<LevelPayload> payload(int level) override;

 private:
  const RegionClosure& closure(const PointsLevel& prepared);
  const PointSet& quantized_first_level(const PointsLevel& prepared);
  std::optional<LevelPayload> points_payload(int level);
  LevelPayload details_payload(int level);

  const StreamContext& context_;
  PointsSource& points_;
  std::optional<PointsLevel> prepared_;  ///< the points level's, for the details' closure
  std::optional<RegionClosure> closure_;
  std::optional<PointSet> quantized_first_;  ///< the whole points level as the client decodes it
};

}  // namespace mps::server
