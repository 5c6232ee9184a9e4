// PLY reader (ascii, binary little and big endian; the writer is io_ply_write.cpp). It walks
// every element in header order so that faces or other elements before or after the vertices are skipped
// correctly, list properties included. Counts are checked against the bytes that follow the
// header before anything is allocated: a header that claims 10^12 vertices fails at once.

#include <algorithm>
#include <bit>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "io_internal.h"
#include "mps/error.h"
#include "mps/io.h"

namespace mps {
namespace {

using io_detail::is_space;
using io_detail::split_words;

enum class PlyType { kInt8, kUint8, kInt16, kUint16, kInt32, kUint32, kFloat32, kFloat64 };
enum class Encoding { kAscii, kBinaryLittleEndian, kBinaryBigEndian };

struct Property {
  std::string name;
  PlyType type = PlyType::kFloat32;  // item type for lists
  bool is_list = false;
  PlyType count_type = PlyType::kUint8;
};

struct Element {
  std::string name;
  std::uint64_t count = 0;
  std::vector<Property> properties;
};

struct Header {
  Encoding encoding = Encoding::kAscii;
  std::vector<Element> elements;
  std::size_t body_offset = 0;
};

[[noreturn]] void fail(const std::string& message) { throw InvalidInput("PLY: " + message); }

std::size_t type_size(PlyType t) {
  switch (t) {
    case PlyType::kInt8:
    case PlyType::kUint8:
      return 1;
    case PlyType::kInt16:
    case PlyType::kUint16:
      return 2;
    case PlyType::kInt32:
    case PlyType::kUint32:
    case PlyType::kFloat32:
      return 4;
    case PlyType::kFloat64:
      return 8;
  }
  return 0;
}

std::optional<PlyType> parse_type(std::string_view s) {
  if (s == "char" || s == "int8") return PlyType::kInt8;
  if (s == "uchar" || s == "uint8") return PlyType::kUint8;
  if (s == "short" || s == "int16") return PlyType::kInt16;
  if (s == "ushort" || s == "uint16") return PlyType::kUint16;
  if (s == "int" || s == "int32") return PlyType::kInt32;
  if (s == "uint" || s == "uint32") return PlyType::kUint32;
  if (s == "float" || s == "float32") return PlyType::kFloat32;
  if (s == "double" || s == "float64") return PlyType::kFloat64;
  return std::nullopt;
}



Header parse_header(std::string_view bytes) {
  if (bytes.empty()) fail("the input is empty");
  Header header;
  std::size_t pos = 0;
  int line_number = 0;
  bool have_format = false;
  bool ended = false;
  while (pos < bytes.size()) {
    const std::size_t eol = bytes.find('\n', pos);
    const std::size_t end = eol == std::string_view::npos ? bytes.size() : eol;
    std::string_view line = bytes.substr(pos, end - pos);
    pos = eol == std::string_view::npos ? bytes.size() : eol + 1;
    ++line_number;
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    const std::string where = "header line " + std::to_string(line_number);
    if (line_number == 1) {
      if (line != "ply") fail("not a PLY file (the first line is not 'ply')");
      continue;
    }
    const std::vector<std::string_view> w = split_words(line);
    if (w.empty()) continue;
    if (w[0] == "comment" || w[0] == "obj_info") continue;
    if (w[0] == "end_header") {
      ended = true;
      break;
    }
    if (w[0] == "format") {
      if (w.size() != 3 || have_format) fail(where + ": bad or repeated 'format' line");
      if (w[1] == "ascii") {
        header.encoding = Encoding::kAscii;
      } else if (w[1] == "binary_little_endian") {
        header.encoding = Encoding::kBinaryLittleEndian;
      } else if (w[1] == "binary_big_endian") {
        header.encoding = Encoding::kBinaryBigEndian;
      } else {
        fail(where + ": unknown format '" + std::string(w[1]) + "'");
      }
      have_format = true;
    } else if (w[0] == "element") {
      if (w.size() != 3) fail(where + ": expected 'element <name> <count>'");
      Element element;
      element.name = std::string(w[1]);
      const auto [ptr, ec] = std::from_chars(w[2].data(), w[2].data() + w[2].size(), element.count);
      if (ec != std::errc() || ptr != w[2].data() + w[2].size()) {
        fail(where + ": bad element count '" + std::string(w[2]) + "'");
      }
      header.elements.push_back(std::move(element));
    } else if (w[0] == "property") {
      if (header.elements.empty()) fail(where + ": property before any element");
      Property property;
      if (w.size() == 5 && w[1] == "list") {
        const auto count_type = parse_type(w[2]);
        const auto item_type = parse_type(w[3]);
        if (!count_type || !item_type) fail(where + ": unknown list property type");
        if (*count_type == PlyType::kFloat32 || *count_type == PlyType::kFloat64) {
          fail(where + ": a list count must have an integer type");
        }
        property.is_list = true;
        property.count_type = *count_type;
        property.type = *item_type;
        property.name = std::string(w[4]);
      } else if (w.size() == 3) {
        const auto type = parse_type(w[1]);
        if (!type) fail(where + ": unknown property type '" + std::string(w[1]) + "'");
        property.type = *type;
        property.name = std::string(w[2]);
      } else {
        fail(where + ": malformed property line");
      }
      header.elements.back().properties.push_back(std::move(property));
    } else {
      fail(where + ": unknown keyword '" + std::string(w[0]) + "'");
    }
  }
  if (!ended) fail("the header has no 'end_header' line");
  if (!have_format) fail("the header has no 'format' line");
  header.body_offset = pos;
  return header;
}

/// Reads binary values of any PLY scalar type, as double, bounds-checked.
class BinaryCursor {
 public:
  BinaryCursor(std::string_view bytes, bool big_endian) : bytes_(bytes), big_endian_(big_endian) {}

