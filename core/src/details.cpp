#include "mps/details.h"

#include <omp.h>
#include <Eigen/Geometry>
#include <Eigen/LU>

#include <algorithm>
#include <cmath>
#include <limits>

#include "anderson.h"
#include "base_triangle.h"
#include "corrections.h"
#include "spatial_order.h"
#include "synthesis_internal.h"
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
// Beyond the paper, for noisy, multi-layered or creased scans, where the normals of the coarse
// MLS surface turn by a radian within a fraction of h (each counted in DetailOutcomeCounts):
//  - Psi that does not converge gets one damped retry (damped_projection).
//  - Eqs. 8-9 that Eqs. 11-12 cannot solve get Newton's method on H_T (PlaneSolver).
//  - Where no r exists on the selected T at all (the curve of points whose normal line passes
//    through q ends before it reaches H_T), triangles whose plane passes near q
//    (detail::alternative_triangles).
//  - Exactness by construction: every tuple is synthesized as synthesis will and, where it
//    misses p, carries a correction (DetailLevel::corrected).
// None of this runs for the points the paper's iterations handle.

namespace mps {

std::size_t DetailLevel::bytes() const {
  return triangles.size() * sizeof(std::array<Index, 3>) +
         (beta1.size() + beta2.size() + delta.size() + delta_tilde.size()) * sizeof(DetailScalar) +
         corrected.size() * sizeof(Index) +
         (correction.size() + fast_correction.size()) * sizeof(std::array<DetailScalar, 3>);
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

std::array<DetailScalar, 3> detail::local_correction(const Mat3& frame, const Vec3& residual) {
  // The frame's columns are orthogonal and of one length: its inverse is F^T / length^2.
  const Scalar unit = frame.col(0).norm();
  const Vec3 c = frame.transpose() * residual / (unit * unit);
  return {DetailScalar(c(0)), DetailScalar(c(1)), DetailScalar(c(2))};
}

std::vector<Vec3> detail::fit_fast_corrections(const MlsSurface& exact_coarse,
                                               const MlsSurface& fast_coarse,
                                               const std::vector<Vec3>& fine,
                                               const DetailOptions& options, DetailLevel& details,
                                               std::vector<Vec3>& exact_synthesized,
                                               std::vector<Vec3>& fast_normals_q) {
  const std::size_t n = fine.size();
  const std::vector<Vec3>& exact_positions = exact_coarse.points().positions;
  const std::vector<Vec3>& fast_positions = fast_coarse.points().positions;
  LevelSynthesisOptions fast;
  fast.variant = SynthesisVariant::kFast;
  fast.scaling = options.scaling;
  std::vector<Vec3> out(n);
  fast_normals_q.resize(n);
  std::vector<char> miss(n, 0);
  std::vector<std::array<DetailScalar, 3>> fast_correction(n);
#pragma omp parallel for schedule(dynamic, 512)
  for (std::ptrdiff_t si = 0; si < std::ptrdiff_t(n); ++si) {
    const auto i = std::size_t(si);
    const auto& t = details.triangles[i];
    const SynthesizedPoint s = synthesize_point(fast_coarse, details, i, fast);
    const Mat3 frame =
        correction_frame(fast_positions[t[0]], fast_positions[t[1]], fast_positions[t[2]]);
    out[i] = s.p;
    fast_normals_q[i] = s.normal_q;
    miss[i] = !((fine[i] - s.p).norm() <= options.correction_tolerance * frame.col(0).norm());
    fast_correction[i] = local_correction(frame, fine[i] - s.p);
  }
  // The corrected points: those of the exact variant, and those the fast one misses.
  DetailLevel merged_from = details;
  details.corrected.clear();
  details.correction.clear();
  details.fast_correction.clear();
  std::size_t j = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const bool exact_corrected =
        j < merged_from.corrected.size() && merged_from.corrected[j] == Index(i);
    if (!exact_corrected && !miss[i]) continue;
    const auto& t = details.triangles[i];
    std::array<DetailScalar, 3> exact_c;
    if (exact_corrected) {
      exact_c = merged_from.correction[j++];
    } else {
      const Mat3 frame =
          correction_frame(exact_positions[t[0]], exact_positions[t[1]], exact_positions[t[2]]);
      exact_c = local_correction(frame, fine[i] - exact_synthesized[i]);
      exact_synthesized[i] = add_correction(exact_synthesized[i], frame, exact_c, 1);
    }
    details.corrected.push_back(Index(i));
    details.correction.push_back(exact_c);
    details.fast_correction.push_back(fast_correction[i]);
    out[i] = add_correction(
        out[i], correction_frame(fast_positions[t[0]], fast_positions[t[1]], fast_positions[t[2]]),
        fast_correction[i], 1);
  }
  return out;
}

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
  out.synthesized.resize(n);
  out.outcome.assign(n, 0);
  // Per point until compacted into details.corrected after the loop.
  std::vector<std::array<DetailScalar, 3>> correction(n), fast_correction;
  if (options.store_delta_tilde) fast_correction.resize(n);
  LevelSynthesisOptions exact_synthesis;
  exact_synthesis.variant = SynthesisVariant::kExact;
  exact_synthesis.scaling = options.scaling;
  LevelSynthesisOptions fast_synthesis = exact_synthesis;
  fast_synthesis.variant = SynthesisVariant::kFast;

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
        // One cheap retry (damping); where it fails too, q stays Psi's last iterate and the
        // correction check below makes the detail exact all the same.
        const bool solved =
            options.projection == ProjectionKind::kAlmostOrthogonal &&
            damped_projection(coarse, p, q, normal_q, 4 * coarse.options().max_projection_iterations,
                              coarse.options().projection_tolerance);
        flags |= solved ? kOutcomeProjectionRescued : kOutcomeProjectionFailed;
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
      // Exactness by construction: the tuple as synthesis will read it (float32), synthesized by
      // the same code, and a correction where it misses p.
      const detail::SynthesizedPoint rebuilt =
          detail::synthesize_point(coarse, details, i, exact_synthesis);
      const Mat3 frame = detail::correction_frame(p0, p1, p2);
      const Scalar unit = frame.col(0).norm();
      const Scalar allowed = options.correction_tolerance * unit;
      bool needs_correction = !((p - rebuilt.p).norm() <= allowed);
      detail::SynthesizedPoint rebuilt_fast;
      if (options.store_delta_tilde) {
        rebuilt_fast = detail::synthesize_point(coarse, details, i, fast_synthesis);
        needs_correction = needs_correction || !((p - rebuilt_fast.p).norm() <= allowed);
      }
      Vec3 synthesized = rebuilt.p;
      if (needs_correction && options.correction_tolerance >= 0) {
        correction[i] = detail::local_correction(frame, p - rebuilt.p);
        synthesized = detail::add_correction(rebuilt.p, frame, correction[i], 1);
        if (options.store_delta_tilde) {
          fast_correction[i] = detail::local_correction(frame, p - rebuilt_fast.p);
        }
        flags |= kOutcomeCorrected;
      }
      out.synthesized[i] = synthesized;
      out.projected[i] = rebuilt.q;
      out.projected_normals[i] = rebuilt.normal_q;
      out.outcome[i] = flags;
    }
  }

  for (std::size_t i = 0; i < n; ++i) {
    if (!(out.outcome[i] & kOutcomeCorrected)) continue;
    details.corrected.push_back(static_cast<Index>(i));
    details.correction.push_back(correction[i]);
    if (options.store_delta_tilde) details.fast_correction.push_back(fast_correction[i]);
  }
  for (const std::uint16_t flags : out.outcome) {
    DetailOutcomeCounts& c = out.counts;
    c.corrected += (flags & kOutcomeCorrected) != 0;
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
