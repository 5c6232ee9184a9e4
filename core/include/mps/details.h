#pragma once
// Detail extraction (Section 4.2): each point p of a finer level becomes a tuple
// (t0, t1, t2, beta1, beta2, delta) over the MLS surface of the coarser level.

#include <array>
#include <cstddef>
#include <cstdint>
#include <vector>

#include "mps/mls.h"
#include "mps/stats.h"

namespace mps {

/// What the sixth component of a detail tuple stores (chosen at analysis, used by synthesis).
enum class DetailScaling {
  kNone,    ///< delta: details keep their length whatever the deformation
  kArea,    ///< delta / area(T): details follow local stretching, as Boubekeur et al. (Section 5)
  kLength,  ///< delta / sqrt(area(T)): details scale like lengths; a uniform scaling by s of the
            ///< coarse level scales them by s (beyond the paper)
};

/// The details D^l of one level, struct-of-arrays; all arrays have size() entries except
/// delta_tilde, which is empty when not stored.
struct DetailLevel {
  std::vector<std::array<Index, 3>> triangles;  ///< t0, t1, t2: indices into the coarser level
  std::vector<DetailScalar> beta1;              ///< barycentric weight of t1
  std::vector<DetailScalar> beta2;              ///< barycentric weight of t2
  std::vector<DetailScalar> delta;              ///< n(q)^T (p - q), encoded per DetailScaling
  std::vector<DetailScalar> delta_tilde;        ///< n(r)^T (q - r), for fast synthesis
  /// Beyond the paper, exactness by construction: the points (ascending indices) whose detail,
  /// synthesized by the paper's steps, misses p by more than DetailOptions::correction_tolerance.
  /// Each stores the residual p - p' in the base triangle's frame (detail::CorrectionFrame: an
  /// edge, n_T x that edge and n_T, in units of the mean edge length), so that it rides on the
  /// deformations and rigid motions of the coarser level like the rest of the detail, and scales
  /// with the band factor like delta. Synthesis adds it: p = q + f (delta n(q) + residual).
  std::vector<Index> corrected;
  std::vector<std::array<DetailScalar, 3>> correction;  ///< exact variant, one per corrected
  /// Fast variant (q = r + delta_tilde n(r)), one per corrected; empty without delta_tilde.
  std::vector<std::array<DetailScalar, 3>> fast_correction;
  /// Issue 26: one vector per attribute channel of the levels (in their order), each
  /// size() * components residuals over the base triangle's beta interpolation, times two for
  /// float channels (mps/attribute_details.h); empty when the levels have no attributes.
  std::vector<std::vector<double>> attribute_residuals;

