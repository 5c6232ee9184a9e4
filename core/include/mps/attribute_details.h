#pragma once
// Attribute details (issue 26): each point of a finer level stores its attribute values as a
// residual over the barycentric interpolation, with its detail's beta, of its base triangle's
// values on the coarser level. Synthesis adds the residual back and rounds to the channel's type,
// so that it rebuilds every value exactly (8-bit colour bit for bit, float32 and float64 too):
// the interpolation depends only on the stored triangles and betas, not on positions, so a
// deformation of the coarser level leaves the attributes as they were.

#include <vector>

#include "mps/details.h"
#include "mps/point_set.h"

namespace mps {

/// The residuals of channel k of `fine` (m components) over the beta interpolation of `coarse`'s
/// channel k on details.triangles[i]: one per value (i * m + c) for integer types (an integer:
/// the value minus the rounded interpolation), two for float types (the residual and what its
/// sum with the interpolation still misses, so that float values too come back bit for bit;
/// attribute_details.cpp). `coarse` and `fine` must have the same layout (attribute_layout) and
/// `details` one entry per fine point. Throws InvalidInput otherwise.
std::vector<std::vector<double>> attribute_residuals(const PointAttributes& coarse,
                                                     const PointAttributes& fine,
                                                     const DetailLevel& details);

/// The finer level's attributes from the coarser level's and details.attribute_residuals, each
/// residual times `factor` (band scaling of attributes; 1 rebuilds them exactly), rounded and
/// clamped to the channel's type. Empty when `coarse` is empty or the details carry no
/// residuals (a hierarchy stored before attributes). Throws InvalidInput on residuals that do not
/// fit `coarse`'s layout or the details' size.
PointAttributes synthesize_attributes(const PointAttributes& coarse, const DetailLevel& details,
                                      double factor = 1);

}  // namespace mps
