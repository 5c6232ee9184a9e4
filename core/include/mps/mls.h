#pragma once
// The MLS surface of Section 3 (Alexa-Adamson variant) over one point set: weighted centroid
// a(x) (Eq. 3), normal n(x) by covariance (Eq. 1) or by weighted average of the points' normals
// (Eq. 2), the implicit surface n(x)^T (x - a(x)) = 0, the projection Psi and the line
// intersection of Eq. 15.
//
// Weights: phi(d) = exp(-d^2/h^2) - exp(-R^2/h^2) with R the distance to the k-th neighbour and
// h = R/3 (Pauly et al.'s adaptive Gaussian). The paper's Gaussian is shifted by exp(-9) ~ 1.2e-4
// so that the k-th neighbour weighs exactly zero: the surface is then continuous where the
// neighbour set changes, which the fixed-point iterations of Sections 4.2.3 and 5 need to
// converge to 1e-12 instead of stalling at a 1e-4 jump.

#include <cstddef>
#include <memory>
#include <vector>

#include "mps/knn.h"
#include "mps/point_set.h"

namespace mps {

enum class NormalMode {
  kAuto,             ///< weighted average when the set has normals, covariance otherwise
  kCovariance,       ///< Eq. 1: smallest eigenvector of the weighted covariance (centroid-centred)
  kWeightedAverage,  ///< Eq. 2: normalized weighted average of the points' normals
};

/// Beyond the paper: how Eq. 15 (MlsSurface::intersect_line, and so synthesis) proceeds where
/// its plain iteration stalls: the line nearly tangent to S, or n turning fast along it, as on
/// noisy multi-layered scans. Part of MlsOptions, so a hierarchy synthesizes with what its
/// analysis used (mps-server's wire carries the defaults only).
struct IntersectionFallback {
  /// false: the paper's iteration alone, every step whole, no bracketed search.
  bool enabled = true;
  /// A step that does not decrease |n^T (x - a)| is halved up to this many times.
  int max_step_halvings = 12;
  /// Where the steps stall: a sign change of g(t) = n^T (x - a) is searched within near_reach h
  /// of the best t, then within far_reach h (a deformed coarse level moves the crossing; 4 h at
  /// once walked to other sheets of the full happy-1m).
  Scalar near_reach = 0.05;
  Scalar far_reach = 4;
  /// Doublings of the bracket's search step, and regula falsi iterations narrowing it.
  int max_expansions = 48;
  int max_narrowing = 200;
  /// The narrowing stops at |g| < narrowing_factor epsilon h: near tangency an error of g moves
  /// the crossing by g / |n^T d|.
  Scalar narrowing_factor = 1e-3;
  /// The paper's iteration stops where |n^T d| is below this (the line parallel to the plane).
  Scalar min_slope = 1e-8;
};

struct MlsOptions {
  /// Neighbourhood size k of N_P(x) (at most 256).
  std::size_t k = 12;
  /// h = support_fraction * (distance to the k-th neighbour); the paper uses 1/3.
  Scalar support_fraction = Scalar(1) / 3;
  NormalMode normal_mode = NormalMode::kAuto;
  /// Projection Psi: iterations and stop tolerance on the step length, relative to h. 1e-8: the
  /// details' float32 storage bounds reconstruction far more than that (bench/RESULTS.md, "Why the
  /// defaults are what they are").
  int max_projection_iterations = 100;
  Scalar projection_tolerance = 1e-8;
  /// Anderson acceleration of the almost-orthogonal Psi (same fixed point, fewer iterations).
  bool accelerate_projection = true;
  /// Previous iterates the acceleration combines, 1 or 2. Two: fewer points need Psi's rescue,
  /// at no extra time (bench/RESULTS.md, "Why the defaults are what they are").
  int anderson_memory = 2;
  /// Eq. 15 line intersection: iterations and tolerance on |n^T(q - a)|, relative to h. 1e-8:
  /// synthesis starts from float32 betas, uncertain by more (bench/RESULTS.md, "Why the defaults
  /// are what they are").
  int max_intersection_iterations = 100;
  Scalar intersection_tolerance = 1e-8;
  IntersectionFallback intersection_fallback = {};
};

/// a(x), n(x) and the neighbourhood statistics at one query point.
struct LocalFrame {
  Vec3 centroid = Vec3::Zero();  ///< a(x), Eq. 3
  Vec3 normal = Vec3::UnitZ();   ///< n(x), unit
  Scalar h = 0;                  ///< kernel width at x
  Scalar radius = 0;             ///< distance to the k-th neighbour
  /// Two smallest eigenvalues of the weighted covariance (lambda0 <= lambda1); zero in
  /// weighted-average mode unless `with_covariance` was asked.
  Scalar lambda0 = 0;
  Scalar lambda1 = 0;
  /// n(x)^T (x - a(x)): the implicit function, zero on the surface.
  Scalar implicit = 0;
};

enum class ProjectionKind {
  /// The paper's "almost orthogonal" Psi (Section 3): always project the first point p onto the
  /// plane of the current iterate, x_{i+1} = p - n(x_i)^T (p - a(x_i)) n(x_i). At the fixed point
  /// q lies on S_P and p - q is parallel to n(q), so p = q + delta n(q) holds exactly: the
  /// detail reconstruction of Section 5 relies on it.
  kAlmostOrthogonal,
  /// The plain iteration x_{i+1} = x_i - n(x_i)^T (x_i - a(x_i)) n(x_i): lands on S_P, but
  /// p - q is not parallel to n(q) in general (fine where only q matters, e.g. smoothing).
  kPlaneIteration,
};

struct ProjectionResult {
  Vec3 point = Vec3::Zero();   ///< q on the surface
  Vec3 normal = Vec3::UnitZ(); ///< n(q)
  int iterations = 0;
  bool converged = false;
};

struct IntersectionResult {
  Vec3 point = Vec3::Zero();   ///< q on the surface along the line
  Vec3 normal = Vec3::UnitZ(); ///< n(q)
  Scalar t = 0;                ///< q = origin + t * direction
  int iterations = 0;
  bool converged = false;
};

/// The MLS surface S_P of one point set. Holds a kd-tree over the positions; the point set must
/// outlive the surface and must not change. All queries are const and thread-safe.
class MlsSurface {
 public:
  MlsSurface(const PointSet& points, const MlsOptions& options = {});
  /// The same surface over an existing kd-tree of `points.positions` (shared rather than built
  /// again: analysis builds one per level for its normals). Throws InvalidInput if `index` is null
  /// or indexes another positions array.
  MlsSurface(const PointSet& points, std::shared_ptr<const KnnIndex> index,
             const MlsOptions& options = {});
  ~MlsSurface();
  MlsSurface(MlsSurface&&) noexcept;
  MlsSurface& operator=(MlsSurface&&) noexcept;

