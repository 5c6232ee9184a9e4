#include "mps/details.h"

#include <omp.h>
#include <Eigen/Geometry>
#include <Eigen/LU>

#include <algorithm>
#include <cmath>
#include <initializer_list>
#include <limits>

#include "anderson.h"
#include "base_triangle.h"
#include "spatial_order.h"
#include "tangent_basis.h"
#include "mps/error.h"

// Detail extraction, Section 4.2: for each fine point p,
//   q = Psi(p) on S_{P^{l-1}} and delta = n(q)^T (p - q)             (Section 4.2.1)
//   T = three points of P^{l-1} around q                              (Section 4.2.2)
//   r on T's plane with q - r parallel to n(r)                        (Eqs. 8-14)
//   d = (t0, t1, t2, beta1, beta2, delta [, delta_tilde])             (Eq. 6)
// Every point is independent: the loop is parallel and its result does not depend on the thread
// count (the jitter of Case 2 is seeded by the point's index).
//
// Beyond the paper, for exact reconstruction on noisy, multi-layered or creased scans, where the
// normals of the coarse MLS surface turn by a radian within a fraction of h (each counted in
// DetailOutcomeCounts):
//  - Psi that does not converge gets a damped iteration, then Newton's method and continuations
//    on the same fixed-point equation (ProjectionSolver): p - q stays parallel to n(q).
//  - Eqs. 8-9 that Eqs. 11-12 cannot solve get Newton's method on H_T (PlaneSolver).
//  - Where no r exists on the selected T at all (the curve of points whose normal line passes
//    through q ends before it reaches H_T), triangles whose plane passes near q
//    (detail::alternative_triangles).
// None of this runs for the points the paper's iterations handle.

