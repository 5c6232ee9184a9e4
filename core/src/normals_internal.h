#pragma once
// Normal estimation pieces that analysis shares between stages. Internal to mps_core.

#include <cstddef>
#include <cstdint>
#include <vector>

#include "mps/normals.h"

namespace mps::detail {

/// estimate_normals, also returning each point's covariance normal before orientation (the
/// eigenvector as the fit returns it) in `raw_normals` when it is not null.
void estimate_normals(PointSet& points, const NormalEstimationOptions& options,
                      std::vector<Vec3>* raw_normals);

/// covariance_normals from raw normals computed on the same positions with the same k:
/// orient_raw_normals(raw, reference) is bit-identical to covariance_normals(positions, index,
/// reference, k), without a kd-tree query. Analysis uses it for the input level, whose raw normals
/// estimate_normals already computed.
std::vector<Vec3> orient_raw_normals(const std::vector<Vec3>& raw,
                                     const std::vector<Vec3>& reference);

/// Orients `normals` (unit, one per position) consistently (normal_orientation.cpp): knn[i * stride
/// .. + count[i]) lists i's neighbours, itself excluded (at most `stride` of them).
void orient_consistently(const std::vector<Vec3>& positions, std::vector<Vec3>& normals,
                         const std::vector<Index>& knn, const std::vector<std::uint8_t>& count,
                         std::size_t stride);

/// covariance_normals at the points `which` only (every point when null): normals[which[j]] (sized
/// to the positions by the caller; the others are left alone) oriented like reference[j], and
/// with `radii` (sized like `reference`) radii[j]: the distance to the k-th neighbour as the
/// kd-tree reports it, the neighbourhood's radius. Without `which`, j is the point's index. Each normal is a function of its own
/// neighbourhood, so it is the one covariance_normals gives.
void covariance_normals_at(const std::vector<Vec3>& positions, const KnnIndex& index,
                           const std::vector<Index>* which, const std::vector<Vec3>& reference,
                           std::size_t k, std::vector<Vec3>& normals, std::vector<Scalar>* radii);

}  // namespace mps::detail
