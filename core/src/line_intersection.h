#pragma once
// Eq. 15, the intersection of a line with S_P, once for every caller: MlsSurface::intersect_line
// and synthesis (synthesis.cpp, and through it analysis, which synthesizes every detail it
// stores). Internal to mps_core.

#include <cmath>

#include "mps/mls.h"

namespace mps::detail {

/// The surface as one computation reads it. Every frame goes through here; with a non-null
/// `extent` it also widens *extent to the radius about `origin` of a ball holding every
/// k-neighbourhood read so far (|x - origin| + the k-th neighbour's distance at x): the points of
/// the set that the computation depends on, for incremental synthesis. NaN propagates.
class TracedSurface {
 public:
  TracedSurface(const MlsSurface& surface, const Vec3& origin, Scalar* extent)
      : surface_(surface), origin_(origin), extent_(extent) {}
  LocalFrame frame(const Vec3& x) const {
    const LocalFrame f = surface_.frame(x);
    if (extent_ != nullptr) {
      const Scalar e = (x - origin_).norm() + f.radius;
      if (!(e <= *extent_)) *extent_ = e;
    }
    return f;
  }
  const MlsOptions& options() const { return surface_.options(); }

 private:
  const MlsSurface& surface_;
  Vec3 origin_;
  Scalar* extent_;
};

/// Eq. 15 on the line {origin + t d} (d unit) from t = t0, stopping as the paper says when
/// |n(q)^T (q - a(q))| < epsilon h (MlsOptions::intersection_tolerance), with
/// MlsOptions::intersection_fallback where the iteration stalls. point, normal (n(q)), t,
/// iterations (Eq. 15 steps) and converged of the result are filled.
IntersectionResult intersect_line(const TracedSurface& surface, const Vec3& origin, const Vec3& d,
                                  Scalar t0);

}  // namespace mps::detail
