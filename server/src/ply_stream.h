#pragma once
// A binary PLY payload decoded as it arrives (an upload stored chunk by chunk, never whole): the
// header once it is in, then each element's instances as their bytes come, the vertices handed
// on in batches. Only what core's reader (read_point_set) reads the same way is taken here: a
// binary header it would accept. Anything else (ascii, an odd header) is left to that reader,
// on the whole payload, so that every refusal and message stays its.

#include <cstddef>
#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "mps/point_set.h"

namespace mps::server {

/// What the stream reads of a binary PLY header.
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
  bool big_endian = false;
  std::vector<Element> elements;
  std::size_t body_offset = 0;  ///< bytes of the header, end_header's line included
  std::size_t vertex_element = 0;
  int slots[6] = {-1, -1, -1, -1, -1, -1};  ///< x y z nx ny nz: property indexes in it
  bool has_normals() const { return slots[3] >= 0 && slots[4] >= 0 && slots[5] >= 0; }
  std::uint64_t vertex_count() const { return elements[vertex_element].count; }
};

/// Reads the header at the start of `bytes`. `*complete` says whether its end_header line has
/// arrived; once it has, the layout, or nullopt when the stream does not take it (ascii, anything
/// core's reader would refuse or might read otherwise: that reader then reads the payload whole).
std::optional<PlyLayout> read_ply_layout(std::string_view bytes, bool* complete);

/// The body of a binary PLY, fed as it arrives; `batch` receives the vertices, at most
/// `batch_points` at a time, in order (the last batch on finish()).
class PlyStream {
 public:
  PlyStream(PlyLayout layout, std::size_t batch_points, std::function<void(PointSet&)> batch);

  /// Parses what `bytes` completes; keeps an instance cut in two for the next call.
  void feed(std::string_view bytes);
  /// The payload ended: InvalidInput ("PLY: the file is truncated ...") if an element is
  /// incomplete; hands on the last batch.
  void finish();

 private:
  // Parses one instance of the current element at the start of `bytes`: the bytes it took, or 0
  // when they do not hold all of it yet.
  std::size_t instance(std::string_view bytes);
  void advance();  // to the next instance, or the next element with any
  void flush();

  PlyLayout layout_;
  std::size_t batch_points_;
  std::function<void(PointSet&)> batch_;
  std::size_t element_ = 0;
  std::uint64_t done_ = 0;  ///< instances of the current element read
  std::string pending_;     ///< an instance's start, cut by the end of a message
  PointSet points_;
};

}  // namespace mps::server
