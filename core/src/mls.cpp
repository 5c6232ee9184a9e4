#include "mps/mls.h"

#include "anderson.h"
#include "line_intersection.h"
#include "mps/error.h"
#include "weighted_covariance.h"

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <atomic>
#include <limits>
#include <cmath>
#include <cstdint>
#include <numeric>

namespace mps {
namespace {

using detail::kMaxAndersonWeight;
/// Most previous iterates Anderson acceleration of Psi combines (MlsOptions::anderson_memory).
constexpr int kAndersonMemory = 2;

/// One accelerated step of MlsSurface::project from F(x_i) = `mapped` and its residual, over the
/// `stored` (>= 1) previous maps and residuals, newest first. Uses the two previous iterates when
/// their residual differences are well conditioned, else one; the plain F(x_i) when neither gives
/// bounded finite weights.
Vec3 anderson_step(const Vec3& mapped, const Vec3& residual, const Vec3* maps,
                   const Vec3* residuals, int stored) {
  if (stored >= 2) {
    Eigen::Matrix<Scalar, 3, 2> dr, df;
    dr.col(0) = residual - residuals[0];
    dr.col(1) = residuals[0] - residuals[1];
    df.col(0) = mapped - maps[0];
    df.col(1) = maps[0] - maps[1];
    const Eigen::Matrix<Scalar, 2, 2> gram = dr.transpose() * dr;
    const Scalar det = gram.determinant();
    if (det > Scalar(1e-14) * gram.squaredNorm()) {
      const Eigen::Matrix<Scalar, 2, 1> gamma = gram.inverse() * (dr.transpose() * residual);
      const Vec3 candidate = mapped - df * gamma;
      if (gamma.allFinite() && gamma.cwiseAbs().maxCoeff() <= kMaxAndersonWeight &&
          candidate.allFinite()) {
        return candidate;
      }
    }
  }
  Vec3 candidate = mapped;
  detail::secant_step(mapped, residual, maps[0], residuals[0], candidate);
  return candidate;
}

using detail::Neighbour;

/// Sum of the weighted quantities of Eqs. 1-3 over one sorted k-neighbourhood.
/// positions[slot] and normals[slot] (normals null when the set has none) are the candidates'
/// coordinates, copied contiguously by the cache.
LocalFrame evaluate_frame(const Vec3& x, const Vec3* positions, const Vec3* normals,
                          const Neighbour* nb, std::size_t count, Scalar support_fraction,
                          bool weighted_average, bool with_covariance, const Vec3& hint) {
  LocalFrame f;
  if (count == 0) return f;
  const Scalar r2 = nb[count - 1].d2;
  f.radius = std::sqrt(r2);
  f.h = support_fraction * f.radius;
  // phi(d) = exp(-d^2/h^2) - exp(-R^2/h^2): the adaptive Gaussian of Pauly et al. with its value
  // at the k-th neighbour subtracted, so weights vanish continuously when the neighbour set
  // changes (see mls.h). Computed as exp(-s d^2) - exp(-s R^2), s = 1/h^2.
  Scalar weights[detail::kMaxNeighbours];
  const std::size_t n = std::min(count, detail::kMaxNeighbours);
  const Scalar wsum = detail::kernel_weights(nb, n, r2, f.h, weights);
  // Offsets relative to x keep the sums well conditioned far from the origin.
  Vec3 centroid_offset = Vec3::Zero();
  for (std::size_t i = 0; i < n; ++i)
    centroid_offset += weights[i] * (positions[nb[i].slot] - x);
  centroid_offset /= wsum;
  f.centroid = x + centroid_offset;

  Vec3 average = Vec3::Zero();
  const bool has_normals = normals != nullptr;
  if (has_normals) {
    for (std::size_t i = 0; i < n; ++i) average += weights[i] * normals[nb[i].slot];
  }
  const Scalar average_norm = average.norm();
  const bool use_average = weighted_average && has_normals && average_norm > 1e-12 * wsum;

  if (!use_average || with_covariance) {
    Mat3 cov = Mat3::Zero();
    for (std::size_t i = 0; i < n; ++i) {
      const Vec3 y = positions[nb[i].slot] - x - centroid_offset;
      cov.noalias() += weights[i] * (y * y.transpose());
    }
    cov /= wsum;
    Eigen::SelfAdjointEigenSolver<Mat3> eig;
    eig.computeDirect(cov);
    f.lambda0 = eig.eigenvalues()(0);
    f.lambda1 = eig.eigenvalues()(1);
    if (!use_average) {
      Vec3 normal = eig.eigenvectors().col(0);
      if (!(normal.squaredNorm() > 0.5) || !normal.allFinite()) normal = Vec3::UnitZ();
      // Orientation: delta is signed, so the covariance normal takes the sign of the neighbours'
      // normals when there are any, else of the caller's hint.
      Vec3 reference = has_normals ? average : hint;
      if (reference.squaredNorm() == 0 && has_normals) reference = normals[nb[0].slot];
      if (reference.dot(normal) < 0) normal = -normal;
      f.normal = normal.normalized();
    }
  }
  if (use_average) f.normal = average / average_norm;  // Eq. 2
  f.implicit = f.normal.dot(x - f.centroid);
  return f;
}

}  // namespace

struct MlsSurface::Impl {
  Impl(const PointSet& p, std::shared_ptr<const KnnIndex> shared, const MlsOptions& o)
      : points(p),
        options(o),
        index_owner(shared ? std::move(shared) : std::make_shared<const KnnIndex>(p.positions)),
        index(*index_owner),
        id(next_id.fetch_add(1) + 1) {
    // Eqs. 1-3 are summed over at most 256 neighbours (a stack buffer in evaluate_frame).
    k = std::max<std::size_t>(1, std::min({o.k, p.size(), std::size_t(256)}));
    weighted_average = points.has_normals() && o.normal_mode != NormalMode::kCovariance;
    // The cache of candidates around a moving iterate (see NeighbourCache) holds a margin of
    // extra points so that small steps of the fixed-point iterations reuse one kd-tree query.
    cache_size = std::min(p.size(), k + std::max<std::size_t>(8, k / 2));
  }

