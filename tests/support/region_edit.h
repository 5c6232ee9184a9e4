#pragma once
// A region edit of one level for the core tests: the points around one point, about a share of
// the level, lifted along its normal (the service bench's region edit, in core terms).

#include <algorithm>
#include <cstddef>
#include <vector>

#include "mps/editing.h"

namespace mps::test {

/// Level `level` of `model` with the region around point `at` holding about `share` of its points
/// lifted along the normal there by `lift` times the region's radius; the count of points it
/// moved into `moved` (when not null).
inline PointSet lifted_region(const Model& model, int level, std::size_t at, double share,
                              Scalar lift, std::size_t* moved = nullptr) {
  PointSet points = model.level(level);
  const Vec3 center = points.positions[at];
  std::vector<Scalar> d;
  for (const Vec3& p : points.positions) d.push_back((p - center).norm());
  const std::size_t k = std::size_t(share * double(d.size()));
  std::nth_element(d.begin(), d.begin() + std::ptrdiff_t(k), d.end());
  Affine3x4 transform = identity_affine();
  transform.col(3) = lift * d[k] * points.normals[at];
  const std::size_t count =
      transform_region(points, transform, center, d[k], model.hierarchy().normal_k);
  if (moved != nullptr) *moved = count;
  return points;
}

}  // namespace mps::test
