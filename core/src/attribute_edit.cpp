#include "mps/attribute_edit.h"

#include <cmath>
#include <cstring>
#include <limits>

#include "mps/attributes.h"
#include "mps/error.h"

namespace mps {
namespace {

std::vector<Index> checked_indices(const std::vector<Index>& indices, std::size_t points,
                                   const std::string& what) {
  std::vector<std::uint8_t> seen(points, 0);
  for (const Index i : indices) {
    if (i >= points) {
      throw InvalidInput(what + ": index " + std::to_string(i) + " is out of range (the level has " +
                         std::to_string(points) + " points)");
    }
    if (seen[i]) throw InvalidInput(what + ": index " + std::to_string(i) + " is repeated");
    seen[i] = 1;
  }
  return indices;
}

// The values as the channel stores them: float32 rounded to float (after a range check, since
// a double beyond float's range has no float), the rest as given (validate_attributes refuses
// what they cannot hold).
std::vector<double> stored_values(const PointAttribute& channel, std::vector<double> values,
                                  const std::string& what) {
  if (!is_float_type(channel.type)) {
    for (double& v : values) v += 0.0;  // -0 is the integer 0, stored as +0 like every other
    return values;
  }
  if (channel.type != AttributeType::kFloat32) return values;
  for (double& v : values) {
    if (std::isfinite(v) && std::abs(v) > double(std::numeric_limits<float>::max())) {
      throw InvalidInput(what + ": " + std::to_string(v) + " is beyond the range of float32 '" +
                         channel.name + "'");
    }
    if (std::isfinite(v)) v = to_storage(v, channel.type);
  }
  return values;
}

bool same_bits(const double* a, const double* b, std::size_t n) {
  return std::memcmp(a, b, n * sizeof(double)) == 0;
}

}  // namespace

std::vector<Index> selected_points(const std::vector<Vec3>& positions,
                                   const PointSelection& selection, const std::string& what) {
  if (selection.kind == PointSelection::Kind::kIndices) {
    return checked_indices(selection.indices, positions.size(), what);
  }
  check_erase_region(selection.region, what);
  std::vector<Index> out;
  for (std::size_t i = 0; i < positions.size(); ++i) {
    if (selection.region.contains(positions[i])) out.push_back(Index(i));
  }
  return out;
}

AttributeValuesChange set_attribute_values(const PointAttributes& attributes,
                                           std::string_view name,
                                           const std::vector<Index>& indices,
                                           const std::vector<double>& values,
                                           const std::string& what) {
  std::size_t k = 0;
  while (k < attributes.size() && attributes[k].name != name) ++k;
  if (k == attributes.size()) {
    std::string known;
    for (const PointAttribute& a : attributes) known += (known.empty() ? "" : ", ") + a.name;
    throw InvalidInput(what + ": the level has no attribute '" +
                       std::string(name.substr(0, 64)) + "' (it has " +
                       (known.empty() ? std::string("none") : known) + ")");
  }
  const PointAttribute& channel = attributes[k];
  const std::size_t m = std::size_t(channel.components);
  const bool one_tuple = values.size() == m;
  if (!one_tuple && values.size() != m * indices.size()) {
    throw InvalidInput(what + ": " + std::to_string(values.size()) + " values for '" +
                       channel.name + "' (" + std::to_string(m) +
                       " components): give one tuple for every selected point or one for each "
                       "of the " + std::to_string(indices.size()) + " selected");
  }
  PointAttribute given{channel.name, channel.type, channel.components,
                       stored_values(channel, values, what)};
  validate_attributes({given}, values.size() / m, what);
  AttributeValuesChange out;
  out.attributes = attributes;
  std::vector<double>& target = out.attributes[k].values;
  for (std::size_t j = 0; j < indices.size(); ++j) {
    const double* from = given.values.data() + (one_tuple ? 0 : j * m);
    double* to = target.data() + std::size_t(indices[j]) * m;
    if (same_bits(from, to, m)) continue;
    std::memcpy(to, from, m * sizeof(double));
    ++out.changed;
  }
  return out;
}

}  // namespace mps
