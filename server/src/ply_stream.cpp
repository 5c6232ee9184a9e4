// The body of a PLY payload read as it arrives (ply_stream.h): value by value, so that what is
// held between messages is at most one value's bytes, whatever the elements hold (a list of a
// million items is read, or skipped, as it comes). Each value is read as core's reader reads it
// (io_ply.cpp: BinaryCursor, AsciiCursor, read_body), and each refusal has its message.

#include <algorithm>
#include <bit>
#include <charconv>
#include <cstring>
#include <utility>

#include "mps/error.h"
#include "ply_stream.h"

namespace mps::server {
namespace {

using Type = PlyLayout::Type;

// Core's is_space: the whitespace of ascii PLY (std::isspace without its locale).
bool is_space(char c) {
  return c == ' ' || c == '\t' || c == '\r' || c == '\n' || c == '\v' || c == '\f';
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

double binary_at(const char* p, Type type, bool swap) {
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

// Core's AsciiCursor::read of one whole token: nullopt for a bad number.
std::optional<double> ascii_number(std::string_view token, Type type) {
  const char* first = token.data();
  const char* last = token.data() + token.size();
  if (*first == '+') ++first;  // from_chars does not take a leading '+'
  double value = 0;
  std::from_chars_result r{};
  if (type == Type::kFloat32) {
    float f = 0;
    r = std::from_chars(first, last, f);
    value = f;
  } else if (type == Type::kFloat64) {
    r = std::from_chars(first, last, value);
  } else {
    std::int64_t i = 0;
    r = std::from_chars(first, last, i);
    value = double(i);
  }
  if (r.ec != std::errc() || r.ptr != last) return std::nullopt;
  return value;
}

}  // namespace

PlyStream::PlyStream(PlyLayout layout, std::size_t batch_points,
                     std::function<void(PointSet&)> batch)
    : layout_(std::move(layout)), batch_points_(batch_points), batch_(std::move(batch)) {
  std::size_t values = 0;
  for (const PointAttribute& a : layout_.channels) {
    channel_start_.push_back(values);
    values += std::size_t(a.components);
  }
  attributes_.assign(values, 0);
  points_.attributes = attribute_layout(layout_.channels);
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

void PlyStream::take(std::string_view& bytes, std::size_t n) {
  bytes.remove_prefix(n);
  offset_ += n;
}

void PlyStream::fail(std::string message) {
  error_ = "PLY: " + std::move(message);
  error_in_list_ = in_list_;
}

void PlyStream::truncated() {
  fail("the file is truncated (in element '" + layout_.elements[element_].name + "')");
}

bool PlyStream::binary_value(std::string_view& bytes, Type type, bool at_end, double* out) {
  const std::size_t n = size_of(type);
  const bool swap = layout_.big_endian != (std::endian::native == std::endian::big);
  if (carry_.empty() && bytes.size() >= n) {
    *out = binary_at(bytes.data(), type, swap);
    take(bytes, n);
    return true;
  }
  const std::size_t part = std::min(n - carry_.size(), bytes.size());
  carry_.append(bytes.substr(0, part));
  take(bytes, part);
  if (carry_.size() < n) {
    if (at_end) truncated();
    return false;
  }
  *out = binary_at(carry_.data(), type, swap);
  carry_.clear();
  return true;
}

bool PlyStream::ascii_value(std::string_view& bytes, Type type, bool at_end, double* out) {
  if (carry_.empty()) {
    std::size_t blank = 0;
    while (blank < bytes.size() && is_space(bytes[blank])) ++blank;
    take(bytes, blank);
  }
  std::size_t end = 0;
  while (end < bytes.size() && !is_space(bytes[end])) ++end;
  if (end == bytes.size() && !at_end) {  // the token may go on in the next message
    carry_.append(bytes);
    take(bytes, bytes.size());
    return false;
  }
  std::string_view token = bytes.substr(0, end);
  if (!carry_.empty()) {
    carry_.append(token);
    token = carry_;
  }
  if (token.empty()) {
    truncated();
    return false;
  }
  const std::optional<double> number = ascii_number(token, type);
  if (!number) {
    fail("bad number '" + std::string(token.substr(0, 40)) + "' in element '" +
         layout_.elements[element_].name + "'");
  }
  take(bytes, end);
  carry_.clear();
  if (!number) return false;
  *out = *number;
  return true;
}

bool PlyStream::value(std::string_view& bytes, Type type, bool at_end, double* out) {
  return layout_.ascii ? ascii_value(bytes, type, at_end, out)
                       : binary_value(bytes, type, at_end, out);
}

bool PlyStream::list_items(std::string_view& bytes, bool at_end) {
  const PlyLayout::Property& p = layout_.elements[element_].properties[property_];
  if (!layout_.ascii) {  // skipped as they come
    const std::size_t n = std::size_t(std::min<std::uint64_t>(list_left_, bytes.size()));
    take(bytes, n);
    list_left_ -= n;
    if (list_left_ > 0 && at_end) truncated();
    return list_left_ == 0;
  }
  double item = 0;
  while (list_left_ > 0) {
    if (!value(bytes, p.type, at_end, &item)) return false;
    --list_left_;
  }
  return true;
}

void PlyStream::parse(std::string_view& bytes, bool at_end) {
  while (element_ < layout_.elements.size() && !error_) {
    if (!at_end && bytes.empty()) return;
    const PlyLayout::Element& element = layout_.elements[element_];
    const PlyLayout::Property& p = element.properties[property_];
    if (in_list_) {
      if (!list_items(bytes, at_end)) return;
      in_list_ = false;
      ++property_;
    } else if (p.is_list) {
      double count = 0;
      if (!value(bytes, p.count_type, at_end, &count)) return;
      // Core's reader refuses a count above the bytes left after it: known here only when the
      // list does not end before the body does (finish() then decides).
      if (!(count >= 0)) {
        fail("bad list length " + std::to_string(count) + " in element '" + element.name + "'");
        return;
      }
      in_list_ = true;
      list_count_ = count;
      list_at_ = offset_;
      list_left_ = std::uint64_t(count) * (layout_.ascii ? 1 : size_of(p.type));
    } else {
      double v = 0;
      if (!value(bytes, p.type, at_end, &v)) return;
      if (element_ == layout_.vertex_element) {
        for (int s = 0; s < 6; ++s) {
          if (layout_.slots[s] == int(property_)) values_[s] = v;
        }
        const PlyLayout::AttributeSlot slot = layout_.attribute_slots[property_];
        if (slot.channel >= 0) {
          attributes_[channel_start_[std::size_t(slot.channel)] + std::size_t(slot.component)] = v;
        }
      }
      ++property_;
    }
    if (property_ == element.properties.size()) end_instance();
  }
  // Bytes after the last element are ignored, as core's reader does.
  if (element_ == layout_.elements.size()) take(bytes, bytes.size());
}

void PlyStream::end_instance() {
  if (element_ == layout_.vertex_element) {
    points_.positions.emplace_back(values_[0], values_[1], values_[2]);
    if (layout_.has_normals()) points_.normals.emplace_back(values_[3], values_[4], values_[5]);
    for (std::size_t k = 0; k < points_.attributes.size(); ++k) {
      const auto first = attributes_.begin() + std::ptrdiff_t(channel_start_[k]);
      points_.attributes[k].values.insert(points_.attributes[k].values.end(), first,
                                          first + points_.attributes[k].components);
    }
    if (points_.size() >= batch_points_) flush();
  }
  property_ = 0;
  ++done_;
  advance();
}

void PlyStream::flush() {
  if (points_.empty()) return;
  batch_(points_);
  points_.positions.clear();
  points_.normals.clear();
  for (PointAttribute& a : points_.attributes) a.values.clear();
}

void PlyStream::feed(std::string_view bytes) {
  if (error_) {  // read no further: only the body's size still counts
    offset_ += bytes.size();
    return;
  }
  parse(bytes, false);
  if (error_) offset_ += bytes.size();  // what the refused value left of the message
}

void PlyStream::finish() {
  check_ply_counts_fit(layout_, offset_);
  if (!error_) {
    std::string_view none;
    parse(none, true);
  }
  if (error_) {
    // A list whose count is above the bytes that were left after it: core's reader refuses its
    // count before it reads an item.
    if (error_in_list_ && list_count_ > double(offset_ - list_at_)) {
      throw InvalidInput("PLY: bad list length " + std::to_string(list_count_) + " in element '" +
                         layout_.elements[element_].name + "'");
    }
    throw InvalidInput(*error_);
  }
  flush();
}

}  // namespace mps::server
