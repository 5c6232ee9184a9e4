#pragma once
// The weighted centroid (Eq. 3) and covariance (Eq. 1) of one k-neighbourhood, with the kernel of
// MlsSurface (mls.h): phi(d) = exp(-d^2/h^2) - exp(-R^2/h^2), R the distance to the k-th
// neighbour, h = support_fraction * R. Internal to mps_core. covariance_normals and the clustering
// refinement test use it; the arithmetic is written in the same order as mls.cpp's evaluate_frame
// so that a level's covariance normals equal the MLS covariance normal at its points to the bit
// (normals_test checks this against MlsSurface).

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <vector>

#include "mps/knn.h"
#include "mps/types.h"

#if MPS_HAVE_LIBMVEC
#include <emmintrin.h>
/// glibc's libmvec: exp of two doubles (SSE2 ABI), the variant GCC calls when it vectorizes exp.
extern "C" __m128d _ZGVbN2v_exp(__m128d);
#endif

namespace mps::detail {

/// One neighbour of a query: its squared distance, recomputed by the caller (never taken from the
/// kd-tree, so that a cached and a fresh evaluation at the same x agree to the last bit), its index
/// in the point set, and where the caller keeps a contiguous copy of the candidates' coordinates
/// (MlsSurface's neighbour cache), its slot there. Sorted by distance then index, as KnnIndex
/// promises.
struct Neighbour {
  Scalar d2;
  Index index;
  std::uint32_t slot = 0;
  bool operator<(const Neighbour& o) const { return d2 < o.d2 || (d2 == o.d2 && index < o.index); }
};
static_assert(sizeof(Neighbour) == 16, "the slot fills the padding after the index");

/// MlsSurface sums over at most this many neighbours; so do we.
inline constexpr std::size_t kMaxNeighbours = 256;

/// The min(k, n, 256) nearest neighbours of x in `index`, sorted, distances recomputed.
inline void gather_neighbours(const KnnIndex& index, const Vec3& x, std::size_t k,
                              std::vector<Index>& scratch_indices, std::vector<Scalar>& scratch_d2,
                              std::vector<Neighbour>& out) {
  const std::size_t kk = std::max<std::size_t>(1, std::min(k, kMaxNeighbours));
  index.knn(x, kk, scratch_indices, scratch_d2);
  const std::vector<Vec3>& positions = index.positions();
  out.resize(scratch_indices.size());
  for (std::size_t i = 0; i < scratch_indices.size(); ++i) {
    const Index j = scratch_indices[i];
    out[i] = {(positions[j] - x).squaredNorm(), j};
  }
  std::sort(out.begin(), out.end());
}

/// The kernel of mls.h over a sorted neighbourhood nb[0..n) whose k-th neighbour is at squared
/// distance r2: weights[i] = exp(-d_i^2/h^2) - exp(-r2/h^2), clamped at 0; uniform weights when
/// they all vanish (every neighbour at one distance, or all at x). Returns their sum. MlsSurface
/// and the fits below share it, so a level's surface and its covariance normals weigh their
/// neighbours identically, to the bit.
inline Scalar kernel_weights(const Neighbour* nb, std::size_t n, Scalar r2, Scalar h,
                             Scalar* weights) {
  Scalar wsum = 0;
  if (r2 > 0) {
    const Scalar s = 1 / (h * h);
#if MPS_HAVE_LIBMVEC
    // exp two at a time (glibc's vector exp, within 4 ulp of std::exp): 12 weights take 20 ns
    // instead of 45, and they are a tenth of an MLS evaluation. Every caller (the surface, the
    // level normals, the clustering test) goes through here, so they still agree to the bit.
    // The tail exp(-s r2) is the last weight's own exp when the k-th neighbour is the last one
    // summed (always, but past 256 neighbours), else it shares the call of an odd last weight.
    const __m128d minus_s = _mm_set1_pd(-s);
    std::size_t i = 0;
    for (; i + 2 <= n; i += 2) {
      const __m128d d2 = _mm_set_pd(nb[i + 1].d2, nb[i].d2);
      _mm_storeu_pd(weights + i, _ZGVbN2v_exp(_mm_mul_pd(minus_s, d2)));
    }
    Scalar tail = 0;
    const bool tail_is_last = n > 0 && nb[n - 1].d2 == r2;
    if (i < n || !tail_is_last) {
      Scalar pair[2];
      const Scalar last = i < n ? nb[i].d2 : r2;
      _mm_storeu_pd(pair, _ZGVbN2v_exp(_mm_mul_pd(minus_s, _mm_set_pd(r2, last))));
      if (i < n) weights[i] = pair[0];
      tail = pair[1];
    } else {
      tail = weights[n - 1];
    }
    for (i = 0; i < n; ++i) {
      weights[i] = std::max(Scalar(0), weights[i] - tail);
      wsum += weights[i];
    }
#else
    const Scalar tail = std::exp(-s * r2);
    for (std::size_t i = 0; i < n; ++i) {
      weights[i] = std::max(Scalar(0), std::exp(-s * nb[i].d2) - tail);
      wsum += weights[i];
    }
#endif
  }
  if (!(wsum > 0)) {
    for (std::size_t i = 0; i < n; ++i) weights[i] = 1;
    wsum = Scalar(n);
  }
  return wsum;
}

struct CovarianceFit {
  Vec3 centroid = Vec3::Zero();  ///< a(x), Eq. 3
  Vec3 normal = Vec3::UnitZ();   ///< smallest eigenvector (unoriented), unit
  Scalar lambda0 = 0;            ///< smallest eigenvalue
  Scalar lambda1 = 0;            ///< middle eigenvalue
  Scalar radius = 0;             ///< distance to the k-th neighbour
};

/// Eq. 1 at x over the sorted neighbourhood nb[0..count). Without `with_normal` only the
/// eigenvalues are computed (the same values: Eigen finds them before, and apart from, the
/// eigenvectors), and `normal` stays UnitZ.
inline CovarianceFit weighted_covariance_fit(const Vec3& x, const std::vector<Vec3>& positions,
                                             const Neighbour* nb, std::size_t count,
                                             Scalar support_fraction, bool with_normal = true) {
  CovarianceFit fit;
  fit.centroid = x;
  if (count == 0) return fit;
  const std::size_t n = std::min(count, kMaxNeighbours);
  const Scalar r2 = nb[count - 1].d2;
  fit.radius = std::sqrt(r2);
  const Scalar h = support_fraction * fit.radius;
  Scalar weights[kMaxNeighbours];
  const Scalar wsum = kernel_weights(nb, n, r2, h, weights);
  // Offsets relative to x keep the sums well conditioned far from the origin.
  Vec3 centroid_offset = Vec3::Zero();
  for (std::size_t i = 0; i < n; ++i) centroid_offset += weights[i] * (positions[nb[i].index] - x);
  centroid_offset /= wsum;
  fit.centroid = x + centroid_offset;
  Mat3 cov = Mat3::Zero();
  for (std::size_t i = 0; i < n; ++i) {
    const Vec3 y = positions[nb[i].index] - x - centroid_offset;
    cov.noalias() += weights[i] * (y * y.transpose());
  }
  cov /= wsum;
  // computeDirect (closed form) as MlsSurface; normals_test bounds its error against the
  // iterative solver.
  Eigen::SelfAdjointEigenSolver<Mat3> eig;
  eig.computeDirect(cov, with_normal ? Eigen::ComputeEigenvectors : Eigen::EigenvaluesOnly);
  fit.lambda0 = eig.eigenvalues()(0);
  fit.lambda1 = eig.eigenvalues()(1);
  if (!with_normal) return fit;
  Vec3 normal = eig.eigenvectors().col(0);
  if (!(normal.squaredNorm() > 0.5) || !normal.allFinite()) normal = Vec3::UnitZ();
  fit.normal = normal;
  return fit;
}

}  // namespace mps::detail
