// Eq. 15 (Section 5): q on the line (r, n(r)) and on S_{P^{l-1}}, by intersecting the line with
// the plane through a(q_t) normal to n(q_t) until |n(q)^T (q - a(q))| < epsilon h; beyond the
// paper, each step is halved while it does not decrease |g|, and a bracketed root search takes
// over where the steps stall (MlsOptions::intersection_fallback).

#include "line_intersection.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace mps::detail {
namespace {

/// Beyond the paper: the fallback of Eq. 15 where its steps stall (the line nearly tangent to S,
/// or n turning fast along it, as on noisy multi-layered scans): g(t) = n(x)^T (x - a(x)) at
/// x = origin + t d is continuous (see mls.h), so a sign change of g brackets a crossing. The
/// bracket is searched outwards from the best t of the iteration (the crossing nearest it, which
/// is the analysed q: the iteration starts at delta_tilde), by steps that double from the local
/// estimate |g| / |n^T d| up to `reach` h, then narrowed by the Illinois variant of regula falsi
/// until |g| < narrowing_factor epsilon h. `t` and `f` (the frame at t) are updated to the best
/// point found.
bool bracketed_crossing(const TracedSurface& surface, const Vec3& origin, const Vec3& d, Scalar& t,
                        LocalFrame& f, Scalar reach) {
  const MlsOptions& options = surface.options();
  const IntersectionFallback& fallback = options.intersection_fallback;
  const Scalar h0 = f.h;
  if (!(h0 > 0) || !std::isfinite(f.implicit)) return false;
  auto done = [&](const LocalFrame& frame) {
    return std::abs(frame.implicit) <= options.intersection_tolerance * frame.h;
  };
  // The narrowing aims lower than epsilon: here the line is nearly tangent to S, and an error
  // of g moves the crossing by g / |n^T d|.
  auto close = [&](const LocalFrame& frame) {
    return std::abs(frame.implicit) <=
           fallback.narrowing_factor * options.intersection_tolerance * frame.h;
  };
  Scalar a = t, b = t;
  LocalFrame fa = f, fb = f;
  const Scalar slope = std::max(std::abs(f.normal.dot(d)), Scalar(1e-3));
  Scalar step = std::clamp(2 * std::abs(f.implicit) / slope, Scalar(1e-12) * h0, reach * h0);
  bool bracketed = false;
  for (int e = 0; e < fallback.max_expansions && step <= reach * h0 && !bracketed; ++e, step *= 2) {
    for (const Scalar sign : {Scalar(1), Scalar(-1)}) {
      const Scalar u = t + sign * step;
      const LocalFrame fu = surface.frame(origin + u * d);
      if (!std::isfinite(fu.implicit)) continue;
      if (done(fu)) {
        t = u;
        f = fu;
        return true;
      }
      if ((fu.implicit > 0) != (f.implicit > 0)) {
        b = u;
        fb = fu;
        bracketed = true;
        break;
      }
    }
  }
  if (!bracketed) return false;
  // Illinois: regula falsi, halving the weight of an end that is kept twice in a row.
  Scalar ga = fa.implicit, gb = fb.implicit;
  int kept = 0;
  for (int it = 0; it < fallback.max_narrowing; ++it) {
    Scalar c = (a * gb - b * ga) / (gb - ga);
    if (!std::isfinite(c) || c <= std::min(a, b) || c >= std::max(a, b)) c = (a + b) / 2;
    const LocalFrame fc = surface.frame(origin + c * d);
    if (!std::isfinite(fc.implicit)) return false;
    if (close(fc)) {
      t = c;
      f = fc;
      return true;
    }
    if ((fc.implicit > 0) == (gb > 0)) {
      b = c;
      gb = fc.implicit;
      fb = fc;
      if (kept == -1) ga *= 0.5;
      kept = -1;
    } else {
      a = c;
      ga = fc.implicit;
      fa = fc;
      if (kept == 1) gb *= 0.5;
      kept = 1;
    }
    if (std::abs(b - a) <= std::numeric_limits<Scalar>::epsilon() * (std::abs(a) + std::abs(b))) {
      break;
    }
  }
  // Out of iterations or a bracket at the resolution of t: the better end.
  if (std::abs(fa.implicit) <= std::abs(fb.implicit)) {
    t = a;
    f = fa;
  } else {
    t = b;
    f = fb;
  }
  return done(f);
}

}  // namespace

IntersectionResult intersect_line(const TracedSurface& surface, const Vec3& origin, const Vec3& d,
                                  Scalar t0) {
  const MlsOptions& options = surface.options();
  const IntersectionFallback& fallback = options.intersection_fallback;
  // The paper's iteration takes every step whole; the fallback halves a step that does not
  // decrease |g|: where the line is nearly tangent to S, or n turns quickly along it, the bare
  // iteration walks off to another crossing even when it starts on S.
  const int halvings = fallback.enabled ? std::max(1, fallback.max_step_halvings) : 1;
  IntersectionResult out;
  Scalar t = t0;
  Vec3 x = origin + t * d;
  LocalFrame f = surface.frame(x);
  Scalar g = std::abs(f.implicit);
  for (int it = 0; it < options.max_intersection_iterations; ++it) {
    if (g <= options.intersection_tolerance * f.h) {
      out.converged = true;
      break;
    }
    const Scalar denominator = f.normal.dot(d);
    if (!(std::abs(denominator) > fallback.min_slope)) break;  // line parallel to the plane
    Scalar step = -f.implicit / denominator;
    bool improved = false;
    for (int halving = 0; halving < halvings && !improved; ++halving, step *= 0.5) {
      const Vec3 y = origin + (t + step) * d;
      const LocalFrame fy = surface.frame(y);
      if (!fallback.enabled || std::abs(fy.implicit) < g) {
        t += step;
        x = y;
        f = fy;
        g = std::abs(fy.implicit);
        improved = true;
      }
    }
    out.iterations = it + 1;
    if (!improved) break;
  }
  if (!out.converged && fallback.enabled) {
    // A crossing within near_reach h first, then one up to far_reach h away (a deformed coarse
    // level moves it). The far reach at once walked to other sheets on the full happy-1m
    // (errors up to 1e-3 of the bbox). Analysis synthesizes every detail with this very code and
    // corrects what it misses, so this only matters for the quality of deformed levels.
    const Scalar t_best = t;
    const LocalFrame f_best = f;
    out.converged = bracketed_crossing(surface, origin, d, t, f, fallback.near_reach);
    if (!out.converged) {
      t = t_best;
      f = f_best;
      out.converged = bracketed_crossing(surface, origin, d, t, f, fallback.far_reach);
    }
    x = origin + t * d;
  }
  out.point = x;
  out.normal = f.normal;
  out.t = t;
  return out;
}

}  // namespace mps::detail
