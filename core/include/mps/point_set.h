#pragma once
// A point set: positions plus optional unit normals and per-point attributes (colour, intensity;
// mps/attributes.h), the unit of every level of a hierarchy.

#include <cstddef>
#include <string>
#include <vector>

#include "mps/attributes.h"
#include "mps/types.h"

namespace mps {

struct PointSet {
  std::vector<Vec3> positions;
  /// Empty, or one unit normal per position.
  std::vector<Vec3> normals;
  /// Per-point channels (colour, intensity, ...), each with size() * components values; empty
  /// when the input had none.
  PointAttributes attributes;

  std::size_t size() const { return positions.size(); }
  bool empty() const { return positions.empty(); }
  bool has_normals() const { return !normals.empty(); }
  bool has_attributes() const { return !attributes.empty(); }
};

struct BoundingBox {
  Vec3 min = Vec3::Zero();
  Vec3 max = Vec3::Zero();
  Vec3 extent() const { return max - min; }
  /// Largest side: the unit of every bbox-normalized error in this project.
  Scalar largest_side() const { return extent().maxCoeff(); }
  Vec3 center() const { return Scalar(0.5) * (min + max); }
};

/// Bounding box of the positions; a zero box for an empty set.
BoundingBox bounding_box(const std::vector<Vec3>& positions);

/// Throws InvalidInput unless: at least `min_points` positions; every coordinate finite; normals
/// empty or of the same count, finite and of non-zero length; attributes as validate_attributes.
/// `what` names the set in the message.
void validate_point_set(const PointSet& points, std::size_t min_points,
                        const std::string& what = "point set");

/// Normalizes each normal in place (zero vectors are left untouched, and so are those within a
/// few ulps of unit length: normalizing twice gives the bits of normalizing once).
void normalize_normals(PointSet& points);

/// Root-mean-square and maximum of |a_i - b_i|, divided by `unit` (e.g. a bbox largest side).
struct PointError {
  Scalar rms = 0;
  Scalar max = 0;
};
PointError point_error(const std::vector<Vec3>& a, const std::vector<Vec3>& b, Scalar unit = 1);

}  // namespace mps