  const PointSet& points;
  MlsOptions options;
  std::shared_ptr<const KnnIndex> index_owner;
  const KnnIndex& index;
  std::size_t k = 1;
  std::size_t cache_size = 1;
  bool weighted_average = false;
  /// Distinguishes surfaces in the per-thread cache (an address could be reused).
  std::uint64_t id = 0;
  static inline std::atomic<std::uint64_t> next_id{0};

  /// Candidates for the k-neighbourhoods of points near a centre c: the cache_size nearest points
  /// of c. For x with |x - c| = s, every point outside the cache is at least R_K - s away from x,
  /// so if the k-th nearest candidate is closer than that, the k nearest candidates are the true
  /// k nearest neighbours of x. Evaluation is then identical to a fresh query.
  struct NeighbourCache {
    std::uint64_t owner = 0;  ///< id of the surface the candidates belong to
    Vec3 center = Vec3::Constant(std::numeric_limits<Scalar>::quiet_NaN());
    Scalar radius = -1;  ///< distance of the farthest candidate from the centre
    bool complete = false;  ///< the cache holds the whole point set
    std::vector<Index> candidates;
    std::vector<Scalar> d2;
    /// The candidates' positions and normals, contiguous (slot order = kd-tree result order), so
    /// that the many evaluations between two refills read no scattered memory.
    std::vector<Vec3> positions;
    std::vector<Vec3> normals;
    /// Every candidate, sorted by (d2, index) at the last evaluation point. Successive points of
    /// an iteration are close, so the order barely changes and re-sorting it is nearly linear;
    /// the order is total, so the result does not depend on the previous order.
    std::vector<Neighbour> sorted;
  };

  /// Refills the cache at x. `bound`: a squared distance from x within which cache_size points
  /// are known to lie (the old candidates' farthest), which speeds the query up; infinity if none.
  void fill(NeighbourCache& cache, const Vec3& x,
            Scalar bound = std::numeric_limits<Scalar>::infinity()) const {
    index.knn_within(x, cache_size, bound, cache.candidates, cache.d2);
    cache.center = x;
    cache.complete = cache.candidates.size() >= points.size();
    cache.radius = cache.d2.empty() ? 0 : std::sqrt(cache.d2.back());
    const std::size_t m = cache.candidates.size();
    cache.positions.resize(m);
    cache.sorted.resize(m);
    for (std::size_t i = 0; i < m; ++i) {
      cache.positions[i] = points.positions[cache.candidates[i]];
      cache.sorted[i] = {0, cache.candidates[i], std::uint32_t(i)};
    }
    if (points.has_normals()) {
      cache.normals.resize(m);
      for (std::size_t i = 0; i < m; ++i) cache.normals[i] = points.normals[cache.candidates[i]];
    } else {
      cache.normals.clear();
    }
  }