namespace mps {

std::size_t DetailLevel::bytes() const {
  return triangles.size() * sizeof(std::array<Index, 3>) +
         (beta1.size() + beta2.size() + delta.size() + delta_tilde.size()) * sizeof(DetailScalar);
}

namespace {

/// A line whose direction makes an angle above ~87 degrees with n_T gives no usable intersection
/// with H_T (Eqs. 10-13 divide by n_T^T n).
constexpr Scalar kMinDirectionCosine = 0.05;
/// r is outside T when a barycentric coordinate is below this (dimensionless; rounding of a point
/// exactly on an edge is not "outside").
constexpr Scalar kOutsideTolerance = 1e-9;
/// Relative area under which T has no usable plane (collinear or coincident vertices).
constexpr Scalar kDegenerateArea = 1e-12;
/// The searches for triangles tried after the selected one when no r is found on it, in order:
/// planes near q among its 16 nearest points within 60 degrees of n(q), then among its 32
/// nearest within 75 degrees (see detail::alternative_triangles).
constexpr detail::AlternativeOptions kAlternativeSearches[] = {{16, 8, 0.5}, {32, 8, 0.25}};

std::uint64_t splitmix64(std::uint64_t x) {
  x += 0x9e3779b97f4a7c15ULL;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ULL;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebULL;
  return x ^ (x >> 31);
}

/// Uniform in [-1, 1) from a counter-based generator.
Scalar unit_random(std::uint64_t& state) {
  state = splitmix64(state);
  return Scalar(state >> 11) * (Scalar(2) / Scalar(1ULL << 53)) - 1;
}

struct PlaneOfT {
  Vec3 origin;  ///< p_t0
  Vec3 normal;  ///< n_T, unit, oriented like n(q)
};

/// Eq. 10's left-hand side: the intersection of the line through q with direction d and H_T.
/// False when d is almost parallel to H_T.
bool line_on_plane(const Vec3& q, const Vec3& d, const PlaneOfT& plane, Vec3& r) {
  const Scalar denominator = plane.normal.dot(d);
  if (!(std::abs(denominator) >= kMinDirectionCosine)) return false;
  r = q - (plane.normal.dot(q - plane.origin) / denominator) * d;
  return r.allFinite();
}

struct Iterate {
  Vec3 r = Vec3::Zero();
  Vec3 normal = Vec3::UnitZ();                              ///< n(r)
  Scalar error2 = std::numeric_limits<Scalar>::infinity();  ///< Eq. 14's left-hand side
};

struct NonOrthogonalResult {
  Iterate best;
  Scalar tolerance2 = 0;  ///< Eq. 14's epsilon^2 (epsilon relative to h at the first iterate)
  bool converged = false;
  bool damped = false;
  bool jittered = false;
};

/// The non-orthogonal projection of q on H_T (Section 4.2.3). The main step is Eq. 11; when it
/// does not decrease the error (Case 1) the direction is damped towards (q - r)/|q - r| by
/// bisection (Eq. 12, repeated), and when the iterations run out (Case 2) r is jittered on H_T and
/// the iteration starts anew. Eq. 11 rather than Eq. 12 is the main step because the damped map
/// only halves the distance to the solution per step, while Eq. 11 contracts by about
/// |q - r| |dn/dr|, a small number on a smooth coarse surface: 3-5 steps reach 1e-12 h.
NonOrthogonalResult non_orthogonal_projection(const MlsSurface& surface, const Vec3& q,
                                              const Vec3& normal_q, const PlaneOfT& plane,
                                              Scalar jitter_length, std::uint64_t seed,
                                              const DetailOptions& options) {
  NonOrthogonalResult result;
  Scalar tolerance2 = 0;
  auto evaluate = [&](const Vec3& r) {
    Iterate it;
    it.r = r;
    const LocalFrame frame = surface.frame(r);
    it.normal = frame.normal;
    // Eq. 14 as |(q - r) x n(r)|^2: the same quantity without the cancellation of the difference
    // of two squares, which would floor the error at 1e-8 |q - r|.
    it.error2 = (q - r).cross(it.normal).squaredNorm();
    if (!std::isfinite(it.error2)) it.error2 = std::numeric_limits<Scalar>::infinity();
    if (tolerance2 == 0) {
      const Scalar t = options.tolerance * frame.h;
      tolerance2 = t * t;
    }
    return it;
  };
  auto keep_best = [&](const Iterate& it) {
    if (it.error2 < result.best.error2) result.best = it;
  };

  // Eq. 13: start where the line (q, n(q)) meets H_T; the orthogonal projection on H_T if n(q)
  // is nearly parallel to the plane (it is not when T was chosen well).
  Vec3 r0;
  if (!line_on_plane(q, normal_q, plane, r0)) {
    r0 = q - plane.normal.dot(q - plane.origin) * plane.normal;
  }
  Iterate current = evaluate(r0);
  keep_best(current);

  std::uint64_t state = splitmix64(seed);
  for (int restart = 0;; ++restart) {
    // The previous iterate and its Eq. 11 image, for the accelerated step below.
    bool have_previous = false;
    Vec3 previous_r = Vec3::Zero(), previous_image = Vec3::Zero();
    for (int iteration = 0; iteration < options.max_iterations; ++iteration) {
      if (current.error2 <= tolerance2) break;
      Vec3 r_next;
      Iterate next;
      bool improved = false;
      const bool mapped = line_on_plane(q, current.normal, plane, r_next);  // Eq. 11
      if (mapped && have_previous && options.accelerate) {
        // Anderson acceleration over one previous iterate (the secant step of the fixed point
        // r = G(r) along the last two images, all on H_T): the same fixed point in fewer
        // evaluations where Eq. 11 contracts slowly; kept only if it lowers the error, like any
        // step here.
        Vec3 r_accelerated;
        if (detail::secant_step(r_next, r_next - current.r, previous_image,
                                previous_image - previous_r, r_accelerated)) {
          const Iterate accelerated = evaluate(r_accelerated);
          if (accelerated.error2 < current.error2) {
            next = accelerated;
            improved = true;
          }
        }
      }
      if (mapped) {
        have_previous = true;
        previous_r = current.r;
        previous_image = r_next;
      }
      if (mapped && !improved) {
        next = evaluate(r_next);
        improved = next.error2 < current.error2;
      }
      if (!improved) {
        have_previous = false;
        // Case 1: backtrack along the bisecting direction (Eq. 12), again and again.
        result.damped = true;
        Vec3 towards_q = q - current.r;
        const Scalar length = towards_q.norm();
        if (!(length > 0)) break;  // r == q: q lies on H_T and error2 is 0
        towards_q /= length;
        Vec3 direction =
            towards_q.dot(current.normal) >= 0 ? current.normal : Vec3(-current.normal);
        for (int b = 0; b < options.max_backtracks && !improved; ++b) {
          direction = (towards_q + direction).normalized();
          if (!line_on_plane(q, direction, plane, r_next)) continue;
          next = evaluate(r_next);
          improved = next.error2 < current.error2;
        }
      }
      if (!improved) break;  // Case 1 exhausted: go on as Case 2
      current = next;
      keep_best(current);
    }
    if (result.best.error2 <= tolerance2 || restart >= options.max_jitters) break;
    // Case 2: jitter the best iterate on H_T and start anew.
    result.jittered = true;
    Vec3 t1, t2;
    detail::tangent_basis(plane.normal, t1, t2);
    const Scalar a = unit_random(state);
    const Scalar b = unit_random(state);
    current = evaluate(result.best.r + jitter_length * (a * t1 + b * t2));
    keep_best(current);
  }
  result.tolerance2 = tolerance2;
  result.converged = result.best.error2 <= tolerance2;
  return result;
}

/// Beyond the paper: Newton's method for Eqs. 8-9 on H_T, for the points where the fixed-point
/// iteration of Eqs. 11-12 fails (noisy, multi-layered or creased coarse surfaces, where
/// |q - r| |dn/dr| > 1 and Eq. 11 diverges or cycles, and neither damping nor jitter helps).
///
/// In coordinates s of H_T, r(s) = f + s1 e1 + s2 e2 with f the foot of q on H_T and (e1, e2) a
/// basis of H_T. The line (q, n(r)) meets H_T at c(s) = -(h_q / n_T^T n(r)) (e1^T n, e2^T n),
/// h_q = n_T^T (q - p_t0) being the height of q, and Eq. 8 holds where R(s) = c(s) - s vanishes
/// (Eq. 11 is the iteration s <- c(s)). Newton on R uses a forward-difference Jacobian (two more
/// evaluations of n, cheap with MlsSurface's neighbour cache) and a backtracking line search on
/// |R|: it converges quadratically near a root whatever the contraction factor of Eq. 11.
class PlaneSolver {
 public:
  using Vec2 = Eigen::Matrix<Scalar, 2, 1>;

  PlaneSolver(const MlsSurface& surface, const Vec3& q, const PlaneOfT& plane)
      : surface_(surface), q_(q), normal_t_(plane.normal) {
    detail::tangent_basis(normal_t_, e1_, e2_);
    height_ = normal_t_.dot(q - plane.origin);
    foot_ = q - height_ * normal_t_;
  }