  std::size_t remaining() const { return bytes_.size() - pos_; }

  void skip(std::uint64_t n, const std::string& what) {
    if (n > remaining()) truncated(what);
    pos_ += static_cast<std::size_t>(n);
  }

  double read(PlyType type, const std::string& what) {
    const std::size_t n = type_size(type);
    if (n > remaining()) truncated(what);
    unsigned char raw[8];
    std::memcpy(raw, bytes_.data() + pos_, n);
    pos_ += n;
    if (big_endian_ != (std::endian::native == std::endian::big)) std::reverse(raw, raw + n);
    switch (type) {
      case PlyType::kInt8:
        return as<std::int8_t>(raw);
      case PlyType::kUint8:
        return as<std::uint8_t>(raw);
      case PlyType::kInt16:
        return as<std::int16_t>(raw);
      case PlyType::kUint16:
        return as<std::uint16_t>(raw);
      case PlyType::kInt32:
        return as<std::int32_t>(raw);
      case PlyType::kUint32:
        return as<std::uint32_t>(raw);
      case PlyType::kFloat32:
        return as<float>(raw);
      case PlyType::kFloat64:
        return as<double>(raw);
    }
    return 0;
  }

 private:
  template <class T>
  static double as(const unsigned char* raw) {
    T v;
    std::memcpy(&v, raw, sizeof(T));
    return static_cast<double>(v);
  }
  [[noreturn]] static void truncated(const std::string& what) {
    fail("the file is truncated (in " + what + ")");
  }

  std::string_view bytes_;
  bool big_endian_;
  std::size_t pos_ = 0;
};

/// Reads whitespace-separated ascii values, parsed exactly in the declared type.
class AsciiCursor {
 public:
  explicit AsciiCursor(std::string_view bytes) : bytes_(bytes) {}

  std::size_t remaining() const { return bytes_.size() - pos_; }

  double read(PlyType type, const std::string& what) {
    while (pos_ < bytes_.size() && is_space(bytes_[pos_])) ++pos_;
    std::size_t end = pos_;
    while (end < bytes_.size() && !is_space(bytes_[end])) ++end;
    if (end == pos_) fail("the file is truncated (in " + what + ")");
    const std::string_view token = bytes_.substr(pos_, end - pos_);
    const char* first = token.data();
    const char* last = token.data() + token.size();
    if (*first == '+') ++first;  // from_chars does not take a leading '+'
    pos_ = end;
    double value = 0;
    std::from_chars_result r{};
    if (type == PlyType::kFloat32) {
      float f = 0;
      r = std::from_chars(first, last, f);
      value = f;
    } else if (type == PlyType::kFloat64) {
      r = std::from_chars(first, last, value);
    } else {
      std::int64_t i = 0;
      r = std::from_chars(first, last, i);
      value = static_cast<double>(i);
    }
    if (r.ec != std::errc() || r.ptr != last) {
      fail("bad number '" + std::string(token.substr(0, 40)) + "' in " + what);
    }
    return value;
  }