  /// a(x), n(x), h at x. With `with_covariance` the covariance eigenvalues are filled even in
  /// weighted-average mode. In covariance mode the eigenvector's sign is chosen to agree with the
  /// weighted-average normal when the set has normals, else with `orientation_hint` if non-zero.
  LocalFrame frame(const Vec3& x, bool with_covariance = false,
                   const Vec3& orientation_hint = Vec3::Zero()) const;
  Vec3 normal(const Vec3& x) const { return frame(x).normal; }

  /// N(x): the min(k, size) nearest points of x, sorted by (squared distance, index), over which
  /// frame(x) sums. Served by this thread's neighbour cache when it can vouch for x (right after
  /// project() or frame() at x it can), else by one kd-tree query. The same set as
  /// index().knn(x, k) but where two distances tie to within rounding.
  void neighbourhood(const Vec3& x, std::vector<Index>& indices,
                     std::vector<Scalar>& squared_distances) const;

  /// Psi(x): projection onto S_P.
  ProjectionResult project(const Vec3& x,
                           ProjectionKind kind = ProjectionKind::kAlmostOrthogonal) const;

  /// Eq. 15: intersection of the line {origin + t direction} with S_P, iterated from
  /// origin + t0 direction (unit direction) until |n(q)^T (q - a(q))| < intersection_tolerance h,
  /// with MlsOptions::intersection_fallback. Synthesis starts from t0 = delta_tilde: the
  /// crossing of S near the analysed q, not another sheet of a thin or multi-layered part.
  IntersectionResult intersect_line(const Vec3& origin, const Vec3& direction,
                                    Scalar t0 = 0) const;

  const PointSet& points() const;
  const KnnIndex& index() const;
  const MlsOptions& options() const;
  /// Whether n(x) uses Eq. 2 (resolved from kAuto).
  bool uses_weighted_average() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// Mean distance from each point to its k-th nearest neighbour (the "average radius of all
/// points' k-neighbourhood" of Section 4.2.2's sphere retry).
Scalar mean_knn_radius(const KnnIndex& index, std::size_t k);

}  // namespace mps
