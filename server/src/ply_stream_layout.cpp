// The header of a PLY payload stored as it arrives (ply_stream.h), and the attribute channels
// core's reader makes of its vertex. The plan of channels follows core's io_ply.cpp
// (colour_properties, plan_attributes, attribute_name) rule for rule: streamed_upload_test
// compares the two on every kind of vertex.

#include <charconv>
#include <string>
#include <utility>

#include "mps/attributes.h"
#include "mps/error.h"
#include "ply_stream.h"

namespace mps::server {
namespace {

using Type = PlyLayout::Type;

std::optional<Type> type_of(std::string_view s) {
  if (s == "char" || s == "int8") return Type::kInt8;
  if (s == "uchar" || s == "uint8") return Type::kUint8;
  if (s == "short" || s == "int16") return Type::kInt16;
  if (s == "ushort" || s == "uint16") return Type::kUint16;
  if (s == "int" || s == "int32") return Type::kInt32;
  if (s == "uint" || s == "uint32") return Type::kUint32;
  if (s == "float" || s == "float32") return Type::kFloat32;
  if (s == "double" || s == "float64") return Type::kFloat64;
  return std::nullopt;
}

std::size_t size_of(Type t) {
  switch (t) {
    case Type::kInt8:
    case Type::kUint8:
      return 1;
    case Type::kInt16:
    case Type::kUint16:
      return 2;
    case Type::kFloat64:
      return 8;
    default:
      return 4;
  }
}

std::vector<std::string_view> words(std::string_view line) {
  std::vector<std::string_view> out;
  std::size_t i = 0;
  const auto space = [](char c) {
    return c == ' ' || c == '\t' || c == '\r' || c == '\v' || c == '\f';
  };
  while (i < line.size()) {
    while (i < line.size() && space(line[i])) ++i;
    const std::size_t start = i;
    while (i < line.size() && !space(line[i])) ++i;
    if (i > start) out.push_back(line.substr(start, i - start));
  }
  return out;
}

bool take_format(const std::vector<std::string_view>& w, PlyLayout& layout, bool& have_format) {
  if (w.size() != 3 || have_format) return false;
  have_format = true;
  if (w[1] == "ascii") return (layout.ascii = true, true);
  if (w[1] == "binary_little_endian") return (layout.big_endian = false, true);
  if (w[1] == "binary_big_endian") return (layout.big_endian = true, true);
  return false;  // unknown: core's reader names it
}

// One header line into `layout`; false for anything core's reader might read otherwise or refuse.
bool take_line(const std::vector<std::string_view>& w, PlyLayout& layout, bool& have_format) {
  if (w[0] == "comment" || w[0] == "obj_info") return true;
  if (w[0] == "format") return take_format(w, layout, have_format);
  if (w[0] == "element") {
    if (w.size() != 3) return false;
    PlyLayout::Element element;
    element.name = std::string(w[1]);
    const auto [ptr, ec] = std::from_chars(w[2].data(), w[2].data() + w[2].size(), element.count);
    if (ec != std::errc() || ptr != w[2].data() + w[2].size()) return false;
    layout.elements.push_back(std::move(element));
    return true;
  }
  if (w[0] != "property" || layout.elements.empty()) return false;
  PlyLayout::Property property;
  if (w.size() == 5 && w[1] == "list") {
    const auto count = type_of(w[2]);
    const auto item = type_of(w[3]);
    if (!count || !item || *count == Type::kFloat32 || *count == Type::kFloat64) return false;
    property.is_list = true;
    property.count_type = *count;
    property.type = *item;
    property.name = std::string(w[4]);
  } else if (w.size() == 3) {
    const auto type = type_of(w[1]);
    if (!type) return false;
    property.type = *type;
    property.name = std::string(w[2]);
  } else {
    return false;
  }
  layout.elements.back().properties.push_back(std::move(property));
  return true;
}

bool is_geometry_name(const std::string& name) {
  return name == "x" || name == "y" || name == "z" || name == "nx" || name == "ny" || name == "nz";
}

// Names whose list form core's reader refuses (a list cannot be a colour or an intensity).
bool is_attribute_name(const std::string& name) {
  return name == "red" || name == "green" || name == "blue" || name == "alpha" ||
         name == "intensity";
}

AttributeType attribute_type(Type t) {
  switch (t) {
    case Type::kInt8:
      return AttributeType::kInt8;
    case Type::kUint8:
      return AttributeType::kUint8;
    case Type::kInt16:
      return AttributeType::kInt16;
    case Type::kUint16:
      return AttributeType::kUint16;
    case Type::kInt32:
      return AttributeType::kInt32;
    case Type::kUint32:
      return AttributeType::kUint32;
    case Type::kFloat32:
      return AttributeType::kFloat32;
    case Type::kFloat64:
      return AttributeType::kFloat64;
  }
  return AttributeType::kFloat64;
}

// Core's attribute_name: characters other than letters and digits become '_'; "color" is taken.
std::string attribute_name(const std::string& name) {
  std::string out = name.substr(0, 64);
  for (char& c : out) {
    const bool ok = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9');
    if (!ok) c = '_';
  }
  return out == std::string(kColorAttribute) ? "color_" : out;
}

// Core's colour_properties: red, green and blue (and alpha of their kind), all scalar uchar or
// all float, make the colour channel; otherwise none.
std::vector<int> colour_properties(const PlyLayout::Element& vertex, AttributeType& type) {
  std::vector<int> found(4, -1);
  const char* names[4] = {"red", "green", "blue", "alpha"};
  for (std::size_t i = 0; i < vertex.properties.size(); ++i) {
    for (int c = 0; c < 4; ++c) {
      if (vertex.properties[i].name == names[c] && found[std::size_t(c)] < 0) {
        found[std::size_t(c)] = int(i);
      }
    }
  }
  if (found[0] < 0 || found[1] < 0 || found[2] < 0) return {};
  const auto kind = [&](int c) {  // 0 uchar, 1 float, 2 other
    const Type t = vertex.properties[std::size_t(found[std::size_t(c)])].type;
    return t == Type::kUint8 ? 0 : (t == Type::kFloat32 || t == Type::kFloat64) ? 1 : 2;
  };
  if (kind(0) == 2 || kind(1) != kind(0) || kind(2) != kind(0)) return {};
  if (found[3] >= 0 && kind(3) != kind(0)) found.pop_back();
  if (found.size() == 4 && found[3] < 0) found.pop_back();
  type = kind(0) == 0 ? AttributeType::kUint8 : AttributeType::kFloat32;
  for (int p : found) {
    if (vertex.properties[std::size_t(p)].type == Type::kFloat64) type = AttributeType::kFloat64;
  }
  return found;
}

// Core's plan_attributes: the colour first, then every other scalar in header order.
void plan_attributes(PlyLayout& layout) {
  const PlyLayout::Element& vertex = layout.elements[layout.vertex_element];
  layout.attribute_slots.assign(vertex.properties.size(), {});
  AttributeType colour_type = AttributeType::kUint8;
  const std::vector<int> colour = colour_properties(vertex, colour_type);
  if (!colour.empty()) {
    layout.channels.push_back({std::string(kColorAttribute), colour_type, int(colour.size()), {}});
    for (std::size_t c = 0; c < colour.size(); ++c) {
      layout.attribute_slots[std::size_t(colour[c])] = {0, int(c)};
    }
  }
  for (std::size_t i = 0; i < vertex.properties.size(); ++i) {
    const PlyLayout::Property& p = vertex.properties[i];
    if (p.is_list || is_geometry_name(p.name) || layout.attribute_slots[i].channel >= 0) continue;
    const std::string name = attribute_name(p.name);
    if (find_attribute(layout.channels, name) != nullptr) continue;  // the first wins
    layout.attribute_slots[i] = {int(layout.channels.size()), 0};
    layout.channels.push_back({name, attribute_type(p.type), 1, {}});
  }
}

// The vertex element (the first named "vertex" with properties), its x y z nx ny nz and its
// attribute channels; false where core's reader refuses it at its start (no vertex element, a
// coordinate missing or a list, a list named as an attribute): that reader then says why.
bool find_vertices(PlyLayout& layout) {
  static const char* const kNames[6] = {"x", "y", "z", "nx", "ny", "nz"};
  for (std::size_t e = 0; e < layout.elements.size(); ++e) {
    const PlyLayout::Element& element = layout.elements[e];
    if (element.name != "vertex" || element.properties.empty()) continue;
    layout.vertex_element = e;
    for (std::size_t i = 0; i < element.properties.size(); ++i) {
      const PlyLayout::Property& p = element.properties[i];
      if (p.is_list && (is_geometry_name(p.name) || is_attribute_name(p.name))) return false;
      for (int s = 0; s < 6; ++s) {
        if (p.name == kNames[s] && layout.slots[s] < 0) layout.slots[s] = int(i);
      }
    }
    if (layout.slots[0] < 0 || layout.slots[1] < 0 || layout.slots[2] < 0) return false;
    plan_attributes(layout);
    return true;
  }
  return false;
}

}  // namespace

std::size_t PlyLayout::values_per_point() const {
  std::size_t n = has_normals() ? 6 : 3;
  for (const PointAttribute& a : channels) n += std::size_t(a.components);
  return n;
}

std::optional<PlyLayout> read_ply_layout(std::string_view bytes, bool* complete) {
  *complete = false;
  const std::size_t end = bytes.find("end_header");
  if (end == std::string_view::npos) return std::nullopt;
  const std::size_t eol = bytes.find('\n', end);
  if (eol == std::string_view::npos) return std::nullopt;
  *complete = true;
  PlyLayout layout;
  layout.body_offset = eol + 1;
  bool have_format = false;
  bool ended = false;
  std::size_t pos = 0;
  for (int line_number = 1; pos < layout.body_offset; ++line_number) {
    const std::size_t next = bytes.find('\n', pos);
    std::string_view line = bytes.substr(pos, next - pos);
    pos = next + 1;
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    if (line_number == 1) {
      if (line != "ply") return std::nullopt;
      continue;
    }
    const std::vector<std::string_view> w = words(line);
    if (w.empty()) continue;
    if (w[0] == "end_header") {
      // end_header found first inside a comment or a name: the line must be end_header itself.
      if (pos != layout.body_offset) return std::nullopt;
      ended = true;
      break;
    }
    if (!take_line(w, layout, have_format)) return std::nullopt;
  }
  if (!ended || !have_format || !find_vertices(layout)) return std::nullopt;
  return layout;
}

void check_ply_counts_fit(const PlyLayout& layout, std::uint64_t body_bytes) {
  // Core's check_counts_fit: one trailing separator may be missing at the end of an ascii file;
  // an ascii value takes at least a character and a separator.
  const std::uint64_t available = body_bytes + (layout.ascii ? 1 : 0);
  std::uint64_t total = 0;
  for (const PlyLayout::Element& e : layout.elements) {
    std::uint64_t per = 0;
    for (const PlyLayout::Property& p : e.properties) {
      per += layout.ascii ? 2 : size_of(p.is_list ? p.count_type : p.type);
    }
    if (per == 0) continue;
    if (e.count > available / per || total + e.count * per > available) {
      throw InvalidInput("PLY: the header declares " + std::to_string(e.count) + " '" + e.name +
                         "' elements, more than the " + std::to_string(body_bytes) +
                         " bytes after the header can hold");
    }
    total += e.count * per;
  }
}

}  // namespace mps::server
