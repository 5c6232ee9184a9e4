#pragma once
// Scalar and Eigen aliases shared by every module of mps_core.

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <vector>

namespace mps {

/// Geometry is computed in double precision throughout: exact reconstruction (RMS <= 1e-6 of the
/// bounding box) leaves no room for float round-off accumulated across levels.
using Scalar = double;
using Vec3 = Eigen::Matrix<Scalar, 3, 1>;
using Mat3 = Eigen::Matrix<Scalar, 3, 3>;
/// Row-major 3x4 affine map [A | t]: x' = A x + t.
using Affine3x4 = Eigen::Matrix<Scalar, 3, 4>;

/// Index of a point inside one level.
using Index = std::uint32_t;

/// Storage type of the per-detail scalars (barycentric coordinates and displacements). Float keeps
/// the structure small; its 2^-24 relative precision stays far below the 1e-6 reconstruction bar.
using DetailScalar = float;

/// Identity as an Affine3x4.
inline Affine3x4 identity_affine() {
  Affine3x4 m = Affine3x4::Zero();
  m.leftCols<3>().setIdentity();
  return m;
}

}  // namespace mps
