#pragma once
// Per-point attributes (issue 26): named channels beside positions and normals, such as a scan's
// colour, a lidar's intensity or a classifier's labels. Empty by default: code that knows nothing
// of attributes sees the point set it always saw.
//
// Representation: one PointAttribute per channel, its values point-major in double (every value
// of every storage type below is exact in a double, so reading, averaging and writing back lose
// nothing the type does not). `type` is the storage type the channel came in and is written out
// in; integer types hold integral values within their range.
//
// Colour is the channel named "color": 3 components (RGB) or 4 (RGBA), uint8 (0..255) or float
// (0..1), sRGB-encoded as files carry it. Every other channel is a named scalar (1 component), as
// PLY's `intensity` or `class`.

#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

namespace mps {

enum class AttributeType : std::uint8_t {
  kUint8,
  kInt8,
  kUint16,
  kInt16,
  kUint32,
  kInt32,
  kFloat32,
  kFloat64,
};

/// "uint8", "int8", ..., "float32", "float64".
std::string_view attribute_type_name(AttributeType type);
/// True for kFloat32 and kFloat64.
bool is_float_type(AttributeType type);

/// The name of the colour channel.
inline constexpr std::string_view kColorAttribute = "color";

struct PointAttribute {
  std::string name;
  AttributeType type = AttributeType::kFloat32;
  int components = 1;
  /// values[i * components + c]: component c of point i.
  std::vector<double> values;

  bool is_color() const { return name == kColorAttribute; }
  std::size_t point_count() const {
    return components > 0 ? values.size() / std::size_t(components) : 0;
  }
};

using PointAttributes = std::vector<PointAttribute>;

/// "color uint8x3", "intensity float32": a channel as `mps info` lists it.
std::string describe_attribute(const PointAttribute& attribute);

/// Throws InvalidInput unless every channel: has a non-empty name of letters, digits and '_'
/// unique among the channels; 1 component (4 at most, colour 3 or 4, uint8 or float); exactly
/// `points` * components values (a count mismatch names both counts); finite values (NaN in a
/// float channel names the point); integral values within range for integer types; float colour
/// within 0..1. `what` prefixes the messages.
void validate_attributes(const PointAttributes& attributes, std::size_t points,
                         const std::string& what);

/// The channel named `name`, or nullptr.
const PointAttribute* find_attribute(const PointAttributes& attributes, std::string_view name);

/// The same channels with no values: the shape a derived level's attributes take.
PointAttributes attribute_layout(const PointAttributes& attributes);

/// Rounds `value` to the nearest value `type` can store (integers: round half away from zero,
/// clamped to the range; float32: to float; float64: unchanged).
double to_storage(double value, AttributeType type);

/// sRGB transfer functions on 0..1 (IEC 61966-2-1), for averaging colour in linear light.
double srgb_to_linear(double encoded);
double linear_to_srgb(double linear);

}  // namespace mps