  /// Sorted k-neighbourhood of x from the cache, refilling it when it cannot vouch for x.
  const Neighbour* neighbours(NeighbourCache& cache, const Vec3& x) const {
    // The farthest old candidate from x: the cache_size nearest of x lie within it, which the
    // refill's kd-tree query prunes by (20-30 % faster when x has moved a little).
    Scalar farthest = std::numeric_limits<Scalar>::infinity();
    for (int attempt = 0; attempt < 2; ++attempt) {
      if (attempt == 1 || !(cache.radius >= 0)) fill(cache, x, farthest);
      Neighbour* nb = cache.sorted.data();
      const std::size_t m = cache.sorted.size();
      const std::size_t kk = std::min(k, m);
      const Scalar shift = (x - cache.center).norm();
      // Whether at least kk candidates lie within radius - shift of x, with a relative margin of
      // 1e-9: if not, certainly fewer do, so the exact test below (k-th distance + shift < radius)
      // would fail too. Counted in the pass that computes the distances, where that test needs
      // the candidates sorted first; most refills are decided here, without the sort, which is
      // quadratic when the query has jumped from the last evaluation point to a new one.
      const Scalar within = cache.radius - shift;
      const Scalar within2 = within > 0 ? within * within * (1 + Scalar(1e-9)) : Scalar(-1);
      Scalar max_d2 = 0;
      std::size_t inside = 0;
      for (std::size_t i = 0; i < m; ++i) {
        nb[i].d2 = (cache.positions[nb[i].slot] - x).squaredNorm();
        max_d2 = std::max(max_d2, nb[i].d2);
        inside += nb[i].d2 < within2;
      }
      if (m == cache_size) farthest = max_d2;
      if (attempt == 0 && !cache.complete && !(inside >= kk)) {
        continue;  // the cache cannot vouch for x: refill without sorting candidates for nothing
      }
      // Insertion sort: nearly linear on the previous evaluation's order.
      for (std::size_t i = 1; i < m; ++i) {
        if (!(nb[i] < nb[i - 1])) continue;
        const Neighbour moving = nb[i];
        std::size_t j = i;
        do {
          nb[j] = nb[j - 1];
          --j;
        } while (j > 0 && moving < nb[j - 1]);
        nb[j] = moving;
      }
      if (cache.complete) return nb;
      if (std::sqrt(nb[kk - 1].d2) + shift < cache.radius) return nb;
    }
    return cache.sorted.data();  // freshly filled at x: exact by construction
  }

  LocalFrame frame(NeighbourCache& cache, const Vec3& x, bool with_covariance,
                   const Vec3& hint) const {
    const Neighbour* nb = neighbours(cache, x);
    return evaluate_frame(x, cache.positions.data(),
                          cache.normals.empty() ? nullptr : cache.normals.data(), nb,
                          std::min(k, cache.sorted.size()), options.support_fraction,
                          weighted_average, with_covariance, hint);
  }

