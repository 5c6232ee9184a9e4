#pragma once
// A PLY payload decoded as it arrives (an upload stored chunk by chunk, never whole): the header
// once it is in, then each value as its bytes come, the vertices handed on in batches. Binary
// (either endianness) and ascii bodies, and every vertex property core's reader keeps as an
// attribute (colour, intensity, any other scalar; issue 26), read as read_point_set reads them:
// the same values, channels and refusals. A header core's reader would refuse, or one this
// stream does not take, is left to that reader on the whole payload, so that its message stays.
// ply_stream_layout.cpp reads the header; ply_stream.cpp the body.

#include <cstddef>
#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "mps/point_set.h"

namespace mps::server {

/// What the stream reads of a PLY header.
struct PlyLayout {
  enum class Type : std::uint8_t { kInt8, kUint8, kInt16, kUint16, kInt32, kUint32, kFloat32, kFloat64 };
  struct Property {
    std::string name;
    Type type = Type::kFloat32;  ///< the item type of a list
    bool is_list = false;
    Type count_type = Type::kUint8;
  };
  struct Element {
    std::string name;
    std::uint64_t count = 0;
    std::vector<Property> properties;
  };
  /// Where a vertex property's value goes among `channels`: channel and component, or channel
  /// -1 (a coordinate, a normal, a list, a repeated name).
  struct AttributeSlot {
    int channel = -1;
    int component = 0;
  };
  bool ascii = false;
  bool big_endian = false;
  std::vector<Element> elements;
  std::size_t body_offset = 0;  ///< bytes of the header, end_header's line included
  std::size_t vertex_element = 0;
  int slots[6] = {-1, -1, -1, -1, -1, -1};  ///< x y z nx ny nz: property indexes in it
  /// The attribute channels core's reader makes of the vertex (no values), and each vertex
  /// property's slot among them (as many as the vertex has properties).
  PointAttributes channels;
  std::vector<AttributeSlot> attribute_slots;
  bool has_normals() const { return slots[3] >= 0 && slots[4] >= 0 && slots[5] >= 0; }
  std::uint64_t vertex_count() const { return elements[vertex_element].count; }
  /// Values of one vertex: coordinates, normals and every attribute component.
  std::size_t values_per_point() const;
};

/// Reads the header at the start of `bytes`. `*complete` says whether its end_header line has
/// arrived; once it has, the layout, or nullopt when the stream does not take it (anything core's
/// reader would refuse in the header or at the vertex element's start, or might read otherwise:
/// that reader then reads the payload whole).
std::optional<PlyLayout> read_ply_layout(std::string_view bytes, bool* complete);

/// Core's reader's first check of a body of `body_bytes` (check_counts_fit): InvalidInput "PLY:
/// the header declares N 'e' elements, more than the B bytes after the header can hold".
void check_ply_counts_fit(const PlyLayout& layout, std::uint64_t body_bytes);

/// The body of a PLY, fed as it arrives; `batch` receives the vertices (positions, normals and
/// attribute values as read, nothing checked), at most `batch_points` at a time, in order (the
/// last batch on finish()).
///
/// Core's reader checks the element counts against the body's size before it reads a value, so
/// no refusal of a value can be given before the body's end: feed() keeps the first problem it
/// meets (and reads no further), and finish() gives them in core's reader's order.
class PlyStream {
 public:
  PlyStream(PlyLayout layout, std::size_t batch_points, std::function<void(PointSet&)> batch);

  /// Parses what `bytes` completes; keeps a value cut in two for the next call.
  void feed(std::string_view bytes);
  /// The payload ended: InvalidInput, as core's reader gives it, for counts the body cannot hold,
  /// then for the first value it could not read (a bad number, a bad list length, a truncated
  /// element); hands on the last batch.
  void finish();
  /// Bytes of a value carried between messages (an ascii number cut in two; at most 7 binary).
  std::size_t carried_bytes() const { return carry_.size(); }
  /// Whether a value could not be read (feed() then reads no further).
  bool failed() const { return error_.has_value(); }

 private:
  // Reads on from `bytes` (consumed as they are read) until they run out; `at_end` when no bytes
  // follow them, so that what is missing is a refusal rather than a wait.
  void parse(std::string_view& bytes, bool at_end);
  // The next value of `type`: false when `bytes` ran out first (a part carried) or it was refused
  // (error_ set).
  bool value(std::string_view& bytes, PlyLayout::Type type, bool at_end, double* out);
  bool binary_value(std::string_view& bytes, PlyLayout::Type type, bool at_end, double* out);
  bool ascii_value(std::string_view& bytes, PlyLayout::Type type, bool at_end, double* out);
  // The items of the list being read: false when `bytes` ran out first.
  bool list_items(std::string_view& bytes, bool at_end);
  void take(std::string_view& bytes, std::size_t n);
  void fail(std::string message);
  void truncated();
  void end_instance();
  void advance();  // to the next element with instances and properties
  void flush();

  PlyLayout layout_;
  std::size_t batch_points_;
  std::function<void(PointSet&)> batch_;
  std::size_t element_ = 0;
  std::uint64_t done_ = 0;    ///< instances of the current element read
  std::size_t property_ = 0;  ///< the next property of the instance
  // The list being read: its count, the body offset after the count (core's reader refuses a
  // count above the bytes left there), and its items (binary: bytes) still to read.
  bool in_list_ = false;
  double list_count_ = 0;
  std::uint64_t list_at_ = 0;
  std::uint64_t list_left_ = 0;
  std::uint64_t offset_ = 0;  ///< body bytes read (carried ones included)
  std::string carry_;         ///< a value's start, cut by the end of a message
  std::optional<std::string> error_;
  bool error_in_list_ = false;  ///< the list state above is error_'s
  double values_[6] = {0, 0, 0, 0, 0, 0};
  std::vector<double> attributes_;  ///< the vertex's attribute values, channel by channel
  std::vector<std::size_t> channel_start_;  ///< each channel's first index in attributes_
  PointSet points_;
};

}  // namespace mps::server