  struct Point {
    Vec2 s = Vec2::Zero();
    Vec2 residual = Vec2::Zero();  ///< R(s)
    Iterate iterate;               ///< r(s), n(r), Eq. 14's error
    Scalar h = 0;                  ///< kernel width at r
    bool valid = false;            ///< n(r) crosses H_T (as line_on_plane() requires)
  };

  Point evaluate(const Vec2& s) const {
    Point out;
    out.s = s;
    const Vec3 r = foot_ + s.x() * e1_ + s.y() * e2_;
    const LocalFrame frame = surface_.frame(r);
    const Vec3& n = frame.normal;
    out.h = frame.h;
    out.iterate.r = r;
    out.iterate.normal = n;
    out.iterate.error2 = (q_ - r).cross(n).squaredNorm();
    const Scalar denominator = n.dot(normal_t_);
    out.valid = r.allFinite() && n.allFinite() && std::isfinite(out.iterate.error2) &&
                std::abs(denominator) >= kMinDirectionCosine;
    if (!out.valid) {
      out.iterate.error2 = std::numeric_limits<Scalar>::infinity();
      return out;
    }
    const Scalar scale = -height_ / denominator;
    out.residual = Vec2(scale * n.dot(e1_), scale * n.dot(e2_)) - s;
    return out;
  }

  /// Coordinates of a point of H_T.
  Vec2 coordinates(const Vec3& r) const { return {(r - foot_).dot(e1_), (r - foot_).dot(e2_)}; }

  /// Newton from `x` (valid) until error2 <= tolerance2; `x` ends at the last accepted point.
  /// False when the line search finds no decrease of |R| or the iterations run out.
  bool newton(Point& x, Scalar tolerance2) const {
    const Scalar h0 = x.h;
    for (int it = 0; it < kIterations; ++it) {
      if (x.iterate.error2 <= tolerance2) return true;
      // Forward differences at a step small against h (n varies on the scale of h) and large
      // against the round-off of the coordinates.
      const Scalar step = kJacobianStep * x.h + kJacobianFloor * x.iterate.r.norm();
      Eigen::Matrix<Scalar, 2, 2> jacobian;
      bool ok = step > 0;
      for (int c = 0; c < 2 && ok; ++c) {
        Vec2 s = x.s;
        s(c) += step;
        const Point y = evaluate(s);
        ok = y.valid;
        jacobian.col(c) = (y.residual - x.residual) / step;
      }
      Vec2 direction = x.residual;  // the Eq. 11 step, if the Jacobian is unusable
      const Scalar det = jacobian.determinant();
      if (ok && std::isfinite(det) && std::abs(det) > 1e-12 * jacobian.squaredNorm()) {
        direction = jacobian.partialPivLu().solve(-x.residual);
      }
      if (!direction.allFinite()) return false;
      // At most kMaxStep h per step, so that one poor Jacobian cannot throw r far off.
      const Scalar length = direction.norm();
      Scalar t = length > kMaxStep * x.h ? kMaxStep * x.h / length : Scalar(1);
      const Scalar r2 = x.residual.squaredNorm();
      bool improved = false;
      for (int b = 0; b < kMaxBacktracks && !improved; ++b, t *= 0.5) {
        const Vec2 s = x.s + t * direction;
        if (!(s.norm() <= std::max(kReach * h0, x.s.norm()))) continue;  // never farther out
        const Point y = evaluate(s);
        if (y.valid && (y.residual.squaredNorm() < r2 || y.iterate.error2 <= tolerance2)) {
          x = y;
          improved = true;
        }
      }
      if (!improved) return false;
    }
    return x.iterate.error2 <= tolerance2;
  }

 private:
  static constexpr Scalar kJacobianStep = 1e-7;    ///< relative to h
  static constexpr Scalar kJacobianFloor = 1e-11;  ///< relative to |r|
  static constexpr Scalar kMaxStep = 4;            ///< relative to h
  static constexpr int kMaxBacktracks = 12;
  static constexpr int kIterations = 16;
  /// r does not leave this many h (at the start) from the foot of q: a root farther away belongs
  /// to another part of the surface, and a plane nearer q (alternative_triangles) does better.
  static constexpr Scalar kReach = 2;

