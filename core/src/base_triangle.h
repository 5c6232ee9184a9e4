#pragma once
// Base-triangle selection of Section 4.2.2 (internal to mps_core): three points of the coarser
// level P^{l-1} around q = Psi(p), chosen on the reference plane H through q normal to n(q).

#include <Eigen/Geometry>
#include <array>
#include <cstddef>
#include <vector>

#include "mps/details.h"
#include "mps/knn.h"
#include "mps/mls.h"
#include "mps/types.h"

namespace mps::detail {

struct BaseTriangleOptions {
  /// k of N(q) (the MLS k of the coarser level).
  std::size_t k = 12;
  /// The paper's relative tolerance epsilon of the candidate filter (0.1).
  Scalar filter_epsilon = 0.1;
  /// Radius of the sphere-neighbourhood retry: the mean k-neighbourhood radius of P^{l-1}.
  Scalar sphere_radius = 0;
  /// Beyond the paper: before the boundary rule, the regular case once more on the wide_k nearest
  /// points, keeping those up to 60 degrees off H (0 or <= k: no such retry). Where the coarser
  /// level is sampled in rows much denser along than across (remeshed or anisotropic models),
  /// N(q) and the sphere can hold one row only and fake a boundary, and near a sharp fold the
  /// enclosing points lie beyond it; the wider neighbourhood reaches both.
  std::size_t wide_k = 0;
  /// The candidates the wide retry keeps: up to acos(1 / (1 + wide_elevation)) off H.
  Scalar wide_elevation = 1;
  /// |n_T^T n(q)| of a usable triangle (DetailOptions::min_triangle_cosine).
  Scalar min_normal_cosine = 0.5;
  /// DetailOptions::sliver_area.
  Scalar sliver_area = 1e-6;
  /// Candidates of the exhaustive search of an enclosing triangle; below 3, no such search
  /// (DetailOptions::exhaustive_candidates).
  std::size_t exhaustive_limit = 24;
};

/// From the detail options, for the coarser level of `surface` (its k; the sphere radius is the
/// caller's).
BaseTriangleOptions base_triangle_options(const DetailOptions& options, std::size_t k);

struct BaseTriangle {
  std::array<Index, 3> vertices{0, 0, 0};
  bool boundary_case = false;  ///< chosen by the boundary rule (Figure 4d)
  /// The regular case succeeded only on a wider neighbourhood: the sphere, or the wide_k nearest.
  bool sphere_retry = false;
  /// Found by the exhaustive search of an enclosing triangle (beyond the paper).
  bool exhaustive = false;
  /// No rule found three usable candidates: the vertices are the nearest points of N(q) (repeated
  /// when the coarse level has fewer than 3 points); the caller checks the area.
  bool fallback = false;
};

/// Reusable buffers of one worker thread (no allocation per point once warm).
struct BaseTriangleScratch {
  struct Candidate {
    Index index = 0;
    Scalar x = 0;  ///< coordinates of the projection on H, in a basis of H
    Scalar y = 0;
    Scalar z = 0;      ///< height above H
    Scalar rho = 0;    ///< distance of the projection from q
    Scalar angle = 0;  ///< angle around q, from the fan's first vertex
  };
  std::vector<Index> indices;         ///< N(q)
  std::vector<Index> sphere_indices;  ///< the sphere neighbourhood of the retry
  std::vector<Scalar> squared_distances;
  std::vector<Candidate> candidates;
  std::vector<Candidate> fan;
  /// A triangle of alternative_triangles(), with its score (lower is better).
  struct ScoredTriangle {
    Scalar score = 0;
    bool encloses = false;  ///< encloses q in projection on H
    std::array<Index, 3> vertices{0, 0, 0};
  };
  std::vector<ScoredTriangle> scored;     ///< every triangle of the candidates
  std::vector<ScoredTriangle> enclosing;  ///< those that enclose q
};

/// Candidates whose projection on H is closer to q than this fraction of the neighbourhood's
/// radius have no usable angle around q (a rounding guard: q itself, or a duplicate).
constexpr Scalar kCoincident = 1e-9;

/// Candidates by distance from q in projection, then index.
inline bool by_distance(const BaseTriangleScratch::Candidate& a,
                        const BaseTriangleScratch::Candidate& b) {
  return a.rho < b.rho || (a.rho == b.rho && a.index < b.index);
}
using Candidate = BaseTriangleScratch::Candidate;

using ::mps::detail_scale;  // details.h

/// Selects T for q with reference normal n (unit) among the points of `surface` (P^{l-1}). N(q)
/// is surface.neighbourhood(q): right after Psi(p) = q, the MLS neighbour cache holds it, and no
/// kd-tree query is needed. options.k must be the surface's k.
BaseTriangle select_base_triangle(const MlsSurface& surface, const Vec3& q, const Vec3& n,
                                  const BaseTriangleOptions& options, BaseTriangleScratch& scratch);

/// Further triangles for a point whose non-orthogonal projection did not converge on the first
/// (beyond the paper, which only jitters): non-sliver triangles (n_T within acos(min_cosine) of
/// n) of the nearest points of q, unfiltered, whose plane passes closest to q along n (relative to
/// the neighbourhood's radius). Where the normals of the coarse surface turn fast (noise, layers,
/// creases) the curve of points whose normal line passes through q stays short, and only a plane
/// near q meets it: there r is close to q and Eq. 11 contracts. The first half of the list holds
/// triangles that enclose q in projection on H, the rest the lowest of all.
void alternative_triangles(const KnnIndex& index, const Vec3& q, const Vec3& n,
                           const BaseTriangleOptions& options,
                           const AlternativeTriangleSearch& search,
                           BaseTriangleScratch& scratch, std::vector<std::array<Index, 3>>& out);

}  // namespace mps::detail
