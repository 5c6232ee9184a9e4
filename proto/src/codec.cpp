#include "mps/wire/codec.h"

#include "mps/io.h"

#include <draco/attributes/point_attribute.h>
#include <draco/compression/config/compression_shared.h>
#include <draco/compression/decode.h>
#include <draco/compression/entropy/symbol_decoding.h>
#include <draco/compression/entropy/symbol_encoding.h>
#include <draco/compression/expert_encode.h>
#include <draco/core/decoder_buffer.h>
#include <draco/core/encoder_buffer.h>
#include <draco/core/varint_decoding.h>
#include <draco/core/varint_encoding.h>
#include <draco/point_cloud/point_cloud.h>
#include <Eigen/Geometry>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <optional>
#include <utility>

#include "codec_attributes.h"
#include "codec_internal.h"
#include "mps/error.h"
#include "mps/knn.h"
#include "mps/synthesis.h"

namespace mps::wire {
namespace {

int clamp_speed(int speed) { return std::clamp(speed, 0, 10); }

// Adds an attribute of `components` values per point with identity mapping, filled from `fill`
// (called with the point index and a pointer to `components` values of type T).
template <typename T, typename Fill>
int add_attribute(draco::PointCloud& pc, draco::GeometryAttribute::Type type, int components,
                  draco::DataType data_type, std::uint32_t unique_id, Fill fill) {
  draco::PointAttribute attribute;
  attribute.Init(type, static_cast<std::int8_t>(components), data_type, false, pc.num_points());
  std::vector<T> value(static_cast<std::size_t>(components));
  for (draco::PointIndex::ValueType i = 0; i < pc.num_points(); ++i) {
    fill(i, value.data());
    attribute.SetAttributeValue(draco::AttributeValueIndex(i), value.data());
  }
  attribute.set_unique_id(unique_id);
  const int id = pc.AddAttribute(std::make_unique<draco::PointAttribute>(std::move(attribute)));
  // AddAttribute assigns unique ids itself; restore ours.
  pc.attribute(id)->set_unique_id(unique_id);
  return id;
}

// A 3-component attribute of `values` (float64 or float32), its unique id its role.
int add_vec3_attribute(draco::PointCloud& pc, draco::GeometryAttribute::Type role,
                       const std::vector<Vec3>& values, bool doubles) {
  if (doubles) {
    return add_attribute<double>(pc, role, 3, draco::DT_FLOAT64, role, [&](auto i, double* v) {
      for (int c = 0; c < 3; ++c) v[c] = values[i][c];
    });
  }
  return add_attribute<float>(pc, role, 3, draco::DT_FLOAT32, role, [&](auto i, float* v) {
    for (int c = 0; c < 3; ++c) v[c] = static_cast<float>(values[i][c]);
  });
}

std::string encode(const draco::PointCloud& pc, draco::ExpertEncoder& encoder, int speed,
                   bool kd_tree = false) {
  // Sequential encoding keeps point order; kd-tree encoding reorders the points.
  encoder.SetEncodingMethod(kd_tree ? draco::POINT_CLOUD_KD_TREE_ENCODING
                                    : draco::POINT_CLOUD_SEQUENTIAL_ENCODING);
  encoder.SetSpeedOptions(clamp_speed(speed), clamp_speed(speed));
  draco::EncoderBuffer buffer;
  const draco::Status status = encoder.EncodeToBuffer(&buffer);
  if (!status.ok()) {
    throw InvalidInput("Draco encoding failed: " + status.error_msg_string());
  }
  (void)pc;
  return std::string(buffer.data(), buffer.size());
}

std::unique_ptr<draco::PointCloud> decode_cloud(std::string_view bytes, const char* what) {
  if (bytes.empty()) throw InvalidInput(std::string(what) + ": empty Draco payload");
  check_draco_header(bytes, what);
  draco::DecoderBuffer buffer;
  buffer.Init(bytes.data(), bytes.size());
  draco::Decoder decoder;
  auto decoded = decoder.DecodePointCloudFromBuffer(&buffer);
  if (!decoded.ok()) {
    throw InvalidInput(std::string(what) + ": corrupted or truncated Draco payload (" +
                       decoded.status().error_msg_string() + ")");
  }
  std::unique_ptr<draco::PointCloud> pc = std::move(decoded).value();
  if (!pc) throw InvalidInput(std::string(what) + ": Draco payload decoded to nothing");
  return pc;
}

// Reads `components` values of point i as OutT, or throws.
template <typename OutT>
void read_value(const draco::PointAttribute& attribute, draco::PointIndex::ValueType i,
                int components, OutT* out, const char* what) {
  // A bool attribute's bytes come from the payload and need not be 0 or 1: loading them as bool
  // is undefined behaviour (found by fuzz/).
  if (attribute.data_type() == draco::DT_BOOL || attribute.data_type() == draco::DT_INVALID) {
    throw InvalidInput(std::string(what) + ": non-numeric attribute in Draco payload");
  }
  if (!attribute.ConvertValue<OutT>(attribute.mapped_index(draco::PointIndex(i)),
                                    static_cast<std::int8_t>(components), out)) {
    throw InvalidInput(std::string(what) + ": unreadable attribute value in Draco payload");
  }
}

}  // namespace

std::string encode_points(const PointSet& points, const PointEncoding& encoding) {
  if (points.has_normals() && points.normals.size() != points.size()) {
    throw InvalidInput("encode_points: normals and positions differ in count");
  }
  draco::PointCloud pc;
  pc.set_num_points(static_cast<draco::PointIndex::ValueType>(points.size()));
  const bool doubles = encoding.precision == Precision::kFloat64;
  const int position_id =
      add_vec3_attribute(pc, draco::GeometryAttribute::POSITION, points.positions, doubles);
  const int normal_id =
      points.has_normals() && encoding.with_normals
          ? add_vec3_attribute(pc, draco::GeometryAttribute::NORMAL, points.normals, doubles)
          : -1;

  const bool quantized = encoding.precision == Precision::kQuantized;
  const bool quantize_floats = quantized && encoding.attribute_bits > 0;
  std::vector<int> float_ids;
  detail::add_attributes(pc, points, encoding.attributes, quantize_floats, &float_ids);

  draco::ExpertEncoder encoder(pc);
  if (quantized) {
    encoder.SetAttributeQuantization(position_id, clamp_bits(encoding.position_bits, "position"));
    if (normal_id >= 0) {
      encoder.SetAttributeQuantization(normal_id, clamp_bits(encoding.normal_bits, "normal"));
    }
    for (const int id : float_ids) {
      if (quantize_floats) {
        encoder.SetAttributeQuantization(id, clamp_bits(encoding.attribute_bits, "attribute"));
      }
    }
  }
  // Draco's kd-tree encoding takes integer or quantized values only.
  const bool kd_tree = encoding.any_order && quantized && (float_ids.empty() || quantize_floats);
  return encode(pc, encoder, encoding.speed, kd_tree);
}

namespace {

// The points of a decoded cloud: POSITION, and NORMAL when it has 3 components.
PointSet points_of(const draco::PointCloud& pc, const char* what) {
  const draco::PointAttribute* position = pc.GetNamedAttribute(draco::GeometryAttribute::POSITION);
  if (position == nullptr || position->num_components() != 3) {
    throw InvalidInput(std::string(what) + ": Draco payload has no 3-component POSITION attribute");
  }
  const draco::PointAttribute* normal = pc.GetNamedAttribute(draco::GeometryAttribute::NORMAL);
  if (normal != nullptr && normal->num_components() != 3) normal = nullptr;

  PointSet out;
  const auto n = pc.num_points();
  out.positions.resize(n);
  if (normal != nullptr) out.normals.resize(n);
  std::array<double, 3> v{};
  for (draco::PointIndex::ValueType i = 0; i < n; ++i) {
    read_value(*position, i, 3, v.data(), what);
    out.positions[i] = Vec3(v[0], v[1], v[2]);
    if (normal != nullptr) {
      read_value(*normal, i, 3, v.data(), what);
      out.normals[i] = Vec3(v[0], v[1], v[2]);
    }
  }
  return out;
}

}  // namespace

PointSet decode_points(std::string_view bytes) {
  return points_of(*decode_cloud(bytes, "point payload"), "point payload");
}

PointSet decode_points(std::string_view bytes, const PointAttributes& layout) {
  const auto pc = decode_cloud(bytes, "point payload");
  PointSet out = points_of(*pc, "point payload");
  out.attributes = detail::read_attributes(*pc, layout, "point payload");
  return out;
}

std::string encode_delta(const PointDelta& delta, const PointEncoding& encoding) {
  if (delta.indices.size() != delta.points.size()) {
    throw InvalidInput("encode_delta: indices and points of different counts");
  }
  if (delta.indices.empty()) return {};
  draco::PointCloud pc;
  pc.set_num_points(static_cast<draco::PointIndex::ValueType>(delta.size()));
  const bool doubles = encoding.precision == Precision::kFloat64;
  const int position_id =
      add_vec3_attribute(pc, draco::GeometryAttribute::POSITION, delta.points.positions, doubles);
  const int normal_id =
      delta.points.has_normals() && encoding.with_normals
          ? add_vec3_attribute(pc, draco::GeometryAttribute::NORMAL, delta.points.normals, doubles)
          : -1;
  add_attribute<std::uint32_t>(pc, draco::GeometryAttribute::GENERIC, 1, draco::DT_UINT32,
                               draco::GeometryAttribute::GENERIC,
                               [&](auto i, std::uint32_t* v) { v[0] = delta.indices[i]; });
  // Channels after the index (its GENERIC comes first: decode_delta finds it by type).
  if (!encoding.attributes.empty()) {
    detail::add_attributes(pc, delta.points, encoding.attributes, false, nullptr);
  }
  draco::ExpertEncoder encoder(pc);
  if (encoding.precision == Precision::kQuantized) {
    encoder.SetAttributeQuantization(position_id, clamp_bits(encoding.position_bits, "position"));
    if (normal_id >= 0) {
      encoder.SetAttributeQuantization(normal_id, clamp_bits(encoding.normal_bits, "normal"));
    }
  }
  return encode(pc, encoder, encoding.speed);
}

namespace {

// The delta of a decoded payload (without its channels).
PointDelta delta_of(const draco::PointCloud& pc, std::size_t delta_points) {
  PointDelta out;
  out.points = points_of(pc, "delta payload");
  const draco::PointAttribute* index = pc.GetNamedAttribute(draco::GeometryAttribute::GENERIC);
  if (index == nullptr || index->num_components() != 1) {
    throw InvalidInput("delta payload: no index attribute");
  }
  const auto n = pc.num_points();
  if (n != delta_points || out.points.size() != n) {
    throw InvalidInput("delta payload: " + std::to_string(n) + " points, expected " +
                       std::to_string(delta_points));
  }
  out.indices.resize(n);
  for (draco::PointIndex::ValueType i = 0; i < n; ++i) {
    std::uint32_t v = 0;
    read_value(*index, i, 1, &v, "delta payload");
    out.indices[i] = v;
  }
  return out;
}

}  // namespace

PointDelta decode_delta(std::string_view bytes, std::size_t delta_points) {
  if (bytes.empty() && delta_points == 0) return {};
  return delta_of(*decode_cloud(bytes, "delta payload"), delta_points);
}

PointDelta decode_delta(std::string_view bytes, std::size_t delta_points,
                        const PointAttributes& layout) {
  if (layout.empty()) return decode_delta(bytes, delta_points);
  PointDelta out;
  if (bytes.empty() && delta_points == 0) {
    out.points.attributes = attribute_layout(layout);
    return out;
  }
  const auto pc = decode_cloud(bytes, "delta payload");
  out = delta_of(*pc, delta_points);
  out.points.attributes = detail::read_attributes(*pc, layout, "delta payload");
  return out;
}

std::vector<std::string_view> split_chunks(std::string_view payload, std::size_t max_bytes) {
  if (max_bytes == 0) max_bytes = 1;
  std::vector<std::string_view> chunks;
  std::size_t offset = 0;
  do {
    const std::size_t len = std::min(max_bytes, payload.size() - offset);
    chunks.push_back(payload.substr(offset, len));
    offset += len;
  } while (offset < payload.size());
  return chunks;
}

}  // namespace mps::wire
