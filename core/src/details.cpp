#include "mps/details.h"

#include <omp.h>
#include <Eigen/Geometry>

#include <algorithm>
#include <cmath>
#include <limits>

#include "base_point.h"
#include "base_triangle.h"
#include "details_internal.h"
#include "spatial_order.h"
#include "synthesis_internal.h"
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
         (correction.size() + fast_correction.size()) * sizeof(std::array<DetailScalar, 3>) +
         attribute_bytes();
}

std::size_t DetailLevel::attribute_bytes() const {
  std::size_t n = 0;
  for (const std::vector<double>& r : attribute_residuals) n += r.size() * sizeof(double);
  return n;
}

namespace {

/// Residual p - p' in the frame of a correction (detail::correction_frame), as stored. The frame's
/// columns are orthogonal and of one length: its inverse is F^T / length^2.
std::array<DetailScalar, 3> local_correction(const Mat3& frame, const Vec3& residual) {
  const Scalar unit = frame.col(0).norm();
  const Vec3 c = frame.transpose() * residual / (unit * unit);
  return {DetailScalar(c(0)), DetailScalar(c(1)), DetailScalar(c(2))};
}

/// Psi with damping, for the points where the plain fixed-point iteration of the almost-orthogonal
/// projection (x <- p - n(x)^T (p - a(x)) n(x)) oscillates (far from S, or where n(x) turns fast):
/// x <- x + w (F(x) - x), with w halved whenever |F(x) - x| grows. Its fixed point is the same q,
/// with p - q parallel to n(q), so reconstruction stays exact. False if it does not converge.
bool damped_projection(const MlsSurface& surface, const Vec3& p, Vec3& q, Vec3& normal_q,
                       const DampedProjectionOptions& options) {
  const int max_iterations = options.iteration_factor * surface.options().max_projection_iterations;
  const Scalar tolerance = surface.options().projection_tolerance;
  Vec3 x = q.allFinite() ? q : p;
  Scalar weight = options.initial_weight;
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
    if (step > previous) weight = std::max(weight * 0.5, options.min_weight);
    previous = step;
    x += weight * (target - x);
  }
  return false;
}

}  // namespace

DetailExtraction detail::sized_extraction(std::size_t n, bool fast) {
  DetailExtraction out;
  DetailLevel& d = out.details;
  d.triangles.resize(n);
  d.beta1.resize(n);
  d.beta2.resize(n);
  d.delta.resize(n);
  if (fast) d.delta_tilde.resize(n);
  out.projected.resize(n);
  out.projected_normals.resize(n);
  out.synthesized.resize(n);
  if (fast) {
    out.fast_synthesized.resize(n);
    out.fast_projected_normals.resize(n);
  }
  out.outcome.assign(n, 0);
  return out;
}

DetailOutcomeCounts detail::count_outcomes(const std::vector<std::uint16_t>& outcome) {
  DetailOutcomeCounts c;
  for (const std::uint16_t flags : outcome) {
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
    c.exhaustive_triangle += (flags & kOutcomeExhaustiveTriangle) != 0;
  }
  return c;
}

DetailExtraction extract_details(const std::vector<Vec3>& fine, const MlsSurface& coarse,
                                 const DetailOptions& options) {
  return detail::extract_details(fine, coarse, coarse, options);
}

