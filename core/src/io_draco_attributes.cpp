#include "io_draco_attributes.h"

#include <array>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "mps/error.h"

namespace mps::io_detail {
namespace {

draco::DataType draco_type(AttributeType type) {
  switch (type) {
    case AttributeType::kUint8:
      return draco::DT_UINT8;
    case AttributeType::kInt8:
      return draco::DT_INT8;
    case AttributeType::kUint16:
      return draco::DT_UINT16;
    case AttributeType::kInt16:
      return draco::DT_INT16;
    case AttributeType::kUint32:
      return draco::DT_UINT32;
    case AttributeType::kInt32:
      return draco::DT_INT32;
    case AttributeType::kFloat32:
      return draco::DT_FLOAT32;
    case AttributeType::kFloat64:
      return draco::DT_FLOAT64;
  }
  return draco::DT_FLOAT64;
}

std::optional<AttributeType> attribute_type(draco::DataType type) {
  switch (type) {
    case draco::DT_UINT8:
      return AttributeType::kUint8;
    case draco::DT_INT8:
      return AttributeType::kInt8;
    case draco::DT_UINT16:
      return AttributeType::kUint16;
    case draco::DT_INT16:
      return AttributeType::kInt16;
    case draco::DT_UINT32:
      return AttributeType::kUint32;
    case draco::DT_INT32:
      return AttributeType::kInt32;
    case draco::DT_FLOAT32:
      return AttributeType::kFloat32;
    case draco::DT_FLOAT64:
      return AttributeType::kFloat64;
    default:
      return std::nullopt;  // bool (raw bytes, see read_attribute), 64-bit integers, invalid
  }
}

template <class T>
void set_values(const PointAttribute& a, int id, draco::PointCloudBuilder& builder) {
  std::vector<T> buffer(a.values.size());
  for (std::size_t v = 0; v < a.values.size(); ++v) buffer[v] = static_cast<T>(a.values[v]);
  builder.SetAttributeValuesForAllPoints(id, buffer.data(), 0);
}

void set_all(const PointAttribute& a, int id, draco::PointCloudBuilder& builder) {
  switch (a.type) {
    case AttributeType::kUint8:
      return set_values<std::uint8_t>(a, id, builder);
    case AttributeType::kInt8:
      return set_values<std::int8_t>(a, id, builder);
    case AttributeType::kUint16:
      return set_values<std::uint16_t>(a, id, builder);
    case AttributeType::kInt16:
      return set_values<std::int16_t>(a, id, builder);
    case AttributeType::kUint32:
      return set_values<std::uint32_t>(a, id, builder);
    case AttributeType::kInt32:
      return set_values<std::int32_t>(a, id, builder);
    case AttributeType::kFloat32:
      return set_values<float>(a, id, builder);
    case AttributeType::kFloat64:
      return set_values<double>(a, id, builder);
  }
}

PointAttribute read_one(const draco::PointAttribute& attribute, std::size_t points,
                        std::string name) {
  const std::string what = "Draco: the " + name + " attribute ";
  const std::optional<AttributeType> type = attribute_type(attribute.data_type());
  if (!type) throw InvalidInput(what + "has a data type no attribute channel holds");
  const int components = attribute.num_components();
  if (components < 1 || components > 4) {
    throw InvalidInput(what + "has " + std::to_string(components) + " components; 1 to 4 are read");
  }
  PointAttribute out{std::move(name), *type, components, {}};
  out.values.resize(points * std::size_t(components));
  std::array<double, 4> value{};
  for (std::size_t i = 0; i < points; ++i) {
    const draco::AttributeValueIndex avi =
        attribute.mapped_index(draco::PointIndex(static_cast<std::uint32_t>(i)));
    if (avi.value() >= attribute.size() ||
        !attribute.ConvertValue<double>(avi, static_cast<std::int8_t>(components), value.data())) {
      throw InvalidInput(what + "of point " + std::to_string(i) + " cannot be read");
    }
    for (int c = 0; c < components; ++c) out.values[i * std::size_t(components) + c] = value[c];
  }
  return out;
}

}  // namespace

void add_draco_attributes(const PointAttributes& attributes, std::size_t points,
                          draco::PointCloudBuilder& builder) {
  for (const PointAttribute& a : attributes) {
    const auto kind = a.is_color() ? draco::GeometryAttribute::COLOR
                                   : draco::GeometryAttribute::GENERIC;
    const int id = builder.AddAttribute(kind, static_cast<std::int8_t>(a.components),
                                        draco_type(a.type));
    if (points > 0) set_all(a, id, builder);
  }
}

PointAttributes read_draco_attributes(const draco::PointCloud& cloud) {
  PointAttributes out;
  const std::size_t points = cloud.num_points();
  if (const draco::PointAttribute* colour =
          cloud.GetNamedAttribute(draco::GeometryAttribute::COLOR)) {
    PointAttribute a = read_one(*colour, points, std::string(kColorAttribute));
    if (a.components != 3 && a.components != 4) {
      throw InvalidInput("Draco: the COLOR attribute has " + std::to_string(a.components) +
                         " components; 3 (RGB) or 4 (RGBA) are read");
    }
    out.push_back(std::move(a));
  }
  const int generic = cloud.NumNamedAttributes(draco::GeometryAttribute::GENERIC);
  for (int g = 0; g < generic; ++g) {
    const draco::PointAttribute* a =
        cloud.GetNamedAttribute(draco::GeometryAttribute::GENERIC, g);
    if (a != nullptr) out.push_back(read_one(*a, points, "generic" + std::to_string(g)));
  }
  return out;
}

}  // namespace mps::io_detail
