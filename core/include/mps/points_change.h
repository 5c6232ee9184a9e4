#pragma once
// Adding a scan to, and erasing a region from, a finest level (issue 27): the point-set side of
// AddPoints and ErasePoints. The server analyses the result again into a new version.

#include <cstddef>
#include <string>

#include "mps/point_set.h"

namespace mps {

/// A region of space to erase: an axis-aligned box or a sphere. A point on its boundary is inside.
struct EraseRegion {
  enum class Shape { kBox, kSphere };
  Shape shape = Shape::kBox;
  BoundingBox box;  ///< kBox
  Vec3 center = Vec3::Zero();  ///< kSphere
  Scalar radius = 0;           ///< kSphere
  bool contains(const Vec3& p) const;
};

/// Throws InvalidInput (naming `what`) unless the region is finite and not empty: a box with
/// min <= max on every axis, a sphere with radius > 0.
void check_erase_region(const EraseRegion& region, const std::string& what);

/// `points` without those inside `region`, in their order, with their normals and attributes.
/// `removed` gets how many went.
PointSet erase_points(const PointSet& points, const EraseRegion& region, std::size_t* removed);

/// Throws InvalidInput unless `scan` carries the same attribute channels as `model` (names,
/// storage types and components, in order): a scan with other attributes cannot join the level.
void check_same_attributes(const PointSet& model, const PointSet& scan);

/// `points` followed by `scan` (check_same_attributes first). The normals are kept when both
/// have them; otherwise the result has none (the analysis then estimates every normal).
PointSet add_points(const PointSet& points, const PointSet& scan);

/// Points of `scan` outside `box` (a scan beside the model rather than over it).
std::size_t points_outside(const PointSet& scan, const BoundingBox& box);

}  // namespace mps