DetailExtraction detail::extract_details(const std::vector<Vec3>& fine, const MlsSurface& coarse,
                                         const MlsSurface& fast_coarse,
                                         const DetailOptions& options,
                                         std::vector<float>* reach) {
  const std::size_t n = fine.size();
  if (reach) reach->assign(n, 0);
  const bool traced = reach != nullptr;
  const std::vector<Vec3>& coarse_positions = coarse.points().positions;
  if (coarse_positions.empty()) throw InvalidInput("extract_details: the coarse level is empty");
  for (const Vec3& p : fine) {
    if (!p.allFinite()) throw InvalidInput("extract_details: non-finite fine point");
  }

  DetailExtraction out = detail::sized_extraction(n, options.store_delta_tilde);
  DetailLevel& details = out.details;
  const std::vector<Vec3>& fast_positions = fast_coarse.points().positions;
  if (fast_positions.size() != coarse_positions.size()) {
    throw InvalidInput("extract_details: the fast variant's coarse level differs in size");
  }
  // Per point until compacted into details.corrected after the loop.
  std::vector<std::array<DetailScalar, 3>> correction(n), fast_correction;
  if (options.store_delta_tilde) fast_correction.resize(n);
  LevelSynthesisOptions exact_synthesis;
  exact_synthesis.variant = SynthesisVariant::kExact;
  exact_synthesis.scaling = options.scaling;
  LevelSynthesisOptions fast_synthesis = exact_synthesis;
  fast_synthesis.variant = SynthesisVariant::kFast;

  detail::BaseTriangleOptions triangle_options =
      detail::base_triangle_options(options, coarse.options().k);
  // Section 4.2.2: the retry's radius, once per coarse level.
  triangle_options.sphere_radius = mean_knn_radius(coarse.index(), coarse.options().k);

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
      if (!projection.converged && options.fallbacks) {
        // One cheap retry (damping); where it fails too, q stays Psi's last iterate and the
        // correction check below makes the detail exact all the same.
        const bool solved =
            options.projection == ProjectionKind::kAlmostOrthogonal &&
            damped_projection(coarse, p, q, normal_q, options.damped_projection);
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
      if (triangle.exhaustive) flags |= kOutcomeExhaustiveTriangle;
      // Section 4.2.3: r on H_T with q - r parallel to n(r).
      const std::uint64_t seed =
          options.jitter_seed ^ (static_cast<std::uint64_t>(i) * 0xd1b54a32d192ed03ULL);
      detail::BasePoint best = detail::solve_on_triangle(coarse, coarse_positions, triangle.vertices, q, normal_q,
                                        seed, options);
      if (!best.converged && options.fallbacks) {
        // Beyond the paper: triangles whose plane passes near q, before giving up (noisy,
        // multi-layered or creased parts, where no r exists on the first plane). A second, wider
        // search (more points, planes tilted up to 75 degrees from n(q)) for the very few points
        // where the normals turn by tens of degrees within h / 20 of q.
        tried.assign(1, triangle.vertices);
        for (const AlternativeTriangleSearch& search : options.alternative_searches) {
          detail::alternative_triangles(coarse.index(), q, normal_q, triangle_options, search,
                                        scratch, alternatives);
          for (const auto& vertices : alternatives) {
            if (std::find(tried.begin(), tried.end(), vertices) != tried.end()) continue;
            tried.push_back(vertices);
            const detail::BasePoint s = detail::solve_on_triangle(coarse, coarse_positions, vertices, q, normal_q,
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
      if (beta0 < -detail::kOutsideTolerance || beta1 < -detail::kOutsideTolerance || beta2 < -detail::kOutsideTolerance) {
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
          detail::synthesize_point(coarse, details, i, exact_synthesis, traced);
      const auto misses = [&](const Vec3& rebuilt_p, const Mat3& frame) {
        return options.correction_tolerance >= 0 &&
               !((p - rebuilt_p).norm() <= options.correction_tolerance * frame.col(0).norm());
      };
      const Mat3 frame = detail::correction_frame(p0, p1, p2);
      bool needs_correction = misses(rebuilt.p, frame);
      // The fast variant over the coarser level as fast synthesis rebuilds it (fast_coarse).
      detail::SynthesizedPoint rebuilt_fast;
      Mat3 fast_frame;
      if (options.store_delta_tilde) {
        rebuilt_fast = detail::synthesize_point(fast_coarse, details, i, fast_synthesis, traced);
        const auto& t = best.vertices;
        fast_frame = detail::correction_frame(fast_positions[t[0]], fast_positions[t[1]],
                                              fast_positions[t[2]]);
        needs_correction = needs_correction || misses(rebuilt_fast.p, fast_frame);
      }
      Vec3 synthesized = rebuilt.p;
      Vec3 fast_synthesized = rebuilt_fast.p;
      if (needs_correction) {
        correction[i] = local_correction(frame, p - rebuilt.p);
        synthesized = detail::add_correction(rebuilt.p, frame, correction[i], 1);
        if (options.store_delta_tilde) {
          fast_correction[i] = local_correction(fast_frame, p - rebuilt_fast.p);
          fast_synthesized =
              detail::add_correction(rebuilt_fast.p, fast_frame, fast_correction[i], 1);
        }
        flags |= kOutcomeCorrected;
      }
      if (options.store_delta_tilde) {
        out.fast_synthesized[i] = fast_synthesized;
        out.fast_projected_normals[i] = rebuilt_fast.normal_q;
      }
      if (traced) {
        Scalar ball = rebuilt.extent + (rebuilt.r - p).norm();
        if (options.store_delta_tilde) {
          ball = std::max(ball, rebuilt_fast.extent + (rebuilt_fast.r - p).norm());
        }
        (*reach)[i] = detail::rounded_up_reach(ball);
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
  out.counts = detail::count_outcomes(out.outcome);
  return out;
}

}  // namespace mps
