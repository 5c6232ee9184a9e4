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

/// Steps 2-4 of Section 5 for every detail: P^l into `positions`, q into `base_points` (when not
/// null) and n(q) into `normals_q`. Returns the count of failed Eq. 15 intersections. Throws as
/// synthesize_level.
std::size_t synthesize_positions(const MlsSurface& coarse, const DetailLevel& details,
                                 const LevelSynthesisOptions& options,
                                 std::vector<Vec3>& positions, std::vector<Vec3>* base_points,
                                 std::vector<Vec3>& normals_q);

/// The covariance normals of the synthesized `points` (k = normal_k), oriented like normals_q.
/// Returns the kd-tree built over points.positions for them (null when empty).
std::shared_ptr<const KnnIndex> synthesized_normals(PointSet& points,
                                                    const std::vector<Vec3>& normals_q,
                                                    std::size_t normal_k);

}  // namespace mps::detail