  std::size_t size() const { return triangles.size(); }
  bool has_delta_tilde() const { return !delta_tilde.empty(); }
  std::size_t corrected_count() const { return corrected.size(); }
  /// Bytes as stored in memory (attribute residuals included).
  std::size_t bytes() const;
  /// Bytes of attribute_residuals.
  std::size_t attribute_bytes() const;
};

/// Bits of the per-point outcome flags.
enum DetailOutcomeFlag : std::uint16_t {
  kOutcomeConverged = 1 << 0,
  kOutcomeDamped = 1 << 1,
  kOutcomeJittered = 1 << 2,
  kOutcomeGaveUp = 1 << 3,
  kOutcomeOutsideTriangle = 1 << 4,
  kOutcomeBoundaryCase = 1 << 5,
  kOutcomeSphereRetry = 1 << 6,
  kOutcomeProjectionFailed = 1 << 7,
  /// Beyond the paper: r solves Eqs. 8-9 by Newton's method, Eqs. 11-12 with damping and jitter
  /// having failed on its triangle.
  kOutcomeRobustSolve = 1 << 8,
  /// Beyond the paper: T is not Section 4.2.2's choice but a triangle whose plane passes near q
  /// (no r existed on the selected one).
  kOutcomeAlternativeTriangle = 1 << 9,
  /// Beyond the paper: Psi converged only with damping, Newton's method or a continuation.
  kOutcomeProjectionRescued = 1 << 10,
  /// Beyond the paper: the synthesized detail missed p, and a correction is stored
  /// (DetailLevel::corrected).
  kOutcomeCorrected = 1 << 11,
  /// Beyond the paper: T was found by the exhaustive search of an enclosing triangle
  /// (DetailOptions::exhaustive_candidates).
  kOutcomeExhaustiveTriangle = 1 << 12,
};

/// One search of DetailOptions::alternative_searches: non-sliver triangles of the `candidates`
/// nearest points of q whose normal lies within acos(min_cosine) of n(q), the `max_count` whose
/// planes pass nearest q tried in turn.
struct AlternativeTriangleSearch {
  std::size_t candidates = 16;
  std::size_t max_count = 8;
  Scalar min_cosine = 0.5;
};

/// Beyond the paper: Newton's method for Eqs. 8-9 on H_T where Eqs. 11-12 fail (noisy,
/// multi-layered or creased coarse surfaces). Lengths are relative to the kernel width h at r.
struct PlaneNewtonOptions {
  /// Newton converges quadratically near a root: a point still unsolved after this many steps is
  /// not near one, and the alternative triangles do better than more steps.
  int max_iterations = 16;
  /// Halvings of a step that does not lower |R| (12: down to 1/4096 of the step).
  int max_backtracks = 12;
  /// A step is at most this long, so that one poor Jacobian cannot throw r far off.
  Scalar max_step = 4;
  /// r stays within this many h (at the start) of the foot of q on H_T: a root farther away
  /// belongs to another part of the surface, and a plane nearer q does better.
  Scalar reach = 2;
  /// Forward differences of the Jacobian: a step of jacobian_step h (n varies on the scale of h)
  /// plus jacobian_floor |r| (above the round-off of the coordinates far from the origin).
  Scalar jacobian_step = 1e-7;
  Scalar jacobian_floor = 1e-11;
};

/// Beyond the paper: the damped retry of Psi where its plain iteration oscillates,
/// x <- x + w (F(x) - x), w halved whenever |F(x) - x| grows.
struct DampedProjectionOptions {
  /// Iterations, as a multiple of MlsOptions::max_projection_iterations (damping converges
  /// linearly, so it is given more of them than the undamped iteration).
  int iteration_factor = 4;
  Scalar initial_weight = 0.5;
  /// w is never halved below this: at 1/64 a step still moves, and the fixed point is the same.
  Scalar min_weight = Scalar(1) / 64;
};

struct DetailOptions {
  /// Section 4.2.2: candidates whose projection on H lies closer than (1 + epsilon) r_min ...
  /// (the paper's relative tolerance epsilon; it uses 0.1).
  Scalar filter_epsilon = 0.1;
  /// Beyond the paper: where N(q) and the sphere neighbourhood both look like a boundary, the
  /// regular case is tried once more on this many nearest points of P^{l-1}, up to 60 degrees
  /// off the plane of q instead of the filter's 24.6, before the boundary rule (0: no such
  /// retry). It finds the next row of an anisotropically sampled level, where the k nearest all
  /// lie in q's own row, and the far side of a sharp fold (a thin rim, a crease); a true boundary
  /// still takes the boundary rule. Counted as a sphere retry.
  std::size_t wide_neighbourhood_k = 36;
  /// The wide retry keeps candidates up to acos(1 / (1 + wide_elevation)) off the plane of q: 1
  /// is 60 degrees, enough to reach the far side of an ear's rim or a crease;
  /// min_triangle_cosine still bounds the tilt of T.
  Scalar wide_elevation = 1;
  /// Section 4.2.2's T must have its normal within acos(this) of n(q) (60 degrees): Eqs. 11-13
  /// divide by n_T^T n(q), and a triangle standing across the plane of q (three points along a
  /// boundary curve, say) makes the iteration useless.
  Scalar min_triangle_cosine = 0.5;
  /// A triangle whose doubled area in projection on the plane of q is below this fraction of its
  /// longest squared projected edge is a sliver, never chosen: its barycentric coordinates would
  /// amplify the float32 rounding of the stored betas.
  Scalar sliver_area = 1e-6;
  /// Beyond the paper: where the fan triangle of Figure 4(c) does not enclose q, or the BSP
  /// neighbourhood looks like a boundary although the filtered N(q) surrounds q, the enclosing
  /// triangle with the smallest largest angular gap around q is searched exhaustively among the
  /// nearest `exhaustive_candidates` candidates (0: never; the paper keeps the fan triangle or
  /// takes the boundary rule). 24 holds N(q) and the first ring beyond it at k = 12, and bounds the
  /// search at 2,024 triangles. Counted in DetailOutcomeCounts::exhaustive_triangle.
  std::size_t exhaustive_candidates = 24;
  /// Eq. 14 tolerance epsilon on the non-orthogonal projection, relative to the kernel width h.
  /// 1e-8: r's barycentric coordinates are stored as float32, so synthesis starts from an r
  /// uncertain by ten times this anyway (bench/RESULTS.md, "Why the defaults are what they are").
  Scalar tolerance = 1e-8;
  int max_iterations = 32;  ///< main iterations of Eq. 12 per (re)start
  /// Anderson acceleration of Eq. 11 over one previous iterate (the same fixed point; a step is
  /// kept only where it lowers the error of Eq. 14).
  bool accelerate = true;
  int max_backtracks = 8;   ///< Case 1: extra bisections of the damped direction
  /// Case 2: restarts from a jittered r. One, not more: the robust solve and the alternative
  /// triangles that follow converge the points more restarts would (bench/RESULTS.md, "Why the
  /// defaults are what they are").
  int max_jitters = 1;
  /// Jitter amplitude relative to the triangle's mean edge length; seeded per point, so the
  /// result does not depend on the thread count.
  Scalar jitter_amplitude = 0.05;
  std::uint64_t jitter_seed = 0x5eed;
  bool store_delta_tilde = true;
  DetailScaling scaling = DetailScaling::kNone;
  /// Psi used for q (almost orthogonal keeps reconstruction exact: p - q is parallel to n(q)).
  ProjectionKind projection = ProjectionKind::kAlmostOrthogonal;
  /// Beyond the paper, where its steps fail: a damped retry of Psi, Newton's method on H_T, and
  /// triangles whose plane passes near q. false: the paper's steps alone (the corrections then
  /// keep reconstruction exact; see also paper_analysis_options()).
  bool fallbacks = true;
  DampedProjectionOptions damped_projection;
  PlaneNewtonOptions newton;
  /// Eqs. 10-13 intersect lines with H_T: a direction d with |n_T^T d| below this (about 87
  /// degrees off n_T) gives no usable intersection, and r is sought otherwise.
  Scalar min_direction_cosine = 0.05;
  /// The searches for triangles tried after the selected one when no r is found on it, in order:
  /// planes near q among its 16 nearest points within 60 degrees of n(q), then, for the very few
  /// points where the normals turn by tens of degrees within h / 20 of q, among its 32 nearest
  /// within 75 degrees. Empty: none.
  std::vector<AlternativeTriangleSearch> alternative_searches = {{16, 8, 0.5}, {32, 8, 0.25}};
  /// Every detail is synthesized as synthesis will (float32 tuple, Eq. 15 from delta_tilde) and
  /// compared with p: a miss above this, relative to the base triangle's mean edge, stores a
  /// correction (DetailLevel::corrected). 1e-6 lies well above the float32 rounding of the tuple
  /// (about 1e-7 of an edge) and well below the reconstruction bar (1e-6 of the bounding box,
  /// which is hundreds of edges). Negative: never correct (the paper's representation alone).
  Scalar correction_tolerance = 1e-6;
};

struct DetailExtraction {
  DetailLevel details;
  std::vector<Vec3> projected;          ///< q for each fine point, as synthesis finds it
  std::vector<Vec3> projected_normals;  ///< n(q) for each fine point, as synthesis finds it
  /// Each fine point as exact synthesis rebuilds it from the tuple and its correction: p to
  /// within correction_tolerance, and bit for bit what synthesize_level() computes.
  std::vector<Vec3> synthesized;
  /// With delta_tilde: each fine point as fast synthesis rebuilds it (its correction included),
  /// and its n(q) there; empty otherwise.
  std::vector<Vec3> fast_synthesized;
  std::vector<Vec3> fast_projected_normals;
  std::vector<std::uint16_t> outcome;   ///< DetailOutcomeFlag bits per fine point
  DetailOutcomeCounts counts;
};

/// The factor the stored delta is divided by at analysis and multiplied by at synthesis (Section 5,
/// step 4): 1, the area of T, or its square root (kLength). The area is floored at
/// (1e-6 * longest edge)^2 so that a sliver never divides by zero; a triangle collapsed to a
/// point gives 1. The same function of the vertices on both sides keeps reconstruction exact.
Scalar detail_scale(const Vec3& p0, const Vec3& p1, const Vec3& p2, DetailScaling scaling);

/// D^l = P^l (-) P^{l-1}. `coarse` is S_{P^{l-1}}; `fine` the points of P^l. Parallel, and the
/// result is identical for any thread count.
DetailExtraction extract_details(const std::vector<Vec3>& fine, const MlsSurface& coarse,
                                 const DetailOptions& options = {});

}  // namespace mps
