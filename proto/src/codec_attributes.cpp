#include "codec_attributes.h"

#include <draco/attributes/point_attribute.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <memory>

#include "mps/error.h"

namespace mps::wire::detail {
namespace {

// Unique ids of attribute channels: clear of POSITION's, NORMAL's and the delta index's (their
// roles, 0..4).
constexpr std::uint32_t kFirstChannelId = 16;

template <typename T>
int add_channel(draco::PointCloud& pc, const PointAttribute& a, draco::DataType type,
                std::uint32_t unique_id) {
  const auto role =
      a.is_color() ? draco::GeometryAttribute::COLOR : draco::GeometryAttribute::GENERIC;
  draco::PointAttribute attribute;
  attribute.Init(role, static_cast<std::int8_t>(a.components), type, false, pc.num_points());
  std::array<T, 4> value{};
  const std::size_t m = std::size_t(a.components);
  for (draco::PointIndex::ValueType i = 0; i < pc.num_points(); ++i) {
    for (std::size_t c = 0; c < m; ++c) value[c] = static_cast<T>(a.values[i * m + c]);
    attribute.SetAttributeValue(draco::AttributeValueIndex(i), value.data());
  }
  const int id = pc.AddAttribute(std::make_unique<draco::PointAttribute>(std::move(attribute)));
  pc.attribute(id)->set_unique_id(unique_id);  // AddAttribute assigns its own
  return id;
}

int add_channel(draco::PointCloud& pc, const PointAttribute& a, bool float64_as_float32,
                std::uint32_t id) {
  switch (a.type) {
    case AttributeType::kUint8:
      return add_channel<std::uint8_t>(pc, a, draco::DT_UINT8, id);
    case AttributeType::kInt8:
      return add_channel<std::int8_t>(pc, a, draco::DT_INT8, id);
    case AttributeType::kUint16:
      return add_channel<std::uint16_t>(pc, a, draco::DT_UINT16, id);
    case AttributeType::kInt16:
      return add_channel<std::int16_t>(pc, a, draco::DT_INT16, id);
    case AttributeType::kUint32:
      return add_channel<std::uint32_t>(pc, a, draco::DT_UINT32, id);
    case AttributeType::kInt32:
      return add_channel<std::int32_t>(pc, a, draco::DT_INT32, id);
    case AttributeType::kFloat32:
      return add_channel<float>(pc, a, draco::DT_FLOAT32, id);
    case AttributeType::kFloat64:
      return float64_as_float32 ? add_channel<float>(pc, a, draco::DT_FLOAT32, id)
                                : add_channel<double>(pc, a, draco::DT_FLOAT64, id);
  }
  throw InvalidInput("point payload: unknown attribute type");
}

bool is_channel(const draco::PointAttribute& a, int skip_unique_id) {
  if (a.attribute_type() == draco::GeometryAttribute::COLOR) return true;
  return a.attribute_type() == draco::GeometryAttribute::GENERIC &&
         int(a.unique_id()) != skip_unique_id;
}

}  // namespace

void add_attributes(draco::PointCloud& pc, const PointSet& points,
                    const std::vector<std::string>& names, bool float64_as_float32,
                    std::vector<int>* float_ids) {
  std::uint32_t unique_id = kFirstChannelId;
  for (const std::string& name : names) {
    const PointAttribute* a = find_attribute(points.attributes, name);
    if (a == nullptr || a->point_count() != points.size()) {
      throw InvalidInput("point payload: the level has no attribute channel '" + name + "'");
    }
    const int id = add_channel(pc, *a, float64_as_float32, unique_id++);
    if (is_float_type(a->type) && float_ids != nullptr) float_ids->push_back(id);
  }
}

PointAttributes read_attributes(const draco::PointCloud& pc, const PointAttributes& layout,
                                const char* what) {
  const std::string prefix = std::string(what) + ": ";
  std::vector<const draco::PointAttribute*> channels;
  for (int i = 0; i < pc.num_attributes(); ++i) {
    const draco::PointAttribute* a = pc.attribute(i);
    // The delta index is GENERIC id 4 (codec.cpp); channels start at kFirstChannelId.
    if (a != nullptr && is_channel(*a, draco::GeometryAttribute::GENERIC)) channels.push_back(a);
  }
  if (channels.size() != layout.size()) {
    throw InvalidInput(prefix + std::to_string(channels.size()) +
                       " attribute channels, the stream header lists " +
                       std::to_string(layout.size()));
  }
  PointAttributes out = attribute_layout(layout);
  const auto n = pc.num_points();
  for (std::size_t k = 0; k < out.size(); ++k) {
    const draco::PointAttribute& a = *channels[k];
    PointAttribute& channel = out[k];
    if (a.num_components() != channel.components || a.data_type() == draco::DT_BOOL ||
        a.data_type() == draco::DT_INVALID ||
        (a.attribute_type() == draco::GeometryAttribute::COLOR) != channel.is_color()) {
      throw InvalidInput(prefix + "attribute " + std::to_string(k) +
                         " does not match the header's channel '" + channel.name + "'");
    }
    channel.values.resize(std::size_t(n) * std::size_t(channel.components));
    std::array<double, 4> v{};
    for (draco::PointIndex::ValueType i = 0; i < n; ++i) {
      if (!a.ConvertValue<double>(a.mapped_index(draco::PointIndex(i)),
                                  static_cast<std::int8_t>(channel.components), v.data())) {
        throw InvalidInput(prefix + "unreadable value of channel '" + channel.name + "'");
      }
      for (int c = 0; c < channel.components; ++c) {
        // Quantized float values come back as float32; integers as they went.
        double value = to_storage(v[std::size_t(c)], channel.type);
        // A quantized float colour dequantizes within its range, up to a float's rounding.
        if (channel.is_color() && is_float_type(channel.type)) value = std::clamp(value, 0.0, 1.0);
        channel.values[std::size_t(i) * std::size_t(channel.components) + std::size_t(c)] = value;
      }
    }
  }
  validate_attributes(out, n, prefix.substr(0, prefix.size() - 2));
  return out;
}

}  // namespace mps::wire::detail