  const MlsSurface& surface_;
  Vec3 q_;
  Vec3 normal_t_, e1_, e2_, foot_;
  Scalar height_ = 0;
};

/// Newton from the best iterate of Eqs. 11-12 (PlaneSolver). Replaces `result.best` when it does
/// better; true when it met the tolerance.
bool newton_on_plane(const MlsSurface& surface, const Vec3& q, const PlaneOfT& plane,
                     NonOrthogonalResult& result) {
  const PlaneSolver solver(surface, q, plane);
  PlaneSolver::Point x = solver.evaluate(solver.coordinates(result.best.r));
  const bool converged = x.valid && solver.newton(x, result.tolerance2);
  if (x.valid && x.iterate.error2 < result.best.error2) result.best = x.iterate;
  return converged;
}

/// Psi with damping, for the points where the plain fixed-point iteration of the almost-orthogonal
/// projection (x <- p - n(x)^T (p - a(x)) n(x)) oscillates (far from S, or where n(x) turns fast):
/// x <- x + w (F(x) - x), with w halved whenever |F(x) - x| grows. Its fixed point is the same q,
/// with p - q parallel to n(q), so reconstruction stays exact. False if it does not converge.
bool damped_projection(const MlsSurface& surface, const Vec3& p, Vec3& q, Vec3& normal_q,
                       int max_iterations, Scalar tolerance) {
  Vec3 x = q.allFinite() ? q : p;
  Scalar weight = 0.5;
  Scalar previous = std::numeric_limits<Scalar>::infinity();
  for (int it = 0; it < max_iterations; ++it) {
    const LocalFrame f = surface.frame(x);
    const Vec3 target = p - f.normal.dot(p - f.centroid) * f.normal;
    const Scalar step = (target - x).norm();
    if (!std::isfinite(step)) return false;
    if (step <= tolerance * f.h) {
      q = target;
      normal_q = surface.frame(q).normal;
      return true;
    }
    if (step > previous) weight = std::max(weight * 0.5, 1.0 / 64);
    previous = step;
    x += weight * (target - x);
  }
  return false;
}

/// Beyond the paper: the last resort of Psi, for the few points where neither the plain nor the
/// damped fixed-point iteration converges (a noisy coarse surface whose normals turn faster than
/// 1/|p - q|). The almost-orthogonal projection's q is the root of
///   G_p(x) = x - F_p(x),  F_p(x) = p - n(x)^T (p - a(x)) n(x),
/// and q = F_p(x) there lies on S_P with p - q parallel to n(q) (p = q + delta n(q) exactly).
/// Newton's method on G_p with a forward-difference Jacobian (three more frames per step) and a
/// backtracking line search on |G_p|, from the last iterate and from p; then a continuation from
/// p's foot q0 on S_P (its plane iteration), where x = q0 solves G_{q0}, along
/// p_lambda = q0 + lambda (p - q0) to lambda = 1, Newton correcting each step; then Newton from
/// the feet of p's nearest points of P (the solution nearest p); then from the feet of points
/// around p; then continuations from the feet of p's nearest points.
/// The compass search of ProjectionSolver::nearest_normal_line_foot: at most this many steps,
/// down to this fraction of h.
constexpr int kFootSearchSteps = 400;
constexpr Scalar kFootSearchFloor = 1e-7;
/// The grid of seeds of ProjectionSolver::nearest_normal_line_foot: (2 n + 1)^3 points, this far
/// apart (relative to h at p), around p.
constexpr int kFootGridSteps = 6;
constexpr Scalar kFootGridSpacing = 1;

class ProjectionSolver {
 public:
  ProjectionSolver(const MlsSurface& surface, Scalar tolerance)
      : surface_(surface), tolerance_(tolerance) {}

  struct Point {
    Vec3 x = Vec3::Zero();
    Vec3 target = Vec3::Zero();    ///< F_p(x)
    Vec3 residual = Vec3::Zero();  ///< G_p(x)
    Scalar h = 0;
    bool valid = false;
  };

  Point evaluate(const Vec3& p, const Vec3& x) const {
    Point out;
    out.x = x;
    const LocalFrame f = surface_.frame(x);
    out.h = f.h;
    out.target = p - f.normal.dot(p - f.centroid) * f.normal;
    out.residual = x - out.target;
    out.valid = out.residual.allFinite() && f.h > 0;
    if (out.valid && p == p_) {
      const Scalar relative = out.residual.norm() / out.h;
      if (relative < best_relative_) {
        best_relative_ = relative;
        best_ = out;
      }
    }
    return out;
  }

  /// Of every point evaluated for the p of the last solve() (continuations excluded), the one
  /// with the smallest residual relative to h. False if there was none.
  bool best_evaluated(Point& out) const {
    if (!(best_relative_ < std::numeric_limits<Scalar>::infinity())) return false;
    out = best_;
    return true;
  }

  bool converged(const Point& x, Scalar tolerance) const {
    return x.residual.norm() <= tolerance * x.h;
  }

  /// Beyond the paper: the last resort after solve(p) failed, when no q with p - q parallel to
  /// n(q) was found. The feet on S_P of `starts` (by the plane iteration) and those solve()
  /// computed for its seeds (of p and of its nearest points of P) are compared, and the foot whose
  /// normal line passes nearest p is kept: the detail then loses about |(p - q) x n(q)|. The
  /// oscillating iterate of Psi kept before lost up to 1e-3 of the bounding box on the three
  /// such points of happy-1m; this foot, 1.4e-4 to 8e-4.
  void nearest_normal_line_foot(const Vec3& p, std::initializer_list<Vec3> starts, Vec3& q,
                                Vec3& normal_q) const {
    Scalar best = std::numeric_limits<Scalar>::infinity();
    const auto consider = [&](const ProjectionResult& foot) {
      const Scalar miss = (p - foot.point).cross(foot.normal).norm();
      if (miss < best) {
        best = miss;
        q = foot.point;
        normal_q = foot.normal;
      }
    };
    for (const Vec3& start : starts) {
      if (!start.allFinite()) continue;
      const ProjectionResult foot = surface_.project(start, ProjectionKind::kPlaneIteration);
      if (foot.point.allFinite() && foot.normal.allFinite()) consider(foot);
    }
    for (const ProjectionResult& foot : feet_) consider(foot);
    // And the feet of a grid of points around p: where S_P is noisy, the normal line through p
    // passes near S_P in places that none of the seeds above reaches (on happy-1m, a foot 4 h
    // from p missed by 0.01 h where the best seed's missed by 0.6 h).
    const Scalar h_p = surface_.frame(p).h;
    if (h_p > 0) {
      for (int a = -kFootGridSteps; a <= kFootGridSteps; ++a) {
        for (int b = -kFootGridSteps; b <= kFootGridSteps; ++b) {
          for (int c = -kFootGridSteps; c <= kFootGridSteps; ++c) {
            const Vec3 seed = p + kFootGridSpacing * h_p * Vec3(a, b, c);
            const ProjectionResult foot = surface_.project(seed, ProjectionKind::kPlaneIteration);
            if (foot.converged && foot.point.allFinite() && foot.normal.allFinite()) consider(foot);
          }
        }
      }
    }
    if (!(best < std::numeric_limits<Scalar>::infinity())) return;
    // Then a compass search on S_P around that foot: steps along the tangent plane, each
    // projected back onto S_P, kept when the normal line passes nearer p; the step halves when
    // no direction helps. The sampled feet are up to h apart, and the best q lies between them.
    const Scalar h = surface_.frame(q).h;
    if (!(h > 0)) return;
    Scalar step = Scalar(0.5) * h;
    for (int it = 0; it < kFootSearchSteps && step > kFootSearchFloor * h; ++it) {
      Vec3 t1, t2;
      detail::tangent_basis(normal_q, t1, t2);
      bool improved = false;
      for (const Vec3& direction : {t1, Vec3(-t1), t2, Vec3(-t2)}) {
        const ProjectionResult foot =
            surface_.project(q + step * direction, ProjectionKind::kPlaneIteration);
        if (!foot.converged || !foot.point.allFinite() || !foot.normal.allFinite()) continue;
        const Scalar before = best;
        consider(foot);
        if (best < before) {
          improved = true;
          break;
        }
      }
      if (!improved) step *= Scalar(0.5);
    }
  }

