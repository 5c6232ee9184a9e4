#include "mps/point_set.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "mps/error.h"

namespace mps {

BoundingBox bounding_box(const std::vector<Vec3>& positions) {
  BoundingBox box;
  if (positions.empty()) return box;
  box.min = box.max = positions.front();
  for (const Vec3& p : positions) {
    box.min = box.min.cwiseMin(p);
    box.max = box.max.cwiseMax(p);
  }
  return box;
}

void validate_point_set(const PointSet& points, std::size_t min_points, const std::string& what) {
  if (points.size() < min_points) {
    throw InvalidInput(what + " has " + std::to_string(points.size()) + " points; at least " +
                       std::to_string(min_points) + " are needed");
  }
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (!points.positions[i].allFinite()) {
      throw InvalidInput(what + ": point " + std::to_string(i) + " has a non-finite coordinate");
    }
  }
  validate_attributes(points.attributes, points.size(), what);
  if (!points.has_normals()) return;
  if (points.normals.size() != points.size()) {
    throw InvalidInput(what + " has " + std::to_string(points.normals.size()) + " normals for " +
                       std::to_string(points.size()) + " points");
  }
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Vec3& n = points.normals[i];
    if (!n.allFinite()) {
      throw InvalidInput(what + ": normal " + std::to_string(i) + " is not finite");
    }
    if (n.squaredNorm() == 0) {
      throw InvalidInput(what + ": normal " + std::to_string(i) + " has zero length");
    }
  }
}

void normalize_normals(PointSet& points) {
  // Idempotent: a normal within a few ulps of unit length (one this function made) is left as it
  // is. Dividing it again could change its last bits, and a model analysed again from its own
  // finest level (an add or erase) must give the same tile jobs, bit for bit, as the analysis
  // before it (mps/tile_jobs.h).
  constexpr Scalar kUnit = 8 * std::numeric_limits<Scalar>::epsilon();
  for (Vec3& n : points.normals) {
    if (std::abs(n.squaredNorm() - 1) <= kUnit) continue;
    const Scalar len = n.norm();
    if (len > 0) n /= len;
  }
}

PointError point_error(const std::vector<Vec3>& a, const std::vector<Vec3>& b, Scalar unit) {
  if (a.size() != b.size()) {
    throw InvalidInput("point_error: " + std::to_string(a.size()) + " points against " +
                       std::to_string(b.size()));
  }
  if (!(unit > 0) || !std::isfinite(unit)) {
    throw InvalidInput("point_error: the unit must be positive and finite");
  }
  PointError error;
  if (a.empty()) return error;
  Scalar sum = 0;
  for (std::size_t i = 0; i < a.size(); ++i) {
    const Scalar d2 = (a[i] - b[i]).squaredNorm();
    sum += d2;
    error.max = std::max(error.max, d2);
  }
  error.rms = std::sqrt(sum / Scalar(a.size())) / unit;
  error.max = std::sqrt(error.max) / unit;
  return error;
}

}  // namespace mps
