#include "mps/attributes.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <set>
#include <string>

#include "mps/error.h"

namespace mps {
namespace {

struct Range {
  double min;
  double max;
};

Range integer_range(AttributeType type) {
  switch (type) {
    case AttributeType::kUint8:
      return {0, 255};
    case AttributeType::kInt8:
      return {-128, 127};
    case AttributeType::kUint16:
      return {0, 65535};
    case AttributeType::kInt16:
      return {-32768, 32767};
    case AttributeType::kUint32:
      return {0, 4294967295.0};
    case AttributeType::kInt32:
      return {-2147483648.0, 2147483647.0};
    default:
      return {-std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity()};
  }
}

bool valid_name(const std::string& name) {
  if (name.empty() || name.size() > 64) return false;
  return std::all_of(name.begin(), name.end(), [](char c) {
    return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_';
  });
}

/// The component count, name and type rules of one channel (values checked apart).
void validate_shape(const PointAttribute& a, const std::string& prefix) {
  if (a.is_color()) {
    if (a.components != 3 && a.components != 4) {
      throw InvalidInput(prefix + "has " + std::to_string(a.components) +
                         " components; colour has 3 (RGB) or 4 (RGBA)");
    }
    if (a.type != AttributeType::kUint8 && !is_float_type(a.type)) {
      throw InvalidInput(prefix + "is " + std::string(attribute_type_name(a.type)) +
                         "; colour is uint8 (0..255) or float (0..1)");
    }
  } else if (a.components < 1 || a.components > 4) {
    throw InvalidInput(prefix + "has " + std::to_string(a.components) +
                       " components; 1 to 4 are allowed");
  }
}

void validate_values(const PointAttribute& a, const std::string& prefix) {
  const Range range = integer_range(a.type);
  const bool integral = !is_float_type(a.type);
  const bool unit = a.is_color() && !integral;
  for (std::size_t v = 0; v < a.values.size(); ++v) {
    const double x = a.values[v];
    const std::string at = "point " + std::to_string(v / std::size_t(a.components));
    if (!std::isfinite(x)) throw InvalidInput(prefix + "is not finite (NaN or Inf) at " + at);
    if (integral && (x != std::round(x) || x < range.min || x > range.max)) {
      throw InvalidInput(prefix + "at " + at + " holds " + std::to_string(x) + ", not a " +
                         std::string(attribute_type_name(a.type)) + " value");
    }
    if (unit && (x < 0 || x > 1)) {
      throw InvalidInput(prefix + "at " + at + " holds " + std::to_string(x) +
                         "; float colour lies within 0..1");
    }
  }
}

}  // namespace

std::string_view attribute_type_name(AttributeType type) {
  switch (type) {
    case AttributeType::kUint8:
      return "uint8";
    case AttributeType::kInt8:
      return "int8";
    case AttributeType::kUint16:
      return "uint16";
    case AttributeType::kInt16:
      return "int16";
    case AttributeType::kUint32:
      return "uint32";
    case AttributeType::kInt32:
      return "int32";
    case AttributeType::kFloat32:
      return "float32";
    case AttributeType::kFloat64:
      return "float64";
  }
  return "unknown";
}

bool is_float_type(AttributeType type) {
  return type == AttributeType::kFloat32 || type == AttributeType::kFloat64;
}

std::string describe_attribute(const PointAttribute& attribute) {
  std::string s = attribute.name + " " + std::string(attribute_type_name(attribute.type));
  if (attribute.components > 1) {
    s += 'x';
    s += std::to_string(attribute.components);
  }
  return s;
}

void validate_attributes(const PointAttributes& attributes, std::size_t points,
                         const std::string& what) {
  std::set<std::string> names;
  for (const PointAttribute& a : attributes) {
    if (!valid_name(a.name)) {
      throw InvalidInput(what + ": attribute name '" + a.name.substr(0, 64) +
                         "' is not 1 to 64 letters, digits or '_'");
    }
    if (!names.insert(a.name).second) {
      throw InvalidInput(what + ": attribute '" + a.name + "' appears twice");
    }
    const std::string prefix = what + ": attribute '" + a.name + "' ";
    validate_shape(a, prefix);
    const std::size_t expected = points * std::size_t(a.components);
    if (a.values.size() != expected) {
      throw InvalidInput(prefix + "has " + std::to_string(a.values.size()) + " values for " +
                         std::to_string(points) + " points of " + std::to_string(a.components) +
                         " components");
    }
    validate_values(a, prefix);
  }
}

const PointAttribute* find_attribute(const PointAttributes& attributes, std::string_view name) {
  for (const PointAttribute& a : attributes) {
    if (a.name == name) return &a;
  }
  return nullptr;
}

PointAttributes attribute_layout(const PointAttributes& attributes) {
  PointAttributes out;
  out.reserve(attributes.size());
  for (const PointAttribute& a : attributes) out.push_back({a.name, a.type, a.components, {}});
  return out;
}

double to_storage(double value, AttributeType type) {
  if (type == AttributeType::kFloat64) return value;
  if (type == AttributeType::kFloat32) return static_cast<double>(static_cast<float>(value));
  const Range range = integer_range(type);
  return std::clamp(std::round(value), range.min, range.max);
}

double srgb_to_linear(double encoded) {
  return encoded <= 0.04045 ? encoded / 12.92 : std::pow((encoded + 0.055) / 1.055, 2.4);
}

double linear_to_srgb(double linear) {
  return linear <= 0.0031308 ? linear * 12.92 : 1.055 * std::pow(linear, 1 / 2.4) - 0.055;
}

}  // namespace mps
