#include "mps/synthesis.h"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "base_triangle.h"
#include "line_intersection.h"
#include "spatial_order.h"
#include "mps/error.h"
#include "mps/normals.h"
#include "synthesis_internal.h"

// Synthesis of one level, Section 5: for each detail tuple (Eq. 6),
//   r = (1 - beta1 - beta2) p_t0 + beta1 p_t1 + beta2 p_t2     (step 2, NOTES' signs)
//   q = line (r, n(r)) meets S_{P^{l-1}} (Eq. 15)             (step 3, exact variant)
//     or q = r + delta_tilde n(r)                              (step 3, fast variant)
//   p = q + delta n(q), delta rescaled by the area or length of T' and by the band factor (step 4)
// then covariance normals (Eq. 1) of the new points, oriented like n(q). Points are independent:
// the loop is parallel and the result does not depend on the thread count.

namespace mps {


Mat3 correction_frame(const Vec3& p0, const Vec3& p1, const Vec3& p2) {
  const Vec3 a = p1 - p0, b = p2 - p0;
  const Scalar la = a.norm(), lb = b.norm(), lc = (p2 - p1).norm();
  const Vec3 c = a.cross(b);
  const Scalar longest = std::max({la, lb, lc});
  Mat3 frame;
  if (c.norm() > 1e-12 * longest * longest && la > 0) {
    const Vec3 n = c.normalized();
    const Vec3 e1 = a / la;
    frame.col(0) = e1;
    frame.col(1) = n.cross(e1);
    frame.col(2) = n;
    frame *= (la + lb + lc) / 3;
  } else {
    frame = Mat3::Identity() * (longest > 0 ? longest : Scalar(1));
  }
  return frame;
}

detail::SynthesizedPoint detail::synthesize_point(const MlsSurface& coarse,
                                                  const DetailLevel& details, std::size_t i,
                                                  const LevelSynthesisOptions& options,
                                                  bool traced) {
  const std::vector<Vec3>& coarse_positions = coarse.points().positions;
  const auto& t = details.triangles[i];
  const Vec3& p0 = coarse_positions[t[0]];
  const Vec3& p1 = coarse_positions[t[1]];
  const Vec3& p2 = coarse_positions[t[2]];
  const Scalar beta1 = details.beta1[i];
  const Scalar beta2 = details.beta2[i];
  const Vec3 r = (1 - beta1 - beta2) * p0 + beta1 * p1 + beta2 * p2;
  SynthesizedPoint out;
  out.r = r;
  // The triangle's vertices are read too (r, the scaling and the correction frame).
  if (traced) out.extent = std::max({(p0 - r).norm(), (p1 - r).norm(), (p2 - r).norm()});
  const detail::TracedSurface surface(coarse, r, traced ? &out.extent : nullptr);
  const Vec3 normal_r = surface.frame(r).normal;
  const bool fast = options.variant == SynthesisVariant::kFast;

  if (!fast) {
    // Eq. 15 on the line (r, n(r)). It starts from r + delta_tilde n(r) when delta_tilde is
    // stored rather than from r: the same line, but the iteration then settles on the crossing
    // of S near the analysed q, not on another sheet of a thin or multi-layered part. Under a
    // deformation it is still the crossing nearest the fast variant's estimate.
    const Scalar t0 = details.has_delta_tilde() ? Scalar(details.delta_tilde[i]) : 0;
    const IntersectionResult hit = detail::intersect_line(surface, r, normal_r, t0);
    out.q = hit.point;
    out.normal_q = hit.normal;
    out.converged = hit.converged;
  }
  if (fast || !out.q.allFinite() || !out.normal_q.allFinite()) {
    // The fast variant, and the fallback of a diverged intersection (never a NaN).
    const Scalar offset = details.has_delta_tilde() ? Scalar(details.delta_tilde[i]) : 0;
    out.q = r + offset * normal_r;
    out.normal_q = surface.frame(out.q).normal;
    if (!fast) out.converged = false;
  }
  const Scalar delta = Scalar(details.delta[i]) * options.band_factor *
                       detail::detail_scale(p0, p1, p2, options.scaling);
  out.p = out.q + delta * out.normal_q;
  return out;
}

float detail::rounded_up_reach(Scalar reach) {
  // A relative margin far above the rounding of the distances that decide a k-neighbourhood
  // (the kd-tree's and MlsSurface's sums differ in the last bits).
  if (!(reach >= 0) || !std::isfinite(reach)) return std::numeric_limits<float>::infinity();
  const Scalar widened = reach * (1 + Scalar(1e-6)) + std::numeric_limits<Scalar>::min();
  float f = static_cast<float>(widened);
  if (!(Scalar(f) >= widened)) f = std::nextafter(f, std::numeric_limits<float>::infinity());
  return f;
}

std::size_t detail::synthesize_positions(const MlsSurface& coarse, const DetailLevel& details,
                                         const LevelSynthesisOptions& options,
                                         std::vector<Vec3>& positions,
                                         std::vector<Vec3>* base_points,
                                         std::vector<Vec3>& normals_q) {
  positions.resize(details.size());
  return synthesize_points(coarse, details, options, nullptr, positions, base_points, normals_q,
                           nullptr);
}

std::size_t detail::synthesize_points(const MlsSurface& coarse, const DetailLevel& details,
                                      const LevelSynthesisOptions& options,
                                      const std::vector<Index>* which,
                                      std::vector<Vec3>& positions,
                                      std::vector<Vec3>* base_points,
                                      std::vector<Vec3>& normals_q, std::vector<float>* reach) {
  const std::size_t n = details.size();
  const std::vector<Vec3>& coarse_positions = coarse.points().positions;
  if (details.beta1.size() != n || details.beta2.size() != n || details.delta.size() != n ||
      (details.has_delta_tilde() && details.delta_tilde.size() != n)) {
    throw InvalidInput("synthesize_level: detail arrays of different sizes");
  }
  if (options.variant == SynthesisVariant::kFast && !details.has_delta_tilde() && n > 0) {
    throw InvalidInput("synthesize_level: the fast variant needs stored delta_tilde");
  }
  if (!std::isfinite(options.band_factor)) {
    throw InvalidInput("synthesize_level: non-finite band factor");
  }
  const std::size_t m = details.corrected.size();
  if (details.correction.size() != m ||
      (!details.fast_correction.empty() && details.fast_correction.size() != m)) {
    throw InvalidInput("synthesize_level: correction arrays of different sizes");
  }
  for (std::size_t j = 0; j < m; ++j) {
    if (details.corrected[j] >= n || (j > 0 && details.corrected[j] <= details.corrected[j - 1])) {
      throw InvalidInput("synthesize_level: corrected point indices not ascending within the level");
    }
  }
  const bool fast = options.variant == SynthesisVariant::kFast;
  if (fast && m > 0 && details.fast_correction.empty()) {
    throw InvalidInput("synthesize_level: the fast variant needs its corrections");
  }
  const std::size_t coarse_size = coarse_positions.size();
  const std::size_t count = which ? which->size() : n;
  for (std::size_t j = 0; j < count; ++j) {
    const std::size_t i = which ? (*which)[j] : j;
    if (i >= n) throw InvalidInput("synthesize_level: detail index out of range");
    const auto& t = details.triangles[i];
    if (t[0] >= coarse_size || t[1] >= coarse_size || t[2] >= coarse_size) {
      throw InvalidInput(
          "synthesize_level: triangle index " + std::to_string(std::max({t[0], t[1], t[2]})) +
          " out of range of the coarse level (" + std::to_string(coarse_size) + " points)");
    }
  }
  if (positions.size() != n || (reach && reach->size() != n)) {
    throw InvalidInput("synthesize_level: output arrays of another size than the level");
  }

  if (base_points) base_points->resize(n);
  normals_q.resize(count);
  std::vector<std::uint8_t> failed(count, 0);
  const std::vector<std::array<DetailScalar, 3>>& corrections =
      fast ? details.fast_correction : details.correction;

  // Details grouped by their first base vertex: consecutive r are close, so MlsSurface's
  // neighbour cache often serves the next one without a kd-tree query.
  const std::vector<Index> order = detail::grouped_order(coarse_size, count, [&](std::size_t j) {
    return details.triangles[which ? (*which)[j] : j][0];
  });
  // A few hundred points (an incremental step's) take less than a parallel region costs on a
  // loaded machine.
#pragma omp parallel for schedule(dynamic, 512) if (count > options.parallel_min_points)
  for (std::ptrdiff_t signed_j = 0; signed_j < static_cast<std::ptrdiff_t>(count); ++signed_j) {
    const std::size_t j = order[static_cast<std::size_t>(signed_j)];
    const std::size_t i = which ? (*which)[j] : j;
    const SynthesizedPoint s = synthesize_point(coarse, details, i, options, reach != nullptr);
    positions[i] = s.p;
    if (m > 0) {
      const auto found = std::lower_bound(details.corrected.begin(), details.corrected.end(),
                                          static_cast<Index>(i));
      if (found != details.corrected.end() && *found == i) {
        const auto& t = details.triangles[i];
        positions[i] = add_correction(
            s.p, correction_frame(coarse_positions[t[0]], coarse_positions[t[1]],
                                  coarse_positions[t[2]]),
            corrections[std::size_t(found - details.corrected.begin())], options.band_factor);
      }
    }
    // Every coarse point read lies within s.extent of r, so within this of p.
    if (reach) (*reach)[i] = rounded_up_reach(s.extent + (positions[i] - s.r).norm());
    if (base_points) (*base_points)[i] = s.q;
    normals_q[j] = s.normal_q;
    failed[j] = s.converged ? 0 : 1;
  }
  std::size_t failures = 0;
  for (const std::uint8_t f : failed) failures += f;
  return failures;
}

std::shared_ptr<const KnnIndex> detail::synthesized_normals(PointSet& points,
                                                            const std::vector<Vec3>& normals_q,
                                                            std::size_t normal_k) {
  // Section 5: normals by covariance (Eq. 1) on the new points, oriented like n(q).
  if (points.empty()) {
    points.normals.clear();
    return nullptr;
  }
  auto index = std::make_shared<const KnnIndex>(points.positions);
  points.normals = covariance_normals(points.positions, *index, normals_q, normal_k);
  return index;
}

LevelSynthesis synthesize_level(const MlsSurface& coarse, const DetailLevel& details,
                                const LevelSynthesisOptions& options) {
  LevelSynthesis out;
  std::vector<Vec3> normals_q;
  out.intersection_failures = detail::synthesize_positions(coarse, details, options,
                                                           out.points.positions, &out.base_points,
                                                           normals_q);
  detail::synthesized_normals(out.points, normals_q, options.normal_k);
  return out;
}

}  // namespace mps
