#pragma once
// Section 4.2.3 (internal to mps_core): the base point r on the plane H_T of a base triangle, with
// q - r parallel to n(r) (Eqs. 8-14), and its barycentric coordinates.

#include <array>
#include <cstdint>
#include <limits>
#include <vector>

#include "mps/details.h"
#include "mps/mls.h"

namespace mps::detail {

/// r is outside T when a barycentric coordinate is below this (dimensionless; rounding of a point
/// exactly on an edge is not "outside").
constexpr Scalar kOutsideTolerance = 1e-9;

/// The outcome of Section 4.2.3 on one triangle.
struct BasePoint {
  std::array<Index, 3> vertices{0, 0, 0};
  Vec3 r = Vec3::Zero();
  Vec3 normal_r = Vec3::UnitZ();
  Scalar beta1 = 0, beta2 = 0;
  Scalar error2 = std::numeric_limits<Scalar>::infinity();  ///< Eq. 14's left-hand side
  bool converged = false, damped = false, jittered = false;
  bool newton = false;      ///< r comes from the robust solver (Newton on H_T)
  bool degenerate = false;  ///< collinear or coincident vertices: no plane H_T
};

/// r for q (normal n(q)) on the triangle `vertices` of `positions` (the coarser level of
/// `coarse`): Eqs. 11-12 with Case 1's damping and Case 2's jitter (seeded by `seed`), then
/// Newton's method on H_T where they fail.
BasePoint solve_on_triangle(const MlsSurface& coarse, const std::vector<Vec3>& positions,
                            const std::array<Index, 3>& vertices, const Vec3& q,
                            const Vec3& normal_q, std::uint64_t seed, const DetailOptions& options);

}  // namespace mps::detail
