#pragma once
// The two halves of synthesize_level (synthesis.h), for synthesize_levels: it synthesizes each
// level into its final place and keeps the kd-tree of its normals for the next level's MLS
// surface (a KnnIndex references its positions vector, so the tree must be built where the
// positions stay). Internal to mps_core.

#include <cstddef>
#include <memory>
#include <vector>

#include "mps/knn.h"
#include "mps/synthesis.h"

namespace mps::detail {

using ::mps::correction_frame;  // synthesis.h

/// One detail synthesized by steps 2-4 of Section 5, its correction not yet added.
struct SynthesizedPoint {
  Vec3 p = Vec3::Zero();         ///< q + f delta n(q)
  Vec3 q = Vec3::Zero();         ///< on S_{P^{l-1}} (the exact variant), or r + delta_tilde n(r)
  Vec3 normal_q = Vec3::UnitZ();
  Vec3 r = Vec3::Zero();         ///< the base point on T
  /// When traced: the radius about r of a ball holding every point of P^{l-1} that this
  /// computation read (the triangle's vertices and every k-neighbourhood of an MLS frame); NaN
  /// or infinite when a distance was. 0 when not traced.
  Scalar extent = 0;
  bool converged = true;         ///< Eq. 15 met its tolerance (always true for kFast)
};

/// Detail i of `details` over `coarse`, as synthesize_level computes it before the correction.
/// The caller has checked the triangle indices. `traced` fills SynthesizedPoint::extent.
SynthesizedPoint synthesize_point(const MlsSurface& coarse, const DetailLevel& details,
                                  std::size_t i, const LevelSynthesisOptions& options,
                                  bool traced = false);

/// `reach` as a float at least reach (1 + 1e-6): a bound a dependency test can trust; +inf for
/// NaN, infinite or negative values.
float rounded_up_reach(Scalar reach);

/// p' + f F c: the synthesized point with its correction c in frame F (correction_frame).
inline Vec3 add_correction(const Vec3& p, const Mat3& frame, const std::array<DetailScalar, 3>& c,
                           Scalar band_factor) {
  return p + band_factor * (frame * Vec3(Scalar(c[0]), Scalar(c[1]), Scalar(c[2])));
}

/// Steps 2-4 of Section 5 for every detail: P^l into `positions`, q into `base_points` (when not
/// null) and n(q) into `normals_q`. Returns the count of failed Eq. 15 intersections. Throws as
/// synthesize_level.
std::size_t synthesize_positions(const MlsSurface& coarse, const DetailLevel& details,
                                 const LevelSynthesisOptions& options,
                                 std::vector<Vec3>& positions, std::vector<Vec3>* base_points,
                                 std::vector<Vec3>& normals_q);

/// synthesize_positions for the details `which` (every detail when null): positions[i] (sized to
/// the level by the caller; the others are left alone), base_points[i], normals_q[j] for the j-th
/// of `which`, and with `reach` (sized to the level) reach[i]: rounded_up_reach of the radius
/// about the synthesized point of a ball that holds every point of P^{l-1} its synthesis read.
/// Each point is computed by the same code whatever `which` holds, so its result is the one full
/// synthesis gives.
std::size_t synthesize_points(const MlsSurface& coarse, const DetailLevel& details,
                              const LevelSynthesisOptions& options,
                              const std::vector<Index>* which, std::vector<Vec3>& positions,
                              std::vector<Vec3>* base_points, std::vector<Vec3>& normals_q,
                              std::vector<float>* reach);

/// The covariance normals of the synthesized `points` (k = normal_k), oriented like normals_q.
/// Returns the kd-tree built over points.positions for them (null when empty).
std::shared_ptr<const KnnIndex> synthesized_normals(PointSet& points,
                                                    const std::vector<Vec3>& normals_q,
                                                    std::size_t normal_k);

}  // namespace mps::detail
