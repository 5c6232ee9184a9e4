#pragma once
// Region streams (StreamLevelsRequest.region, mps.proto StreamRegion): the region checked, each
// level's margin, and the points of a level inside the region. The source that sends them and the
// follower's test are in stream_region_source.h.

#include <cstdint>
#include <limits>
#include <optional>
#include <string>
#include <vector>

#include "mps/editing.h"
#include "mps/v1/mps.pb.h"

namespace mps::server {

/// A half-space: dot(normal, p) + offset >= -margin * |normal|.
struct RegionPlane {
  Vec3 normal = Vec3::Zero();
  Scalar offset = 0;
};

/// A checked StreamRegion.
struct StreamRegion {
  Vec3 min = Vec3::Zero();
  Vec3 max = Vec3::Zero();
  std::vector<RegionPlane> planes;
};

/// Most planes a region may have (a frustum has 6).
inline constexpr int kMaxRegionPlanes = 16;

/// The request's region, checked (InvalidInput: no box, a coordinate not finite, min > max, a
/// zero or non-finite plane normal, too many planes); nothing without one.
std::optional<StreamRegion> checked_region(const v1::StreamLevelsRequest& request);

/// `region` as a request spells it (StreamHeader.details_region).
v1::StreamRegion request_region(const StreamRegion& region);

/// Each level's margin, coarsest first (see StreamRegion in mps.proto): 0 for the finest level,
/// r0 * sqrt(n0 / n_l) for a coarser one. A function of the hierarchy alone, remembered per
/// hierarchy (it reads level 0 once, as checked_detail's spacings do).
std::vector<Scalar> region_margins(const Model& model);

/// Whether `p` is inside `region` grown by `margin`.
bool in_region(const Vec3& p, const StreamRegion& region, Scalar margin);

/// A checked StreamLevelOfDetail, resolved against one model: each level's spacing and the
/// distance from `camera` within which the level is sent (see mps.proto).
struct LevelOfDetail {
  std::vector<Scalar> spacings;  ///< s_l, index = level
  std::vector<Scalar> radii;     ///< +inf: everywhere; 0: nowhere
  Vec3 camera = Vec3::Zero();    ///< the centre of the radii (the origin for a target spacing)
  std::uint64_t point_budget = 0;  ///< 0: none
};

/// The request's level of detail, checked (InvalidInput: both rules or neither, a number out of
/// range); nothing without one.
std::optional<LevelOfDetail> checked_detail(const Model& model,
                                            const v1::StreamLevelsRequest& request);

/// What one level of a region or level-of-detail stream keeps: the points inside the region
/// (when there is one) grown by the level's margin, and within `radius` of `center`.
struct LevelFilter {
  const StreamRegion* region = nullptr;
  Scalar margin = 0;
  Vec3 center = Vec3::Zero();
  Scalar radius = std::numeric_limits<Scalar>::infinity();
  bool keeps(const Vec3& p) const;
  bool keeps_nothing() const { return radius <= 0; }
};

/// The points of `points` that `filter` keeps, in their order, with their normals and
/// attributes.
PointSet points_in_region(const PointSet& points, const LevelFilter& filter);

/// A cached region payload: its point count (kPointCountBytes, little endian), then the encoded
/// level, so that a cache hit needs no pass over the level.
inline constexpr std::size_t kPointCountBytes = 8;
std::string with_point_count(std::uint64_t count, const std::string& payload);
std::uint64_t point_count_of(const std::string& stored);

/// The filter spelled out exactly (doubles in hex), for cache keys.
std::string region_key(const LevelFilter& filter);

}  // namespace mps::server
