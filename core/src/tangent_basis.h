#pragma once
// An orthonormal basis (u, v) of the plane normal to a unit vector n, with (u, v, n)
// right-handed. A fixed function of n, so every decision made in that plane (angles around a
// point, jitter directions, search steps) is a deterministic function of n. Internal to mps_core.

#include <cmath>

#include "mps/types.h"

namespace mps::detail {

inline void tangent_basis(const Vec3& n, Vec3& u, Vec3& v) {
  const Vec3 axis = std::abs(n.x()) < Scalar(0.9) ? Vec3::UnitX() : Vec3::UnitY();
  u = (axis - axis.dot(n) * n).normalized();
  v = n.cross(u);
}

}  // namespace mps::detail