  bool newton(const Vec3& p, Point& x, Scalar tolerance, int max_iterations) const {
    for (int it = 0; it < max_iterations; ++it) {
      if (converged(x, tolerance)) return true;
      const Scalar step = kJacobianStep * x.h + kJacobianFloor * x.x.norm();
      Mat3 jacobian;
      bool ok = true;
      for (int c = 0; c < 3 && ok; ++c) {
        Vec3 y = x.x;
        y(c) += step;
        const Point e = evaluate(p, y);
        ok = e.valid;
        jacobian.col(c) = (e.residual - x.residual) / step;
      }
      Vec3 direction = -x.residual;  // the fixed-point step, if the Jacobian is unusable
      if (ok && jacobian.allFinite()) {
        const Eigen::PartialPivLU<Mat3> lu(jacobian);
        const Scalar det = lu.determinant();
        if (std::isfinite(det) && std::abs(det) > 1e-12 * std::pow(jacobian.norm(), 3)) {
          direction = lu.solve(-x.residual);
        }
      }
      if (!direction.allFinite()) return false;
      const Scalar length = direction.norm();
      Scalar t = length > kMaxStep * x.h ? kMaxStep * x.h / length : Scalar(1);
      const Scalar r2 = x.residual.squaredNorm();
      bool improved = false;
      for (int b = 0; b < kMaxBacktracks && !improved; ++b, t *= 0.5) {
        const Point y = evaluate(p, x.x + t * direction);
        if (y.valid && y.residual.squaredNorm() < r2) {
          x = y;
          improved = true;
        }
      }
      if (!improved) return false;
    }
    return converged(x, tolerance);
  }

  /// q and n(q) for p, from the start x0. False when nothing converged.
  bool solve(const Vec3& p, const Vec3& x0, Vec3& q, Vec3& normal_q) const {
    p_ = p;
    best_relative_ = std::numeric_limits<Scalar>::infinity();
    feet_.clear();
    for (const Vec3& start : {x0, p}) {
      if (!start.allFinite()) continue;
      Point x = evaluate(p, start);
      if (x.valid && newton(p, x, tolerance_, kNewtonIterations)) return accept(x, q, normal_q);
    }
    // Starts on S_P: the plane iteration of p, then of its nearest points of P. Where S_P
    // folds (the multi-layered parts of a scan, a boundary that curls) there may be no q near
    // p's foot at all, but another part of S_P whose normal line passes through p: any such q
    // reconstructs p exactly.
    std::vector<Vec3> seeds;
    std::vector<Index> neighbours;
    std::vector<Scalar> d2;
    surface_.index().knn(p, kSeeds, neighbours, d2);
    seeds.reserve(neighbours.size() + 1);
    for (std::size_t i = 0; i <= neighbours.size(); ++i) {
      const Vec3& seed = i == 0 ? p : surface_.points().positions[neighbours[i - 1]];
      const ProjectionResult start = surface_.project(seed, ProjectionKind::kPlaneIteration);
      if (start.point.allFinite() && start.normal.allFinite()) feet_.push_back(start);
      if (start.converged && start.point.allFinite()) seeds.push_back(start.point);
    }
    // 1. The path from p's foot (the q that is connected to it).
    Point x;
    if (!seeds.empty() && continuation(p, seeds.front(), x)) return accept(x, q, normal_q);
    // 2. Newton from every seed; the solution nearest p.
    bool found = false;
    Point nearest;
    for (const Vec3& seed : seeds) {
      Point y = evaluate(p, seed);
      if (!y.valid || !newton(p, y, tolerance_, kNewtonIterations)) continue;
      if (!found || (y.target - p).squaredNorm() < (nearest.target - p).squaredNorm()) {
        nearest = y;
        found = true;
      }
    }
    if (found) return accept(nearest, q, normal_q);
    // 3. Newton from the feet of points around p, from 0.5 to 6 h away in the 26 directions of
    // a cube's neighbours, the nearest ring first: where the feet of the points of P all lead to
    // folds, the q that exists lies elsewhere on S_P (found on the full happy-1m).
    const Scalar h = evaluate(p, p).h;
    for (const Scalar radius :
         {Scalar(0.5), Scalar(1), Scalar(2), Scalar(3), Scalar(4), Scalar(6)}) {
      for (int dx = -1; dx <= 1; ++dx) {
        for (int dy = -1; dy <= 1; ++dy) {
          for (int dz = -1; dz <= 1; ++dz) {
            if (dx == 0 && dy == 0 && dz == 0) continue;
            const Vec3 seed = p + radius * h * Vec3(dx, dy, dz).normalized();
            const ProjectionResult start = surface_.project(seed, ProjectionKind::kPlaneIteration);
            if (!start.converged || !start.point.allFinite()) continue;
            if (start.normal.allFinite()) feet_.push_back(start);
            Point y = evaluate(p, start.point);
            if (!y.valid || !newton(p, y, tolerance_, kNewtonIterations)) continue;
            if (!found || (y.target - p).squaredNorm() < (nearest.target - p).squaredNorm()) {
              nearest = y;
              found = true;
            }
          }
        }
      }
      if (found) return accept(nearest, q, normal_q);
    }
    // 4. Paths from the other seeds.
    for (std::size_t i = 1; i < seeds.size() && i <= kContinuationStarts; ++i) {
      if (continuation(p, seeds[i], x)) return accept(x, q, normal_q);
    }
    return false;
  }