 private:
  std::string_view bytes_;
  std::size_t pos_ = 0;
};

/// The fewest bytes one instance of `element` can take; for ascii every value is at least one
/// character and one separator.
std::uint64_t min_instance_bytes(const Element& element, Encoding encoding) {
  std::uint64_t n = 0;
  for (const Property& p : element.properties) {
    if (encoding == Encoding::kAscii) {
      n += 2;
    } else {
      n += p.is_list ? type_size(p.count_type) : type_size(p.type);
    }
  }
  return n;
}

/// Rejects counts that the bytes after the header cannot hold, before any allocation.
void check_counts_fit(const Header& header, std::size_t body_bytes) {
  // One trailing separator may be missing at the end of an ascii file.
  const std::uint64_t available =
      static_cast<std::uint64_t>(body_bytes) + (header.encoding == Encoding::kAscii ? 1 : 0);
  std::uint64_t total = 0;
  for (const Element& e : header.elements) {
    const std::uint64_t per = min_instance_bytes(e, header.encoding);
    if (per == 0) continue;
    if (e.count > available / per || total + e.count * per > available) {
      fail("the header declares " + std::to_string(e.count) + " '" + e.name +
           "' elements, more than the " + std::to_string(body_bytes) +
           " bytes after the header can hold");
    }
    total += e.count * per;
  }
}

bool is_geometry_name(const std::string& name) {
  return name == "x" || name == "y" || name == "z" || name == "nx" || name == "ny" || name == "nz";
}

/// Names whose list form is an error rather than a property to skip: a list cannot be a colour
/// or an intensity.
bool is_attribute_name(const std::string& name) {
  return name == "red" || name == "green" || name == "blue" || name == "alpha" ||
         name == "intensity";
}

/// Where one vertex property's value goes among PointSet::attributes: channel and component, or
/// channel -1 (a geometry property, a list, a repeated name).
struct AttributeSlot {
  int channel = -1;
  int component = 0;
};

AttributeType attribute_type(PlyType t) {
  switch (t) {
    case PlyType::kInt8:
      return AttributeType::kInt8;
    case PlyType::kUint8:
      return AttributeType::kUint8;
    case PlyType::kInt16:
      return AttributeType::kInt16;
    case PlyType::kUint16:
      return AttributeType::kUint16;
    case PlyType::kInt32:
      return AttributeType::kInt32;
    case PlyType::kUint32:
      return AttributeType::kUint32;
    case PlyType::kFloat32:
      return AttributeType::kFloat32;
    case PlyType::kFloat64:
      return AttributeType::kFloat64;
  }
  return AttributeType::kFloat64;
}

/// A property name as an attribute name: characters other than letters, digits and '_' become
/// '_' (validate_attributes' rule), so that every file that loaded before still loads.
std::string attribute_name(const std::string& name) {
  std::string out = name.substr(0, 64);
  for (char& c : out) {
    const bool ok = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9');
    if (!ok) c = '_';
  }
  return out == std::string(kColorAttribute) ? "color_" : out;
}

/// The colour channel's properties (red, green, blue and alpha when present), or empty: red,
/// green and blue must all be present, scalar, and all uchar or all float; otherwise they are
/// scalar channels of their own. Alpha joins when it has the type of the others.
std::vector<int> colour_properties(const Element& vertex, AttributeType& type) {
  std::vector<int> found(4, -1);
  const char* names[4] = {"red", "green", "blue", "alpha"};
  for (std::size_t i = 0; i < vertex.properties.size(); ++i) {
    for (int c = 0; c < 4; ++c) {
      if (vertex.properties[i].name == names[c] && found[std::size_t(c)] < 0) {
        found[std::size_t(c)] = static_cast<int>(i);
      }
    }
  }
  const auto kind = [&](int c) {  // 0 uchar, 1 float, 2 other
    const PlyType t = vertex.properties[std::size_t(found[std::size_t(c)])].type;
    return t == PlyType::kUint8 ? 0 : (t == PlyType::kFloat32 || t == PlyType::kFloat64) ? 1 : 2;
  };
  if (found[0] < 0 || found[1] < 0 || found[2] < 0) return {};
  if (kind(0) == 2 || kind(1) != kind(0) || kind(2) != kind(0)) return {};
  if (found[3] >= 0 && kind(3) != kind(0)) found.pop_back();
  if (found.size() == 4 && found[3] < 0) found.pop_back();
  type = kind(0) == 0 ? AttributeType::kUint8 : AttributeType::kFloat32;
  for (int p : found) {
    if (vertex.properties[std::size_t(p)].type == PlyType::kFloat64) type = AttributeType::kFloat64;
  }
  return found;
}

/// The vertex properties' channels (colour first, then every other scalar in header order), with
/// room for `count` points; slots[i] says where property i goes.
std::vector<AttributeSlot> plan_attributes(const Element& vertex, std::size_t count,
                                           PointAttributes& channels) {
  std::vector<AttributeSlot> slots(vertex.properties.size());
  for (const Property& p : vertex.properties) {
    if (p.is_list && is_attribute_name(p.name)) {
      fail("vertex property '" + p.name + "' is a list; an attribute must be a scalar");
    }
  }
  AttributeType colour_type = AttributeType::kUint8;
  const std::vector<int> colour = colour_properties(vertex, colour_type);
  if (!colour.empty()) {
    channels.push_back({std::string(kColorAttribute), colour_type, int(colour.size()), {}});
    for (std::size_t c = 0; c < colour.size(); ++c) slots[std::size_t(colour[c])] = {0, int(c)};
  }
  for (std::size_t i = 0; i < vertex.properties.size(); ++i) {
    const Property& p = vertex.properties[i];
    if (p.is_list || is_geometry_name(p.name) || slots[i].channel >= 0) continue;
    const std::string name = attribute_name(p.name);
    if (find_attribute(channels, name) != nullptr) continue;  // a repeated name: the first wins
    slots[i] = {static_cast<int>(channels.size()), 0};
    channels.push_back({name, attribute_type(p.type), 1, {}});
  }
  for (PointAttribute& a : channels) a.values.resize(count * std::size_t(a.components));
  return slots;
}

template <class Cursor>
void read_body(const Header& header, Cursor& cursor, PointSet& out) {
  bool have_vertices = false;
  for (const Element& element : header.elements) {
    if (element.properties.empty()) continue;  // nothing stored, whatever the count
    const bool is_vertex = element.name == "vertex" && !have_vertices;
    int px = -1, py = -1, pz = -1, pnx = -1, pny = -1, pnz = -1;
    std::vector<AttributeSlot> slots;
    if (is_vertex) {
      for (std::size_t i = 0; i < element.properties.size(); ++i) {
        const Property& p = element.properties[i];
        int* slot = nullptr;
        if (p.name == "x") slot = &px;
        if (p.name == "y") slot = &py;
        if (p.name == "z") slot = &pz;
        if (p.name == "nx") slot = &pnx;
        if (p.name == "ny") slot = &pny;
        if (p.name == "nz") slot = &pnz;
        if (slot == nullptr) continue;
        if (p.is_list) fail("vertex property '" + p.name + "' is a list");
        if (*slot < 0) *slot = static_cast<int>(i);
      }
      if (px < 0 || py < 0 || pz < 0) fail("the vertex element lacks an x, y or z property");
      have_vertices = true;
      const bool normals = pnx >= 0 && pny >= 0 && pnz >= 0;
      out.positions.resize(static_cast<std::size_t>(element.count));
      if (normals) out.normals.resize(static_cast<std::size_t>(element.count));
      slots = plan_attributes(element, static_cast<std::size_t>(element.count), out.attributes);
    }
    const bool normals = is_vertex && !out.normals.empty();
    const std::string what = "element '" + element.name + "'";
    double values[6] = {0, 0, 0, 0, 0, 0};
    for (std::uint64_t n = 0; n < element.count; ++n) {
      for (std::size_t i = 0; i < element.properties.size(); ++i) {
        const Property& p = element.properties[i];
        if (p.is_list) {
          const double count = cursor.read(p.count_type, what);
          if (!(count >= 0) || count > double(cursor.remaining())) {
            fail("bad list length " + std::to_string(count) + " in " + what);
          }
          if constexpr (std::is_same_v<Cursor, BinaryCursor>) {
            cursor.skip(static_cast<std::uint64_t>(count) * type_size(p.type), what);
          } else {
            for (std::uint64_t j = 0; j < static_cast<std::uint64_t>(count); ++j) {
              cursor.read(p.type, what);
            }
          }
          continue;
        }
        const double v = cursor.read(p.type, what);
        if (!is_vertex) continue;
        const int k = static_cast<int>(i);
        if (k == px) values[0] = v;
        if (k == py) values[1] = v;
        if (k == pz) values[2] = v;
        if (k == pnx) values[3] = v;
        if (k == pny) values[4] = v;
        if (k == pnz) values[5] = v;
        if (const AttributeSlot slot = slots[i]; slot.channel >= 0) {
          PointAttribute& a = out.attributes[std::size_t(slot.channel)];
          a.values[std::size_t(n) * std::size_t(a.components) + std::size_t(slot.component)] = v;
        }
      }
      if (is_vertex) {
        const auto idx = static_cast<std::size_t>(n);
        out.positions[idx] = Vec3(values[0], values[1], values[2]);
        if (normals) out.normals[idx] = Vec3(values[3], values[4], values[5]);
      }
    }
  }
  if (!have_vertices) fail("the file has no 'vertex' element");
}

}  // namespace

namespace io_detail {

PointSet read_ply(std::string_view bytes) {
  const Header header = parse_header(bytes);
  const std::string_view body = bytes.substr(header.body_offset);
  check_counts_fit(header, body.size());
  PointSet out;
  if (header.encoding == Encoding::kAscii) {
    AsciiCursor cursor(body);
    read_body(header, cursor, out);
  } else {
    BinaryCursor cursor(body, header.encoding == Encoding::kBinaryBigEndian);
    read_body(header, cursor, out);
  }
  finish_read(out, "PLY");
  return out;
}

}  // namespace io_detail

}  // namespace mps
