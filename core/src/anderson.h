#pragma once
// Anderson acceleration over one previous iterate (the secant step of a fixed-point iteration
// x = F(x)), shared by Psi (mls.cpp, as the fallback of its two-iterate step) and Eq. 11
// (details.cpp).

#include <cmath>

#include "mps/types.h"

namespace mps::detail {

/// Bound on an Anderson weight: beyond it the residuals are too nearly parallel for the linear
/// model of the residual to be trusted.
constexpr Scalar kMaxAndersonWeight = 4;

/// From F(x_i) = `mapped` with residual F(x_i) - x_i, and the previous iterate's map and residual:
/// x_{i+1} = F(x_i) - theta (F(x_i) - F(x_{i-1})), theta minimizing the linearized residual.
/// False (and `out` untouched) when that step is no step (theta = 0, equal residuals) or is not to
/// be trusted (theta not finite or beyond kMaxAndersonWeight, a non-finite result).
inline bool secant_step(const Vec3& mapped, const Vec3& residual, const Vec3& previous_mapped,
                        const Vec3& previous_residual, Vec3& out) {
  const Vec3 change = residual - previous_residual;
  const Scalar denominator = change.squaredNorm();
  if (!(denominator > 0)) return false;
  const Scalar theta = residual.dot(change) / denominator;
  if (!std::isfinite(theta) || theta == 0 || !(std::abs(theta) <= kMaxAndersonWeight)) {
    return false;
  }
  const Vec3 candidate = mapped - theta * (mapped - previous_mapped);
  if (!candidate.allFinite()) return false;
  out = candidate;
  return true;
}

}  // namespace mps::detail