  /// From q0 on S_P, where x = q0 solves G_{q0}, along p_lambda = q0 + lambda (p - q0).
  bool continuation(const Vec3& p, const Vec3& q0, Point& out) const {
    Point current = evaluate(q0, q0);
    if (!current.valid) return false;
    Scalar lambda = 0, step = kInitialLambdaStep;
    Vec3 previous_x = current.x;
    Scalar previous_step = 0;
    for (int n = 0; n < kMaxContinuationSteps && lambda < 1; ++n) {
      const Scalar target = std::min<Scalar>(1, lambda + step);
      const Vec3 p_lambda = target < 1 ? Vec3(q0 + target * (p - q0)) : p;
      Vec3 guess = current.x;
      if (previous_step > 0) guess += (current.x - previous_x) * (target - lambda) / previous_step;
      Point y = evaluate(p_lambda, guess);
      const Scalar stage_tolerance =
          target < 1 ? std::max(tolerance_, kStageTolerance) : tolerance_;
      if (y.valid && newton(p_lambda, y, stage_tolerance, kCorrectorIterations)) {
        previous_x = current.x;
        previous_step = target - lambda;
        current = y;
        lambda = target;
        step = std::min<Scalar>(2 * step, kMaxLambdaStep);
      } else {
        step *= 0.5;
        if (step < kMinLambdaStep) return false;
      }
    }
    out = current;
    return lambda >= 1 && converged(current, tolerance_);
  }

 private:
  bool accept(const Point& x, Vec3& q, Vec3& normal_q) const {
    q = x.target;
    normal_q = surface_.frame(q).normal;
    return q.allFinite() && normal_q.allFinite();
  }

  static constexpr Scalar kJacobianStep = 1e-7;  ///< relative to h
  static constexpr Scalar kJacobianFloor = 1e-11;
  static constexpr Scalar kMaxStep = 4;  ///< relative to h
  static constexpr int kMaxBacktracks = 12;
  static constexpr int kNewtonIterations = 24;
  static constexpr int kCorrectorIterations = 8;
  static constexpr Scalar kStageTolerance = 1e-6;  ///< relative to h
  static constexpr Scalar kInitialLambdaStep = 0.125;
  static constexpr Scalar kMaxLambdaStep = 0.25;
  static constexpr Scalar kMinLambdaStep = 1.0 / 4096;
  static constexpr int kMaxContinuationSteps = 200;
  static constexpr std::size_t kContinuationStarts = 6;
  static constexpr std::size_t kSeeds = 24;

