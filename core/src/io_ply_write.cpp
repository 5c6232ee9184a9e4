// PLY writer (encode_ply, io.h): ascii or binary little endian, float32 or float64, positions and
// normals, then each attribute in its own type (colour as red green blue [alpha]); ascii values in
// their shortest exact form, so that ascii round trips are exact.

#include <algorithm>
#include <bit>
#include <charconv>
#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>

#include "mps/io.h"

namespace mps {
namespace {

void append(std::string& out, std::string_view s) { out.append(s.data(), s.size()); }

template <class T>
void append_binary(std::string& out, T value) {
  char raw[sizeof(T)];
  std::memcpy(raw, &value, sizeof(T));
  if constexpr (std::endian::native == std::endian::big) std::reverse(raw, raw + sizeof(T));
  out.append(raw, sizeof(T));
}

template <class T>
void append_ascii(std::string& out, T value) {
  // Shortest representation that parses back to the same value: ascii round trips are exact.
  char buf[64];
  const auto r = std::to_chars(buf, buf + sizeof(buf), value);
  out.append(buf, r.ptr);
}

const char* ply_type(AttributeType type) {
  switch (type) {
    case AttributeType::kUint8:
      return "uchar";
    case AttributeType::kInt8:
      return "char";
    case AttributeType::kUint16:
      return "ushort";
    case AttributeType::kInt16:
      return "short";
    case AttributeType::kUint32:
      return "uint";
    case AttributeType::kInt32:
      return "int";
    case AttributeType::kFloat32:
      return "float";
    case AttributeType::kFloat64:
      return "double";
  }
  return "double";
}

void append_attribute_header(std::string& out, const PointAttribute& a) {
  static const char* const kColourNames[4] = {"red", "green", "blue", "alpha"};
  for (int c = 0; c < a.components; ++c) {
    append(out, "property ");
    append(out, ply_type(a.type));
    append(out, " ");
    if (a.is_color()) {
      append(out, kColourNames[c]);
    } else {
      append(out, a.name);
      if (a.components > 1) append(out, "_" + std::to_string(c));
    }
    append(out, "\n");
  }
}

template <class T>
void append_value(std::string& out, T value, bool binary) {
  if (binary) {
    append_binary(out, value);
  } else {
    out.push_back(' ');
    append_ascii(out, value);
  }
}

/// Point i's attribute values, each in its channel's type (validated: integral and in range).
void append_attribute_values(std::string& out, const PointAttributes& attributes, std::size_t i,
                             bool binary) {
  for (const PointAttribute& a : attributes) {
    for (int c = 0; c < a.components; ++c) {
      const double v = a.values[i * std::size_t(a.components) + std::size_t(c)];
      switch (a.type) {
        case AttributeType::kUint8:
          append_value(out, static_cast<std::uint8_t>(v), binary);
          break;
        case AttributeType::kInt8:
          append_value(out, static_cast<std::int8_t>(v), binary);
          break;
        case AttributeType::kUint16:
          append_value(out, static_cast<std::uint16_t>(v), binary);
          break;
        case AttributeType::kInt16:
          append_value(out, static_cast<std::int16_t>(v), binary);
          break;
        case AttributeType::kUint32:
          append_value(out, static_cast<std::uint32_t>(v), binary);
          break;
        case AttributeType::kInt32:
          append_value(out, static_cast<std::int32_t>(v), binary);
          break;
        case AttributeType::kFloat32:
          append_value(out, static_cast<float>(v), binary);
          break;
        case AttributeType::kFloat64:
          append_value(out, v, binary);
          break;
      }
    }
  }
}

}  // namespace

std::string encode_ply(const PointSet& points, const PlyWriteOptions& options) {
  validate_point_set(points, 0, "PLY output");
  const bool normals = points.has_normals();
  const char* type = options.double_precision ? "double" : "float";
  std::string out;
  append(out, "ply\nformat ");
  append(out, options.binary ? "binary_little_endian" : "ascii");
  append(out, " 1.0\ncomment written by mps\nelement vertex ");
  append(out, std::to_string(points.size()));
  append(out, "\n");
  for (const char* name : {"x", "y", "z", "nx", "ny", "nz"}) {
    if (!normals && name[0] == 'n') break;
    append(out, "property ");
    append(out, type);
    append(out, " ");
    append(out, name);
    append(out, "\n");
  }
  for (const PointAttribute& a : points.attributes) append_attribute_header(out, a);
  append(out, "end_header\n");
  const std::size_t per_point = normals ? 6 : 3;
  out.reserve(out.size() + points.size() * per_point * (options.binary ? 8 : 16));
  for (std::size_t i = 0; i < points.size(); ++i) {
    double v[6];
    for (int c = 0; c < 3; ++c) v[c] = points.positions[i][c];
    if (normals) {
      for (int c = 0; c < 3; ++c) v[3 + c] = points.normals[i][c];
    }
    for (std::size_t c = 0; c < per_point; ++c) {
      if (options.binary) {
        if (options.double_precision) {
          append_binary(out, v[c]);
        } else {
          append_binary(out, static_cast<float>(v[c]));
        }
      } else {
        if (c > 0) out.push_back(' ');
        if (options.double_precision) {
          append_ascii(out, v[c]);
        } else {
          append_ascii(out, static_cast<float>(v[c]));
        }
      }
    }
    append_attribute_values(out, points.attributes, i, options.binary);
    if (!options.binary) out.push_back('\n');
  }
  return out;
}

}  // namespace mps
