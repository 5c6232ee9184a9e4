#include "ply_stream.h"

#include <algorithm>
#include <bit>
#include <charconv>
#include <cstring>
#include <utility>

#include "mps/error.h"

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
    case Type::kUint8: return 1;
    case Type::kInt16:
    case Type::kUint16: return 2;
    case Type::kFloat64: return 8;
    default: return 4;
  }
}

std::vector<std::string_view> words(std::string_view line) {
  std::vector<std::string_view> out;
  std::size_t i = 0;
  const auto space = [](char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\v' || c == '\f'; };
  while (i < line.size()) {
    while (i < line.size() && space(line[i])) ++i;
    const std::size_t start = i;
    while (i < line.size() && !space(line[i])) ++i;
    if (i > start) out.push_back(line.substr(start, i - start));
  }
  return out;
}

// One header line into `layout`; false for anything core's reader might read otherwise or refuse.
bool take_line(const std::vector<std::string_view>& w, PlyLayout& layout, bool& have_format) {
  if (w[0] == "comment" || w[0] == "obj_info") return true;
  if (w[0] == "format") {
    if (w.size() != 3 || have_format) return false;
    have_format = true;
    if (w[1] == "binary_little_endian") return (layout.big_endian = false, true);
    if (w[1] == "binary_big_endian") return (layout.big_endian = true, true);
    return false;  // ascii, or unknown
  }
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

// The vertex element (the first named "vertex") and its x y z nx ny nz; false when core's reader
// would refuse it (no vertex element, a coordinate missing or a list), and when the vertex has
// other properties: core's reader keeps them as attributes (colour, intensity; issue 26), which
// this stream does not decode yet.
bool find_vertices(PlyLayout& layout) {
  static const char* const kNames[6] = {"x", "y", "z", "nx", "ny", "nz"};
  for (std::size_t e = 0; e < layout.elements.size(); ++e) {
    const PlyLayout::Element& element = layout.elements[e];
    if (element.name != "vertex" || element.properties.empty()) continue;
    layout.vertex_element = e;
    for (std::size_t i = 0; i < element.properties.size(); ++i) {
      bool known = false;
      for (int s = 0; s < 6; ++s) {
        if (element.properties[i].name != kNames[s]) continue;
        if (element.properties[i].is_list) return false;
        if (layout.slots[s] < 0) layout.slots[s] = int(i);
        known = true;
      }
      if (!known) return false;
    }
    return layout.slots[0] >= 0 && layout.slots[1] >= 0 && layout.slots[2] >= 0;
  }
  return false;
}

double value_at(const char* p, Type type, bool swap) {
  unsigned char raw[8];
  const std::size_t n = size_of(type);
  std::memcpy(raw, p, n);
  if (swap) std::reverse(raw, raw + n);
  const auto as = [&](auto v) {
    std::memcpy(&v, raw, sizeof v);
    return double(v);
  };
  switch (type) {
    case Type::kInt8: return as(std::int8_t{});
    case Type::kUint8: return as(std::uint8_t{});
    case Type::kInt16: return as(std::int16_t{});
    case Type::kUint16: return as(std::uint16_t{});
    case Type::kInt32: return as(std::int32_t{});
    case Type::kUint32: return as(std::uint32_t{});
    case Type::kFloat32: return as(float{});
    case Type::kFloat64: return as(double{});
  }
  return 0;
}

}  // namespace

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

PlyStream::PlyStream(PlyLayout layout, std::size_t batch_points,
                     std::function<void(PointSet&)> batch)
    : layout_(std::move(layout)), batch_points_(batch_points), batch_(std::move(batch)) {
  advance();
}

void PlyStream::advance() {
  // Elements with no instances left, or no properties (nothing stored), take no bytes.
  while (element_ < layout_.elements.size()) {
    const PlyLayout::Element& e = layout_.elements[element_];
    if (done_ < e.count && !e.properties.empty()) return;
    ++element_;
    done_ = 0;
  }
}

std::size_t PlyStream::instance(std::string_view bytes) {
  const PlyLayout::Element& element = layout_.elements[element_];
  const bool swap = layout_.big_endian != (std::endian::native == std::endian::big);
  const bool vertex = element_ == layout_.vertex_element;
  double values[6] = {0, 0, 0, 0, 0, 0};
  std::size_t at = 0;
  for (std::size_t i = 0; i < element.properties.size(); ++i) {
    const PlyLayout::Property& p = element.properties[i];
    if (p.is_list) {
      const std::size_t n = size_of(p.count_type);
      if (bytes.size() - at < n) return 0;
      const double count = value_at(bytes.data() + at, p.count_type, swap);
      at += n;
      if (!(count >= 0)) {
        throw InvalidInput("PLY: bad list length " + std::to_string(count) + " in element '" +
                           element.name + "'");
      }
      const double items = count * double(size_of(p.type));
      if (items > double(bytes.size() - at)) return 0;
      at += std::size_t(items);
      continue;
    }
    const std::size_t n = size_of(p.type);
    if (bytes.size() - at < n) return 0;
    if (vertex) {
      for (int s = 0; s < 6; ++s) {
        if (layout_.slots[s] == int(i)) values[s] = value_at(bytes.data() + at, p.type, swap);
      }
    }
    at += n;
  }
  if (vertex) {
    points_.positions.emplace_back(values[0], values[1], values[2]);
    if (layout_.has_normals()) points_.normals.emplace_back(values[3], values[4], values[5]);
    if (points_.size() >= batch_points_) flush();
  }
  return at;
}

void PlyStream::flush() {
  if (points_.empty()) return;
  batch_(points_);
  points_.positions.clear();
  points_.normals.clear();
}

void PlyStream::feed(std::string_view bytes) {
  // An instance cut by the end of the last message: completed from the front of this one (a
  // list instance may span several messages; it is then kept whole until it is in).
  if (!pending_.empty()) {
    pending_.append(bytes);
    std::string carried = std::move(pending_);
    pending_.clear();
    std::string_view rest(carried);
    while (element_ < layout_.elements.size()) {
      const std::size_t used = instance(rest);
      if (used == 0) break;
      rest.remove_prefix(used);
      ++done_;
      advance();
    }
    if (element_ < layout_.elements.size()) pending_.assign(rest);
    return;
  }
  while (element_ < layout_.elements.size() && !bytes.empty()) {
    const std::size_t used = instance(bytes);
    if (used == 0) break;
    bytes.remove_prefix(used);
    ++done_;
    advance();
  }
  // Bytes after the last element are ignored, as core's reader does.
  if (element_ < layout_.elements.size()) pending_.assign(bytes);
}

void PlyStream::finish() {
  if (element_ < layout_.elements.size()) {
    throw InvalidInput("PLY: the file is truncated (in element '" +
                       layout_.elements[element_].name + "')");
  }
  flush();
}

}  // namespace mps::server
