// Draco point clouds through Draco's own encoder and decoder. Sequential encoding keeps the point
// order (the kd-tree encoder reorders points, which would break the index correspondence between
// a level and its details); the builder never deduplicates, so duplicate points survive.

#include <draco/compression/decode.h>
#include <draco/compression/encode.h>
#include <draco/core/decoder_buffer.h>
#include <draco/core/encoder_buffer.h>
#include <draco/point_cloud/point_cloud.h>
#include <draco/point_cloud/point_cloud_builder.h>

#include <array>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "io_draco_attributes.h"
#include "io_internal.h"
#include "mps/error.h"
#include "mps/io.h"

namespace mps {
namespace {

/// Reads one 3-component attribute for every point, as double. False when absent.
bool read_attribute(const draco::PointCloud& cloud, draco::GeometryAttribute::Type type,
                    std::vector<Vec3>& out) {
  const draco::PointAttribute* attribute = cloud.GetNamedAttribute(type);
  if (attribute == nullptr) return false;
  const std::string name = draco::GeometryAttribute::TypeToString(type);
  if (attribute->num_components() < 3) {
    throw InvalidInput("Draco: the " + name + " attribute has " +
                       std::to_string(int(attribute->num_components())) +
                       " components; 3 are needed");
  }
  // Bool attributes hold raw payload bytes that need not be 0 or 1 (undefined behaviour to load
  // as bool, found by fuzz/); no point set stores coordinates as booleans.
  if (attribute->data_type() == draco::DT_BOOL || attribute->data_type() == draco::DT_INVALID) {
    throw InvalidInput("Draco: the " + name + " attribute is not numeric");
  }
  const std::size_t n = cloud.num_points();
  out.resize(n);
  std::array<double, 3> value{};
  for (std::size_t i = 0; i < n; ++i) {
    const draco::AttributeValueIndex avi =
        attribute->mapped_index(draco::PointIndex(static_cast<std::uint32_t>(i)));
    // Exactly three components: the payload decides num_components() (up to 127), and
    // converting all of them overflowed a fixed buffer (found by fuzz/).
    if (avi.value() >= attribute->size() ||
        !attribute->ConvertValue<double>(avi, 3, value.data())) {
      throw InvalidInput("Draco: the " + name + " of point " + std::to_string(i) +
                         " cannot be read");
    }
    out[i] = Vec3(value[0], value[1], value[2]);
  }
  return true;
}

}  // namespace

std::string encode_draco(const PointSet& points, const DracoWriteOptions& options) {
  validate_point_set(points, 0, "Draco output");
  if (points.size() > std::numeric_limits<std::uint32_t>::max()) {
    throw InvalidInput("Draco output: too many points");
  }
  if (options.position_bits < 0 || options.position_bits > 30 || options.normal_bits < 0 ||
      options.normal_bits > 30 || options.attribute_bits < 0 || options.attribute_bits > 30) {
    throw InvalidInput("Draco output: quantization bits must be within 0..30");
  }
  if (options.speed < 0 || options.speed > 10) {
    throw InvalidInput("Draco output: speed must be within 0..10");
  }
  const auto n = static_cast<std::uint32_t>(points.size());
  draco::PointCloudBuilder builder;
  builder.Start(n);
  const int position_id =
      builder.AddAttribute(draco::GeometryAttribute::POSITION, 3, draco::DT_FLOAT32);
  int normal_id = -1;
  if (points.has_normals()) {
    normal_id = builder.AddAttribute(draco::GeometryAttribute::NORMAL, 3, draco::DT_FLOAT32);
  }
  io_detail::add_draco_attributes(points.attributes, n, builder);
  std::vector<float> buffer(std::size_t(n) * 3);
  const auto fill = [&](const std::vector<Vec3>& values, int id) {
    for (std::size_t i = 0; i < n; ++i) {
      for (int c = 0; c < 3; ++c) buffer[3 * i + c] = static_cast<float>(values[i][c]);
    }
    builder.SetAttributeValuesForAllPoints(id, buffer.data(), 0);
  };
  fill(points.positions, position_id);
  if (normal_id >= 0) fill(points.normals, normal_id);
  std::unique_ptr<draco::PointCloud> cloud = builder.Finalize(/*deduplicate_points=*/false);
  if (!cloud) throw InvalidInput("Draco output: the point cloud could not be built");

  draco::Encoder encoder;
  encoder.SetEncodingMethod(draco::POINT_CLOUD_SEQUENTIAL_ENCODING);
  encoder.SetSpeedOptions(options.speed, options.speed);
  // Without quantization Draco stores the float32 values as they are: lossless.
  if (options.position_bits > 0) {
    encoder.SetAttributeQuantization(draco::GeometryAttribute::POSITION, options.position_bits);
    if (options.normal_bits > 0) {
      encoder.SetAttributeQuantization(draco::GeometryAttribute::NORMAL, options.normal_bits);
    }
    // Draco quantizes float attributes only; integer ones (8-bit colour) stay exact.
    if (options.attribute_bits > 0) {
      encoder.SetAttributeQuantization(draco::GeometryAttribute::GENERIC, options.attribute_bits);
      encoder.SetAttributeQuantization(draco::GeometryAttribute::COLOR, options.attribute_bits);
    }
  }
  draco::EncoderBuffer out;
  const draco::Status status = encoder.EncodePointCloudToBuffer(*cloud, &out);
  if (!status.ok()) {
    throw InvalidInput(std::string("Draco output: encoding failed: ") + status.error_msg());
  }
  return std::string(out.data(), out.size());
}

void check_draco_header(std::string_view bytes, const char* what) {
  const std::string prefix = std::string(what) + ": ";
  // Header (Draco bitstream 2.x): "DRACO", major, minor, encoder type, method, uint16 flags.
  constexpr std::size_t kHeaderSize = 11;
  if (bytes.size() < kHeaderSize || bytes.substr(0, 5) != "DRACO") {
    throw InvalidInput(prefix + "not a Draco payload (no DRACO header)");
  }
  const auto byte = [&](std::size_t i) { return static_cast<std::uint8_t>(bytes[i]); };
  const unsigned major = byte(5), minor = byte(6), type = byte(7), method = byte(8);
  const unsigned flags = byte(9) | (unsigned(byte(10)) << 8);
  if (flags & 0x8000u) throw InvalidInput(prefix + "Draco metadata is not supported");
  const std::uint64_t limit = kDracoMaxElementsPerByte * bytes.size() + 64;
  const auto check = [&](std::uint64_t count, const char* name) {
    if (count > limit) {
      throw InvalidInput(prefix + "the header claims " + std::to_string(count) + " " + name +
                         ", more than a " + std::to_string(bytes.size()) +
                         "-byte payload can hold");
    }
  };
  std::size_t at = kHeaderSize;
  const auto varint = [&]() {
    std::uint64_t value = 0;
    for (int shift = 0; shift < 64; shift += 7) {
      if (at >= bytes.size()) throw InvalidInput(prefix + "truncated Draco header");
      const std::uint8_t b = byte(at++);
      value |= std::uint64_t(b & 0x7f) << shift;
      if (!(b & 0x80)) return value;
    }
    throw InvalidInput(prefix + "malformed Draco header");
  };
  if (type == 0) {  // point cloud: int32 point count (sequential and kd-tree methods)
    if (bytes.size() < at + 4) throw InvalidInput(prefix + "truncated Draco header");
    std::uint32_t count = 0;
    for (int i = 3; i >= 0; --i) count = (count << 8) | byte(at + std::size_t(i));
    check(count, "points");
  } else if (type == 1) {  // triangle mesh
    if (major < 2 || (major == 2 && minor < 2)) {
      throw InvalidInput(prefix + "Draco mesh bitstream " + std::to_string(major) + "." +
                         std::to_string(minor) + " is not supported (2.2 or later)");
    }
    if (method == 1) ++at;  // Edgebreaker: traversal type, then vertex and face counts
    check(varint(), method == 1 ? "vertices" : "faces");
    check(varint(), method == 1 ? "faces" : "points");
  } else {
    throw InvalidInput(prefix + "unknown Draco geometry type " + std::to_string(type));
  }
}

PointSet decode_draco(std::string_view bytes) {
  if (bytes.empty()) throw InvalidInput("Draco: the input is empty");
  check_draco_header(bytes);
  draco::DecoderBuffer buffer;
  buffer.Init(bytes.data(), bytes.size());
  draco::Decoder decoder;
  auto decoded = decoder.DecodePointCloudFromBuffer(&buffer);
  if (!decoded.ok()) {
    throw InvalidInput(std::string("Draco: cannot decode: ") + decoded.status().error_msg());
  }
  const std::unique_ptr<draco::PointCloud> cloud = std::move(decoded).value();
  if (!cloud) throw InvalidInput("Draco: cannot decode: no geometry");
  PointSet out;
  if (!read_attribute(*cloud, draco::GeometryAttribute::POSITION, out.positions)) {
    throw InvalidInput("Draco: the payload has no POSITION attribute");
  }
  read_attribute(*cloud, draco::GeometryAttribute::NORMAL, out.normals);
  out.attributes = io_detail::read_draco_attributes(*cloud);
  io_detail::finish_read(out, "Draco");
  return out;
}

}  // namespace mps