  const MlsSurface& surface_;
  Scalar tolerance_;
  mutable Vec3 p_ = Vec3::Constant(std::numeric_limits<Scalar>::quiet_NaN());
  mutable Point best_;
  mutable Scalar best_relative_ = std::numeric_limits<Scalar>::infinity();
  /// The plane-iteration feet of solve()'s seeds (finite ones): those of p and its nearest points
  /// of P, and those of step 3's points around p, for nearest_normal_line_foot().
  mutable std::vector<ProjectionResult> feet_;
};

/// Barycentric coordinates (beta1, beta2) of r in (p0, p1, p2), least squares when degenerate.
void barycentric(const Vec3& r, const Vec3& p0, const Vec3& p1, const Vec3& p2, Scalar& beta1,
                 Scalar& beta2) {
  const Vec3 e1 = p1 - p0, e2 = p2 - p0, d = r - p0;
  const Scalar d11 = e1.dot(e1), d12 = e1.dot(e2), d22 = e2.dot(e2);
  const Scalar d1 = d.dot(e1), d2 = d.dot(e2);
  const Scalar det = d11 * d22 - d12 * d12;
  if (det > kDegenerateArea * d11 * d22 && det > 0) {
    beta1 = (d22 * d1 - d12 * d2) / det;
    beta2 = (d11 * d2 - d12 * d1) / det;
    return;
  }
  // Collinear or coincident vertices: the nearest point of the longer edge from p0.
  beta1 = beta2 = 0;
  if (d11 >= d22 && d11 > 0) {
    beta1 = d1 / d11;
  } else if (d22 > 0) {
    beta2 = d2 / d22;
  }
}

/// The outcome of Section 4.2.3 on one triangle.
struct Solution {
  std::array<Index, 3> vertices{0, 0, 0};
  Vec3 r = Vec3::Zero();
  Vec3 normal_r = Vec3::UnitZ();
  Scalar beta1 = 0, beta2 = 0;
  Scalar error2 = std::numeric_limits<Scalar>::infinity();
  bool converged = false, damped = false, jittered = false;
  bool newton = false;      ///< r comes from the robust solver (PlaneSolver)
  bool degenerate = false;  ///< collinear or coincident vertices: no plane H_T
};

Solution solve_on_triangle(const MlsSurface& coarse, const std::vector<Vec3>& positions,
                           const std::array<Index, 3>& vertices, const Vec3& q,
                           const Vec3& normal_q, std::uint64_t seed, const DetailOptions& options) {
  Solution s;
  s.vertices = vertices;
  const Vec3& p0 = positions[vertices[0]];
  const Vec3& p1 = positions[vertices[1]];
  const Vec3& p2 = positions[vertices[2]];
  Vec3 normal_t = (p1 - p0).cross(p2 - p0);
  const Scalar longest2 =
      std::max({(p1 - p0).squaredNorm(), (p2 - p0).squaredNorm(), (p2 - p1).squaredNorm()});
  s.degenerate = !(normal_t.norm() > kDegenerateArea * longest2);
  if (s.degenerate) {
    // No plane: keep the representable point nearest to q (on the longest edge, or p0).
    barycentric(q, p0, p1, p2, s.beta1, s.beta2);
    s.r = (1 - s.beta1 - s.beta2) * p0 + s.beta1 * p1 + s.beta2 * p2;
    s.normal_r = coarse.frame(s.r).normal;
    s.error2 = (q - s.r).cross(s.normal_r).squaredNorm();
    return s;
  }
  normal_t.normalize();
  if (normal_t.dot(normal_q) < 0) normal_t = -normal_t;
  const PlaneOfT plane{p0, normal_t};
  const Scalar mean_edge = ((p1 - p0).norm() + (p2 - p0).norm() + (p2 - p1).norm()) / Scalar(3);
  const NonOrthogonalResult solved = non_orthogonal_projection(
      coarse, q, normal_q, plane, options.jitter_amplitude * mean_edge, seed, options);
  s.r = solved.best.r;
  s.normal_r = solved.best.normal;
  s.error2 = solved.best.error2;
  s.converged = solved.converged;
  s.damped = solved.damped;
  s.jittered = solved.jittered;
  if (!solved.converged) {
    NonOrthogonalResult robust = solved;
    s.converged = newton_on_plane(coarse, q, plane, robust);
    s.newton = s.converged;
    s.r = robust.best.r;
    s.normal_r = robust.best.normal;
    s.error2 = robust.best.error2;
  }
  barycentric(s.r, p0, p1, p2, s.beta1, s.beta2);
  return s;
}

}  // namespace

DetailExtraction extract_details(const std::vector<Vec3>& fine, const MlsSurface& coarse,
                                 const DetailOptions& options) {
  const std::size_t n = fine.size();
  const std::vector<Vec3>& coarse_positions = coarse.points().positions;
  if (coarse_positions.empty()) throw InvalidInput("extract_details: the coarse level is empty");
  for (const Vec3& p : fine) {
    if (!p.allFinite()) throw InvalidInput("extract_details: non-finite fine point");
  }

  DetailExtraction out;
  DetailLevel& details = out.details;
  details.triangles.resize(n);
  details.beta1.resize(n);
  details.beta2.resize(n);
  details.delta.resize(n);
  if (options.store_delta_tilde) details.delta_tilde.resize(n);
  out.projected.resize(n);
  out.projected_normals.resize(n);
  out.outcome.assign(n, 0);

  detail::BaseTriangleOptions triangle_options;
  triangle_options.k = coarse.options().k;
  triangle_options.filter_epsilon = options.filter_epsilon;
  // Section 4.2.2: the retry's radius, once per coarse level.
  triangle_options.sphere_radius = mean_knn_radius(coarse.index(), coarse.options().k);
  triangle_options.wide_k = options.wide_neighbourhood_k;

  // Points in Morton order: consecutive ones are close, so the kd-tree's nodes stay in cache and
  // MlsSurface's neighbour cache often serves the next point. Each result depends on its point
  // alone (the jitter is seeded by the index), not on the order.
  const std::vector<Index> order = detail::morton_order(fine);
  // The alternative triangles skip Case 2's jittered restarts: Newton follows Eqs. 11-12 on each,
  // and the next plane does better than restarts on this one.
  DetailOptions alternative_options = options;
  alternative_options.max_jitters = 0;
#pragma omp parallel
  {
    detail::BaseTriangleScratch scratch;
    std::vector<std::array<Index, 3>> alternatives, tried;
#pragma omp for schedule(dynamic, 256)
    for (std::ptrdiff_t signed_i = 0; signed_i < static_cast<std::ptrdiff_t>(n); ++signed_i) {
      const std::size_t i = order[static_cast<std::size_t>(signed_i)];
      const Vec3& p = fine[i];
      std::uint16_t flags = 0;

      // Section 4.2.1: q = Psi(p), delta = n(q)^T (p - q).
      const ProjectionResult projection = coarse.project(p, options.projection);
      Vec3 q = projection.point;
      Vec3 normal_q = projection.normal;
      if (!projection.converged) {
        const bool almost_orthogonal = options.projection == ProjectionKind::kAlmostOrthogonal;
        const Scalar tolerance = coarse.options().projection_tolerance;
        const ProjectionSolver solver(coarse, tolerance);
        const bool solved =
            almost_orthogonal &&
            (damped_projection(coarse, p, q, normal_q,
                               4 * coarse.options().max_projection_iterations, tolerance) ||
             solver.solve(p, q, q, normal_q));
        flags |= solved ? kOutcomeProjectionRescued : kOutcomeProjectionFailed;
        if (!solved && almost_orthogonal) {
          ProjectionSolver::Point nearest;
          const Vec3 last = q;
          const Vec3 best = solver.best_evaluated(nearest) ? nearest.target : last;
          solver.nearest_normal_line_foot(p, {last, best}, q, normal_q);
        }
      }
      if (!q.allFinite() || !normal_q.allFinite()) {  // never propagate a NaN
        const LocalFrame frame = coarse.frame(p);
        q = p - frame.implicit * frame.normal;
        normal_q = frame.normal;
        flags |= kOutcomeProjectionFailed;
      }
      const Scalar delta = normal_q.dot(p - q);

      // Section 4.2.2: the base triangle.
      const detail::BaseTriangle triangle =
          detail::select_base_triangle(coarse, q, normal_q, triangle_options, scratch);
      if (triangle.boundary_case) flags |= kOutcomeBoundaryCase;
      if (triangle.sphere_retry) flags |= kOutcomeSphereRetry;
      // Section 4.2.3: r on H_T with q - r parallel to n(r).
      const std::uint64_t seed =
          options.jitter_seed ^ (static_cast<std::uint64_t>(i) * 0xd1b54a32d192ed03ULL);
      Solution best = solve_on_triangle(coarse, coarse_positions, triangle.vertices, q, normal_q,
                                        seed, options);
      if (!best.converged) {
        // Beyond the paper: triangles whose plane passes near q, before giving up (noisy,
        // multi-layered or creased parts, where no r exists on the first plane). A second, wider
        // search (more points, planes tilted up to 75 degrees from n(q)) for the very few points
        // where the normals turn by tens of degrees within h / 20 of q.
        tried.assign(1, triangle.vertices);
        for (const detail::AlternativeOptions& search : kAlternativeSearches) {
          detail::alternative_triangles(coarse.index(), q, normal_q, triangle_options, search,
                                        scratch, alternatives);
          for (const auto& vertices : alternatives) {
            if (std::find(tried.begin(), tried.end(), vertices) != tried.end()) continue;
            tried.push_back(vertices);
            const Solution s = solve_on_triangle(coarse, coarse_positions, vertices, q, normal_q,
                                                 seed, alternative_options);
            if (s.degenerate || !(s.error2 < best.error2)) continue;
            const bool damped = best.damped, jittered = best.jittered;
            best = s;
            best.damped = best.damped || damped;
            best.jittered = best.jittered || jittered;
            if (best.converged) break;
          }
          if (best.converged) break;
        }
      }
      if (best.converged)
        flags |= kOutcomeConverged;
      else
        flags |= kOutcomeGaveUp;
      if (best.damped) flags |= kOutcomeDamped;
      if (best.jittered) flags |= kOutcomeJittered;
      if (best.newton) flags |= kOutcomeRobustSolve;
      if (best.vertices != triangle.vertices) flags |= kOutcomeAlternativeTriangle;
      const Vec3& r = best.r;
      const Vec3& normal_r = best.normal_r;
      const Scalar beta1 = best.beta1, beta2 = best.beta2;
      const Vec3& p0 = coarse_positions[best.vertices[0]];
      const Vec3& p1 = coarse_positions[best.vertices[1]];
      const Vec3& p2 = coarse_positions[best.vertices[2]];
      const Scalar beta0 = 1 - beta1 - beta2;
      if (beta0 < -kOutsideTolerance || beta1 < -kOutsideTolerance || beta2 < -kOutsideTolerance) {
        flags |= kOutcomeOutsideTriangle;
      }

      // Eq. 6, with the optional delta_tilde and the scaled delta of Section 5.
      details.triangles[i] = best.vertices;
      details.beta1[i] = static_cast<DetailScalar>(beta1);
      details.beta2[i] = static_cast<DetailScalar>(beta2);
      details.delta[i] =
          static_cast<DetailScalar>(delta / detail::detail_scale(p0, p1, p2, options.scaling));
      if (options.store_delta_tilde) {
        details.delta_tilde[i] = static_cast<DetailScalar>(normal_r.dot(q - r));
      }
      out.projected[i] = q;
      out.projected_normals[i] = normal_q;
      out.outcome[i] = flags;
    }
  }

  for (const std::uint16_t flags : out.outcome) {
    DetailOutcomeCounts& c = out.counts;
    c.converged += (flags & kOutcomeConverged) != 0;
    c.damped += (flags & kOutcomeDamped) != 0;
    c.jittered += (flags & kOutcomeJittered) != 0;
    c.gave_up += (flags & kOutcomeGaveUp) != 0;
    c.outside_triangle += (flags & kOutcomeOutsideTriangle) != 0;
    c.boundary_case += (flags & kOutcomeBoundaryCase) != 0;
    c.sphere_retry += (flags & kOutcomeSphereRetry) != 0;
    c.projection_failed += (flags & kOutcomeProjectionFailed) != 0;
    c.robust_solve += (flags & kOutcomeRobustSolve) != 0;
    c.alternative_triangle += (flags & kOutcomeAlternativeTriangle) != 0;
    c.projection_rescued += (flags & kOutcomeProjectionRescued) != 0;
  }
  return out;
}

}  // namespace mps
