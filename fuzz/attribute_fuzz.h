#pragma once
// What fuzz_attribute_residuals.cpp and make_attribute_seeds.cpp share: the channel layouts an
// input's first byte picks, and the coarser level and tuples its decoded residuals are
// synthesized over (each fine point i on the coarse triangle (0, 1, 2) with fixed betas).

#include <array>
#include <cstddef>
#include <vector>

#include "mps/attributes.h"
#include "mps/details.h"

namespace mps::fuzz {

/// Layouts of every storage type: colour 8-bit (RGB, RGBA) and float, scalars of each integer
/// and float type, several channels at once.
inline const std::vector<PointAttributes>& attribute_layouts() {
  static const std::vector<PointAttributes> layouts = {
      {{"color", AttributeType::kUint8, 3, {}}},
      {{"color", AttributeType::kUint8, 4, {}}, {"intensity", AttributeType::kFloat32, 1, {}}},
      {{"color", AttributeType::kFloat32, 3, {}}},
      {{"class", AttributeType::kUint16, 1, {}}, {"depth", AttributeType::kFloat64, 1, {}}},
      {{"label", AttributeType::kInt8, 1, {}}, {"count", AttributeType::kInt32, 1, {}}},
      {{"id", AttributeType::kUint32, 1, {}}, {"offset", AttributeType::kInt16, 1, {}}},
  };
  return layouts;
}

/// Three coarse points of `layout`, with values well inside every type's range.
inline PointAttributes coarse_attributes(const PointAttributes& layout) {
  PointAttributes out = layout;
  for (PointAttribute& a : out) {
    const double scale = is_float_type(a.type) ? (a.is_color() ? 0.25 : 1.5) : 10;
    for (std::size_t v = 0; v < 3 * std::size_t(a.components); ++v) {
      a.values.push_back(scale * double(1 + v % 3));
    }
  }
  return out;
}

/// `points` tuples on the coarse triangle (0, 1, 2), without attribute residuals.
inline DetailLevel attribute_tuples(std::size_t points) {
  DetailLevel d;
  for (std::size_t i = 0; i < points; ++i) {
    d.triangles.push_back({0, 1, 2});
    d.beta1.push_back(DetailScalar(0.125 * double(i % 5)));
    d.beta2.push_back(DetailScalar(0.0625 * double(i % 7)));
    d.delta.push_back(0);
  }
  return d;
}

}  // namespace mps::fuzz