  /// The calling thread's cache, kept across calls on the same surface: consecutive queries
  /// (n(r) then the Eq. 15 intersection from r, say) usually need no new kd-tree query. The
  /// validity test makes reuse exact, so results never depend on the call history.
  NeighbourCache& thread_cache() const {
    thread_local NeighbourCache cache;
    if (cache.owner != id) {
      cache.owner = id;
      cache.radius = -1;
    }
    return cache;
  }
};

MlsSurface::MlsSurface(const PointSet& points, const MlsOptions& options)
    : impl_(std::make_unique<Impl>(points, nullptr, options)) {}

MlsSurface::MlsSurface(const PointSet& points, std::shared_ptr<const KnnIndex> index,
                       const MlsOptions& options) {
  if (!index || &index->positions() != &points.positions) {
    throw InvalidInput("MlsSurface: the shared kd-tree must index this point set's positions");
  }
  impl_ = std::make_unique<Impl>(points, std::move(index), options);
}
MlsSurface::~MlsSurface() = default;
MlsSurface::MlsSurface(MlsSurface&&) noexcept = default;
MlsSurface& MlsSurface::operator=(MlsSurface&&) noexcept = default;

LocalFrame MlsSurface::frame(const Vec3& x, bool with_covariance,
                             const Vec3& orientation_hint) const {
  if (impl_->points.empty()) return {};
  Impl::NeighbourCache& cache = impl_->thread_cache();
  return impl_->frame(cache, x, with_covariance, orientation_hint);
}

void MlsSurface::neighbourhood(const Vec3& x, std::vector<Index>& indices,
                               std::vector<Scalar>& squared_distances) const {
  indices.clear();
  squared_distances.clear();
  if (impl_->points.empty()) return;
  Impl::NeighbourCache& cache = impl_->thread_cache();
  const Neighbour* nb = impl_->neighbours(cache, x);
  const std::size_t count = std::min(impl_->k, cache.sorted.size());
  indices.resize(count);
  squared_distances.resize(count);
  for (std::size_t i = 0; i < count; ++i) {
    indices[i] = nb[i].index;
    squared_distances[i] = nb[i].d2;
  }
}

ProjectionResult MlsSurface::project(const Vec3& p, ProjectionKind kind) const {
  ProjectionResult result;
  result.point = p;
  if (impl_->points.empty() || !p.allFinite()) return result;
  Impl::NeighbourCache& cache = impl_->thread_cache();
  Vec3 x = p;
  LocalFrame f = impl_->frame(cache, x, false, Vec3::Zero());
  const int max_iterations = std::max(1, impl_->options.max_projection_iterations);
  const bool accelerate =
      impl_->options.accelerate_projection && kind == ProjectionKind::kAlmostOrthogonal;
  // Anderson acceleration (Walker and Ni 2011) over the last kAndersonMemory iterates, while the
  // residual decreases: x_{i+1} = F(x_i) - sum_j gamma_j (F(x_{i-j+1}) - F(x_{i-j})), gamma
  // minimizing the linearized residual. The fixed point is the same; the last step below is
  // always a plain F(x_i), so q lies on the plane of n(x_i) as without acceleration.
  // F(x_{i-1}), F(x_{i-1}) - x_{i-1}, ...; zero-filled only so that no compiler sees them read
  // uninitialized (`stored` counts the valid ones).
  Vec3 maps[kAndersonMemory] = {Vec3::Zero(), Vec3::Zero()};
  Vec3 residuals[kAndersonMemory] = {Vec3::Zero(), Vec3::Zero()};
  int stored = 0;
  const int memory = std::clamp(impl_->options.anderson_memory, 1, kAndersonMemory);
  Scalar previous_step = std::numeric_limits<Scalar>::infinity();
  for (int it = 1; it <= max_iterations; ++it) {
    Vec3 mapped;
    if (kind == ProjectionKind::kAlmostOrthogonal) {
      // Project the original point onto the plane (a(x_i), n(x_i)).
      mapped = p - f.normal.dot(p - f.centroid) * f.normal;
    } else {
      mapped = x - f.implicit * f.normal;
    }
    const Vec3 residual = mapped - x;
    const Scalar step = residual.norm();
    if (!(step < previous_step)) stored = 0;  // the linear model failed: start it anew
    Vec3 next = mapped;
    if (accelerate && stored > 0 &&
        step > impl_->options.projection_tolerance * std::max(f.h, Scalar(1e-300))) {
      next = anderson_step(mapped, residual, maps, residuals, stored);
    }
    for (int j = kAndersonMemory - 1; j > 0; --j) {
      maps[j] = maps[j - 1];
      residuals[j] = residuals[j - 1];
    }
    maps[0] = mapped;
    residuals[0] = residual;
    stored = std::min(stored + 1, memory);
    previous_step = step;
    x = next;
    f = impl_->frame(cache, x, false, Vec3::Zero());
    result.iterations = it;
    if (step <= impl_->options.projection_tolerance * std::max(f.h, Scalar(1e-300))) {
      result.converged = true;
      break;
    }
  }
  result.point = x;
  result.normal = f.normal;
  return result;
}

IntersectionResult MlsSurface::intersect_line(const Vec3& origin, const Vec3& direction,
                                              Scalar t0) const {
  if (impl_->points.empty() || !origin.allFinite() || !(direction.squaredNorm() > 0)) {
    IntersectionResult result;
    result.point = origin;
    return result;
  }
  return detail::intersect_line(detail::TracedSurface(*this, origin, nullptr), origin,
                                direction.normalized(), t0);
}

const PointSet& MlsSurface::points() const { return impl_->points; }
const KnnIndex& MlsSurface::index() const { return impl_->index; }
const MlsOptions& MlsSurface::options() const { return impl_->options; }
bool MlsSurface::uses_weighted_average() const { return impl_->weighted_average; }

Scalar mean_knn_radius(const KnnIndex& index, std::size_t k) { return index.mean_knn_radius(k); }

}  // namespace mps
