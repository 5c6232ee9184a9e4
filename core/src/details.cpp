#include "mps/details.h"

#include <Eigen/Geometry>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "base_triangle.h"
#include "mps/error.h"

// Detail extraction, Section 4.2: for each fine point p,
//   q = Psi(p) on S_{P^{l-1}} and delta = n(q)^T (p - q)             (Section 4.2.1)
//   T = three points of P^{l-1} around q                              (Section 4.2.2)
//   r on T's plane with q - r parallel to n(r)                        (Eqs. 8-14)
//   d = (t0, t1, t2, beta1, beta2, delta [, delta_tilde])             (Eq. 6)
// Every point is independent: the loop is parallel and its result does not depend on the thread
// count (the jitter of Case 2 is seeded by the point's index).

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
/// Triangles tried after the selected one when its projection does not converge.
constexpr std::size_t kAlternativeTriangles = 6;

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
  Vec3 normal = Vec3::UnitZ();  ///< n(r)
  Scalar error2 = std::numeric_limits<Scalar>::infinity();  ///< Eq. 14's left-hand side
};

struct NonOrthogonalResult {
  Iterate best;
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
    for (int iteration = 0; iteration < options.max_iterations; ++iteration) {
      if (current.error2 <= tolerance2) break;
      Vec3 r_next;
      Iterate next;
      bool improved = false;
      if (line_on_plane(q, current.normal, plane, r_next)) {  // Eq. 11
        next = evaluate(r_next);
        improved = next.error2 < current.error2;
      }
      if (!improved) {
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
    const Vec3 axis = std::abs(plane.normal.x()) < Scalar(0.9) ? Vec3::UnitX() : Vec3::UnitY();
    const Vec3 t1 = (axis - axis.dot(plane.normal) * plane.normal).normalized();
    const Vec3 t2 = plane.normal.cross(t1);
    const Scalar a = unit_random(state);
    const Scalar b = unit_random(state);
    current = evaluate(result.best.r + jitter_length * (a * t1 + b * t2));
    keep_best(current);
  }
  result.converged = result.best.error2 <= tolerance2;
  return result;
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
  bool degenerate = false;  ///< collinear or coincident vertices: no plane H_T
};

Solution solve_on_triangle(const MlsSurface& coarse, const std::vector<Vec3>& positions,
                           const std::array<Index, 3>& vertices, const Vec3& q,
                           const Vec3& normal_q, std::uint64_t seed,
                           const DetailOptions& options) {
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

#pragma omp parallel
  {
    detail::BaseTriangleScratch scratch;
    std::vector<std::array<Index, 3>> alternatives;
#pragma omp for schedule(dynamic, 256)
    for (std::ptrdiff_t signed_i = 0; signed_i < static_cast<std::ptrdiff_t>(n); ++signed_i) {
      const std::size_t i = static_cast<std::size_t>(signed_i);
      const Vec3& p = fine[i];
      std::uint8_t flags = 0;

      // Section 4.2.1: q = Psi(p), delta = n(q)^T (p - q).
      const ProjectionResult projection = coarse.project(p, options.projection);
      Vec3 q = projection.point;
      Vec3 normal_q = projection.normal;
      if (!projection.converged &&
          !(options.projection == ProjectionKind::kAlmostOrthogonal &&
            damped_projection(coarse, p, q, normal_q, 4 * coarse.options().max_projection_iterations,
                              coarse.options().projection_tolerance))) {
        flags |= kOutcomeProjectionFailed;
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
          detail::select_base_triangle(coarse.index(), q, normal_q, triangle_options, scratch);
      if (triangle.boundary_case) flags |= kOutcomeBoundaryCase;
      if (triangle.sphere_retry) flags |= kOutcomeSphereRetry;
      // Section 4.2.3: r on H_T with q - r parallel to n(r).
      const std::uint64_t seed =
          options.jitter_seed ^ (static_cast<std::uint64_t>(i) * 0xd1b54a32d192ed03ULL);
      Solution best = solve_on_triangle(coarse, coarse_positions, triangle.vertices, q, normal_q,
                                        seed, options);
      if (!best.converged && !best.degenerate) {
        // Beyond the paper: other triangles of N(q) before giving up (noisy, multi-layered
        // parts where n(x) turns too fast for Eq. 11 on the first plane).
        detail::alternative_triangles(coarse.index(), q, normal_q, triangle_options,
                                      kAlternativeTriangles, scratch, alternatives);
        for (const auto& vertices : alternatives) {
          if (vertices == triangle.vertices) continue;
          const Solution s = solve_on_triangle(coarse, coarse_positions, vertices, q, normal_q,
                                               seed, options);
          if (s.degenerate || !(s.error2 < best.error2)) continue;
          const bool damped = best.damped, jittered = best.jittered;
          best = s;
          best.damped = best.damped || damped;
          best.jittered = best.jittered || jittered;
          if (best.converged) break;
        }
      }
      if (best.converged) flags |= kOutcomeConverged;
      else flags |= kOutcomeGaveUp;
      if (best.damped) flags |= kOutcomeDamped;
      if (best.jittered) flags |= kOutcomeJittered;
      const Vec3& r = best.r;
      const Vec3& normal_r = best.normal_r;
      const Scalar beta1 = best.beta1, beta2 = best.beta2;
      const Vec3& p0 = coarse_positions[best.vertices[0]];
      const Vec3& p1 = coarse_positions[best.vertices[1]];
      const Vec3& p2 = coarse_positions[best.vertices[2]];
      const Scalar beta0 = 1 - beta1 - beta2;
      if (beta0 < -kOutsideTolerance || beta1 < -kOutsideTolerance ||
          beta2 < -kOutsideTolerance) {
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

  for (const std::uint8_t flags : out.outcome) {
    DetailOutcomeCounts& c = out.counts;
    c.converged += (flags & kOutcomeConverged) != 0;
    c.damped += (flags & kOutcomeDamped) != 0;
    c.jittered += (flags & kOutcomeJittered) != 0;
    c.gave_up += (flags & kOutcomeGaveUp) != 0;
    c.outside_triangle += (flags & kOutcomeOutsideTriangle) != 0;
    c.boundary_case += (flags & kOutcomeBoundaryCase) != 0;
    c.sphere_retry += (flags & kOutcomeSphereRetry) != 0;
    c.projection_failed += (flags & kOutcomeProjectionFailed) != 0;
  }
  return out;
}

}  // namespace mps
