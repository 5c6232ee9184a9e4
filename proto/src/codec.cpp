#include "mps/wire/codec.h"

#include <draco/attributes/point_attribute.h>
#include <draco/compression/config/compression_shared.h>
#include <draco/compression/decode.h>
#include <draco/compression/expert_encode.h>
#include <draco/core/decoder_buffer.h>
#include <draco/core/encoder_buffer.h>
#include <draco/point_cloud/point_cloud.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>

#include "mps/error.h"

namespace mps::wire {
namespace {

// Role tags stored as the attributes' unique ids, so a decoder can check the layout instead of
// trusting attribute order.
enum DetailAttribute : std::uint32_t {
  kAttrT0 = 1,
  kAttrEdges = 2,
  kAttrBetas = 3,
  kAttrDelta = 4,
  kAttrDeltaTilde = 5,
};

int clamp_bits(int bits, const char* what) {
  if (bits < 1 || bits > 30) {
    throw InvalidInput(std::string(what) + " quantization bits must be in 1..30, got " +
                       std::to_string(bits));
  }
  return bits;
}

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

std::string encode(const draco::PointCloud& pc, draco::ExpertEncoder& encoder, int speed) {
  // Sequential encoding keeps point order; kd-tree encoding would reorder the points.
  encoder.SetEncodingMethod(draco::POINT_CLOUD_SEQUENTIAL_ENCODING);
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
  if (!attribute.ConvertValue<OutT>(attribute.mapped_index(draco::PointIndex(i)),
                                    static_cast<std::int8_t>(components), out)) {
    throw InvalidInput(std::string(what) + ": unreadable attribute value in Draco payload");
  }
}

const draco::PointAttribute& attribute_by_role(const draco::PointCloud& pc, std::uint32_t role,
                                               int components, const char* what) {
  for (int a = 0; a < pc.num_attributes(); ++a) {
    const draco::PointAttribute* attribute = pc.attribute(a);
    if (attribute != nullptr && attribute->unique_id() == role) {
      if (attribute->num_components() != components ||
          attribute->attribute_type() != draco::GeometryAttribute::GENERIC) {
        throw InvalidInput(std::string("detail payload: attribute ") + what +
                           " has the wrong layout");
      }
      return *attribute;
    }
  }
  throw InvalidInput(std::string("detail payload: attribute ") + what + " is missing");
}

}  // namespace

std::string encode_points(const PointSet& points, const PointEncoding& encoding) {
  if (points.has_normals() && points.normals.size() != points.size()) {
    throw InvalidInput("encode_points: normals and positions differ in count");
  }
  draco::PointCloud pc;
  pc.set_num_points(static_cast<draco::PointIndex::ValueType>(points.size()));
  const bool doubles = encoding.precision == Precision::kFloat64;
  const draco::DataType type = doubles ? draco::DT_FLOAT64 : draco::DT_FLOAT32;
  auto add_vec3 = [&](draco::GeometryAttribute::Type role, const std::vector<Vec3>& values) {
    if (doubles) {
      return add_attribute<double>(pc, role, 3, type, role, [&](auto i, double* v) {
        for (int c = 0; c < 3; ++c) v[c] = values[i][c];
      });
    }
    return add_attribute<float>(pc, role, 3, type, role, [&](auto i, float* v) {
      for (int c = 0; c < 3; ++c) v[c] = static_cast<float>(values[i][c]);
    });
  };
  const int position_id = add_vec3(draco::GeometryAttribute::POSITION, points.positions);
  const int normal_id =
      points.has_normals() ? add_vec3(draco::GeometryAttribute::NORMAL, points.normals) : -1;

  draco::ExpertEncoder encoder(pc);
  if (encoding.precision == Precision::kQuantized) {
    encoder.SetAttributeQuantization(position_id, clamp_bits(encoding.position_bits, "position"));
    if (normal_id >= 0) {
      encoder.SetAttributeQuantization(normal_id, clamp_bits(encoding.normal_bits, "normal"));
    }
  }
  return encode(pc, encoder, encoding.speed);
}

PointSet decode_points(std::string_view bytes) {
  const auto pc = decode_cloud(bytes, "point payload");
  const draco::PointAttribute* position = pc->GetNamedAttribute(draco::GeometryAttribute::POSITION);
  if (position == nullptr || position->num_components() != 3) {
    throw InvalidInput("point payload: Draco payload has no 3-component POSITION attribute");
  }
  const draco::PointAttribute* normal = pc->GetNamedAttribute(draco::GeometryAttribute::NORMAL);
  if (normal != nullptr && normal->num_components() != 3) normal = nullptr;

  PointSet out;
  const auto n = pc->num_points();
  out.positions.resize(n);
  if (normal != nullptr) out.normals.resize(n);
  std::array<double, 3> v{};
  for (draco::PointIndex::ValueType i = 0; i < n; ++i) {
    read_value(*position, i, 3, v.data(), "point payload");
    out.positions[i] = Vec3(v[0], v[1], v[2]);
    if (normal != nullptr) {
      read_value(*normal, i, 3, v.data(), "point payload");
      out.normals[i] = Vec3(v[0], v[1], v[2]);
    }
  }
  return out;
}

std::string encode_details(const DetailLevel& details, const DetailEncoding& encoding) {
  const std::size_t n = details.size();
  if (details.beta1.size() != n || details.beta2.size() != n || details.delta.size() != n) {
    throw InvalidInput("encode_details: detail arrays differ in size");
  }
  const bool tilde = encoding.with_delta_tilde;
  if (tilde && details.delta_tilde.size() != n) {
    throw InvalidInput("encode_details: delta_tilde requested but not stored");
  }
  for (const auto& t : details.triangles) {
    if (std::max({t[0], t[1], t[2]}) > static_cast<Index>(std::numeric_limits<std::int32_t>::max())) {
      throw InvalidInput("encode_details: triangle index beyond int32");
    }
  }
  draco::PointCloud pc;
  pc.set_num_points(static_cast<draco::PointIndex::ValueType>(n));
  const auto generic = draco::GeometryAttribute::GENERIC;
  const int t0_id = add_attribute<std::int32_t>(
      pc, generic, 1, draco::DT_INT32, kAttrT0,
      [&](auto i, std::int32_t* v) { v[0] = static_cast<std::int32_t>(details.triangles[i][0]); });
  // t1 and t2 are neighbours of t0 in the coarse level: their offsets from t0 are small, but
  // unrelated from one point to the next, so they are entropy-coded without delta prediction.
  const int edges_id =
      add_attribute<std::int32_t>(pc, generic, 2, draco::DT_INT32, kAttrEdges,
                                  [&](auto i, std::int32_t* v) {
                                    const auto& t = details.triangles[i];
                                    v[0] = static_cast<std::int32_t>(t[1]) -
                                           static_cast<std::int32_t>(t[0]);
                                    v[1] = static_cast<std::int32_t>(t[2]) -
                                           static_cast<std::int32_t>(t[0]);
                                  });
  const int betas_id = add_attribute<float>(pc, generic, 2, draco::DT_FLOAT32, kAttrBetas,
                                            [&](auto i, float* v) {
                                              v[0] = details.beta1[i];
                                              v[1] = details.beta2[i];
                                            });
  const int delta_id = add_attribute<float>(pc, generic, 1, draco::DT_FLOAT32, kAttrDelta,
                                            [&](auto i, float* v) { v[0] = details.delta[i]; });
  const int tilde_id =
      tilde ? add_attribute<float>(pc, generic, 1, draco::DT_FLOAT32, kAttrDeltaTilde,
                                   [&](auto i, float* v) { v[0] = details.delta_tilde[i]; })
            : -1;

  draco::ExpertEncoder encoder(pc);
  encoder.SetAttributePredictionScheme(t0_id, draco::PREDICTION_DIFFERENCE);
  encoder.SetAttributePredictionScheme(edges_id, draco::PREDICTION_NONE);
  if (!encoding.lossless) {
    const int bits = clamp_bits(encoding.bits, "detail");
    encoder.SetAttributeQuantization(betas_id, bits);
    encoder.SetAttributeQuantization(delta_id, bits);
    if (tilde_id >= 0) encoder.SetAttributeQuantization(tilde_id, bits);
  }
  return encode(pc, encoder, encoding.speed);
}

DetailLevel decode_details(std::string_view bytes, std::size_t coarse_points) {
  const auto pc = decode_cloud(bytes, "detail payload");
  const auto& t0 = attribute_by_role(*pc, kAttrT0, 1, "t0");
  const auto& edges = attribute_by_role(*pc, kAttrEdges, 2, "t1-t0, t2-t0");
  const auto& betas = attribute_by_role(*pc, kAttrBetas, 2, "beta");
  const auto& delta = attribute_by_role(*pc, kAttrDelta, 1, "delta");
  const draco::PointAttribute* tilde = nullptr;
  for (int a = 0; a < pc->num_attributes(); ++a) {
    if (pc->attribute(a)->unique_id() == kAttrDeltaTilde) {
      tilde = &attribute_by_role(*pc, kAttrDeltaTilde, 1, "delta_tilde");
    }
  }
  const auto n = pc->num_points();
  DetailLevel out;
  out.triangles.resize(n);
  out.beta1.resize(n);
  out.beta2.resize(n);
  out.delta.resize(n);
  if (tilde != nullptr) out.delta_tilde.resize(n);
  const auto in_range = [&](std::int64_t index) {
    return index >= 0 && static_cast<std::uint64_t>(index) < coarse_points;
  };
  std::int32_t a = 0;
  std::array<std::int32_t, 2> e{};
  std::array<float, 2> b{};
  float d = 0;
  for (draco::PointIndex::ValueType i = 0; i < n; ++i) {
    read_value(t0, i, 1, &a, "detail payload");
    read_value(edges, i, 2, e.data(), "detail payload");
    const std::int64_t i1 = std::int64_t(a) + e[0];
    const std::int64_t i2 = std::int64_t(a) + e[1];
    if (!in_range(a) || !in_range(i1) || !in_range(i2)) {
      throw InvalidInput("detail payload: triangle of point " + std::to_string(i) +
                         " references a point outside the coarser level (" +
                         std::to_string(coarse_points) + " points)");
    }
    out.triangles[i] = {static_cast<Index>(a), static_cast<Index>(i1), static_cast<Index>(i2)};
    read_value(betas, i, 2, b.data(), "detail payload");
    out.beta1[i] = b[0];
    out.beta2[i] = b[1];
    read_value(delta, i, 1, &d, "detail payload");
    out.delta[i] = d;
    if (tilde != nullptr) {
      read_value(*tilde, i, 1, &d, "detail payload");
      out.delta_tilde[i] = d;
    }
    if (!std::isfinite(out.beta1[i]) || !std::isfinite(out.beta2[i]) ||
        !std::isfinite(out.delta[i])) {
      throw InvalidInput("detail payload: non-finite detail scalar at point " + std::to_string(i));
    }
  }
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
