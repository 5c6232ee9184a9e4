// Section 4.2.3: the non-orthogonal projection of q on the plane H_T of its base triangle
// (Eqs. 8-14), with Case 1's damping and Case 2's jitter, and beyond the paper Newton's method on
// H_T where they fail (noisy, multi-layered or creased coarse surfaces).

#include "base_point.h"

#include <Eigen/Geometry>
#include <Eigen/LU>

#include <algorithm>
#include <cmath>

#include "anderson.h"
#include "tangent_basis.h"

namespace mps::detail {
namespace {

/// Relative area under which T has no usable plane (a rounding guard: collinear or coincident
/// vertices).
constexpr Scalar kDegenerateArea = 1e-12;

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
/// False when d is almost parallel to H_T (|n_T^T d| below min_cosine).
bool line_on_plane(const Vec3& q, const Vec3& d, const PlaneOfT& plane, Scalar min_cosine,
                   Vec3& r) {
  const Scalar denominator = plane.normal.dot(d);
  if (!(std::abs(denominator) >= min_cosine)) return false;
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
  const Scalar min_cosine = options.min_direction_cosine;
  if (!line_on_plane(q, normal_q, plane, min_cosine, r0)) {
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
      const bool mapped = line_on_plane(q, current.normal, plane, min_cosine, r_next);  // Eq. 11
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
          if (!line_on_plane(q, direction, plane, min_cosine, r_next)) continue;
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

  PlaneSolver(const MlsSurface& surface, const Vec3& q, const PlaneOfT& plane,
              const DetailOptions& options)
      : surface_(surface),
        q_(q),
        normal_t_(plane.normal),
        newton_(options.newton),
        min_cosine_(options.min_direction_cosine) {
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
                std::abs(denominator) >= min_cosine_;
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
    for (int it = 0; it < newton_.max_iterations; ++it) {
      if (x.iterate.error2 <= tolerance2) return true;
      // Forward differences at a step small against h (n varies on the scale of h) and large
      // against the round-off of the coordinates.
      const Scalar step = newton_.jacobian_step * x.h + newton_.jacobian_floor * x.iterate.r.norm();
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
      // At most max_step h per step, so that one poor Jacobian cannot throw r far off.
      const Scalar max_step = newton_.max_step * x.h;
      const Scalar length = direction.norm();
      Scalar t = length > max_step ? max_step / length : Scalar(1);
      const Scalar r2 = x.residual.squaredNorm();
      bool improved = false;
      for (int b = 0; b < newton_.max_backtracks && !improved; ++b, t *= 0.5) {
        const Vec2 s = x.s + t * direction;
        if (!(s.norm() <= std::max(newton_.reach * h0, x.s.norm()))) continue;  // never farther out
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
  const MlsSurface& surface_;
  Vec3 q_;
  Vec3 normal_t_, e1_, e2_, foot_;
  PlaneNewtonOptions newton_;  // DetailOptions::newton
  Scalar min_cosine_ = 0;      // DetailOptions::min_direction_cosine
  Scalar height_ = 0;
};

/// Newton from the best iterate of Eqs. 11-12 (PlaneSolver). Replaces `result.best` when it does
/// better; true when it met the tolerance.
bool newton_on_plane(const MlsSurface& surface, const Vec3& q, const PlaneOfT& plane,
                     const DetailOptions& options, NonOrthogonalResult& result) {
  const PlaneSolver solver(surface, q, plane, options);
  PlaneSolver::Point x = solver.evaluate(solver.coordinates(result.best.r));
  const bool converged = x.valid && solver.newton(x, result.tolerance2);
  if (x.valid && x.iterate.error2 < result.best.error2) result.best = x.iterate;
  return converged;
}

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

}  // namespace

BasePoint solve_on_triangle(const MlsSurface& coarse, const std::vector<Vec3>& positions,
                            const std::array<Index, 3>& vertices, const Vec3& q,
                            const Vec3& normal_q, std::uint64_t seed, const DetailOptions& options) {
  BasePoint s;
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
  if (!solved.converged && options.fallbacks) {
    NonOrthogonalResult robust = solved;
    s.converged = newton_on_plane(coarse, q, plane, options, robust);
    s.newton = s.converged;
    s.r = robust.best.r;
    s.normal_r = robust.best.normal;
    s.error2 = robust.best.error2;
  }
  barycentric(s.r, p0, p1, p2, s.beta1, s.beta2);
  return s;
}

}  // namespace mps::detail
