#pragma once
// Attribute edits (issue 26): setting one attribute channel's values at chosen points of one
// level, such as classifying the points inside a box. Only values change: positions, normals and
// every other channel stay bit for bit (Model::with_attributes carries the new values to the
// finer levels through the stored attribute residuals, with no synthesis of positions).

#include <cstddef>
#include <string>
#include <string_view>
#include <vector>

#include "mps/points_change.h"
#include "mps/point_set.h"

namespace mps {

/// The points an attribute edit names: those inside a region (a box or a sphere; a point on its
/// boundary is inside), or a list of indices.
struct PointSelection {
  enum class Kind { kRegion, kIndices };
  Kind kind = Kind::kIndices;
  EraseRegion region;          ///< kRegion
  std::vector<Index> indices;  ///< kIndices: distinct, each < the level's point count
};

/// The selected indices of a level of `positions`: ascending for a region, as given for a list.
/// Throws InvalidInput (naming `what`) for an empty or non-finite region
/// (check_erase_region), and an index out of range or repeated.
std::vector<Index> selected_points(const std::vector<Vec3>& positions,
                                   const PointSelection& selection, const std::string& what);

struct AttributeValuesChange {
  PointAttributes attributes;  ///< every channel, the named one with its new values
  std::size_t changed = 0;     ///< selected points whose values differ, bit for bit
};

/// `attributes` with channel `name` set at `indices` (each < the channel's point count, as
/// selected_points gives them) to `values`: either one tuple (the channel's components, applied
/// to every selected point) or one tuple per index, in the order of `indices`. float32 values are
/// rounded to float. Throws InvalidInput (naming `what`) for an unknown channel, a value count
/// that is neither, and a value the channel cannot hold (NaN or Inf, a non-integral or
/// out-of-range integer, a float32 beyond float's range, float colour outside 0..1); nothing is
/// changed then.
AttributeValuesChange set_attribute_values(const PointAttributes& attributes,
                                           std::string_view name,
                                           const std::vector<Index>& indices,
                                           const std::vector<double>& values,
                                           const std::string& what);

}  // namespace mps
