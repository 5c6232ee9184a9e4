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
  const std::size_t n = cloud.num_points();
  out.resize(n);
  std::array<double, 16> value{};
  for (std::size_t i = 0; i < n; ++i) {
    const draco::AttributeValueIndex avi =
        attribute->mapped_index(draco::PointIndex(static_cast<std::uint32_t>(i)));
    if (avi.value() >= attribute->size() ||
        !attribute->ConvertValue<double>(avi, attribute->num_components(), value.data())) {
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
      options.normal_bits > 30) {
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
  }
  draco::EncoderBuffer out;
  const draco::Status status = encoder.EncodePointCloudToBuffer(*cloud, &out);
  if (!status.ok()) {
    throw InvalidInput(std::string("Draco output: encoding failed: ") + status.error_msg());
  }
  return std::string(out.data(), out.size());
}

PointSet decode_draco(std::string_view bytes) {
  if (bytes.empty()) throw InvalidInput("Draco: the input is empty");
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
  io_detail::finish_read(out, "Draco");
  return out;
}

}  // namespace mps
