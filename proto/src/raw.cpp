#include "mps/wire/raw.h"

#include <bit>
#include <cstdint>
#include <cstring>

#include "mps/error.h"

namespace mps::wire {
namespace {

// Little endian on the wire whatever the host's order.
template <typename Float, typename Bits>
void put(char* out, Scalar value) {
  const Float f = static_cast<Float>(value);
  Bits bits;
  std::memcpy(&bits, &f, sizeof bits);
  for (std::size_t i = 0; i < sizeof bits; ++i) {
    out[i] = static_cast<char>((bits >> (8 * i)) & 0xFF);
  }
}

template <typename Float, typename Bits>
Scalar get(const char* in) {
  Bits bits = 0;
  for (std::size_t i = 0; i < sizeof bits; ++i) {
    bits |= static_cast<Bits>(static_cast<unsigned char>(in[i])) << (8 * i);
  }
  Float f;
  std::memcpy(&f, &bits, sizeof f);
  return static_cast<Scalar>(f);
}

template <typename Float, typename Bits>
void encode_block(const std::vector<Vec3>& values, char* out) {
  for (const Vec3& v : values) {
    for (int c = 0; c < 3; ++c, out += sizeof(Float)) put<Float, Bits>(out, v[c]);
  }
}

template <typename Float, typename Bits>
void decode_block(const char* in, std::vector<Vec3>& values) {
  for (Vec3& v : values) {
    for (int c = 0; c < 3; ++c, in += sizeof(Float)) v[c] = get<Float, Bits>(in);
  }
}

std::size_t number_bytes(RawPrecision precision) {
  return precision == RawPrecision::kFloat64 ? 8 : 4;
}

}  // namespace

std::size_t raw_points_bytes(std::size_t points, bool has_normals, RawPrecision precision) {
  return points * 3 * number_bytes(precision) * (has_normals ? 2 : 1);
}

std::string encode_raw_points(const PointSet& points, RawPrecision precision) {
  const bool normals = points.has_normals();
  std::string out(raw_points_bytes(points.size(), normals, precision), '\0');
  const std::size_t block = points.size() * 3 * number_bytes(precision);
  if (precision == RawPrecision::kFloat64) {
    encode_block<double, std::uint64_t>(points.positions, out.data());
    if (normals) encode_block<double, std::uint64_t>(points.normals, out.data() + block);
  } else {
    encode_block<float, std::uint32_t>(points.positions, out.data());
    if (normals) encode_block<float, std::uint32_t>(points.normals, out.data() + block);
  }
  return out;
}

PointSet decode_raw_points(std::string_view bytes, std::size_t point_count, bool has_normals,
                           RawPrecision precision) {
  // point_count comes from outside too: compare by division, so a huge count cannot wrap the
  // product around to the payload's size.
  const std::size_t per_point = 3 * number_bytes(precision) * (has_normals ? 2 : 1);
  const std::size_t expected = point_count * per_point;
  if (bytes.size() % per_point != 0 || bytes.size() / per_point != point_count) {
    throw InvalidInput("raw payload of " + std::to_string(point_count) + " points has " +
                       std::to_string(bytes.size()) + " bytes, expected " +
                       std::to_string(expected));
  }
  PointSet out;
  out.positions.resize(point_count);
  if (has_normals) out.normals.resize(point_count);
  const std::size_t block = point_count * 3 * number_bytes(precision);
  if (precision == RawPrecision::kFloat64) {
    decode_block<double, std::uint64_t>(bytes.data(), out.positions);
    if (has_normals) decode_block<double, std::uint64_t>(bytes.data() + block, out.normals);
  } else {
    decode_block<float, std::uint32_t>(bytes.data(), out.positions);
    if (has_normals) decode_block<float, std::uint32_t>(bytes.data() + block, out.normals);
  }
  return out;
}

std::string encode_raw_delta(const PointDelta& delta, RawPrecision precision) {
  if (delta.indices.size() != delta.points.size()) {
    throw InvalidInput("encode_raw_delta: indices and points of different counts");
  }
  std::string out(delta.indices.size() * 4, '\0');
  for (std::size_t j = 0; j < delta.indices.size(); ++j) {
    for (std::size_t b = 0; b < 4; ++b) {
      out[4 * j + b] = static_cast<char>((delta.indices[j] >> (8 * b)) & 0xFF);
    }
  }
  out += encode_raw_points(delta.points, precision);
  return out;
}

PointDelta decode_raw_delta(std::string_view bytes, std::size_t delta_points, bool has_normals,
                            RawPrecision precision) {
  const std::size_t per_point = 4 + 3 * number_bytes(precision) * (has_normals ? 2 : 1);
  if (bytes.size() % per_point != 0 || bytes.size() / per_point != delta_points) {
    throw InvalidInput("raw delta of " + std::to_string(delta_points) + " points has " +
                       std::to_string(bytes.size()) + " bytes");
  }
  PointDelta out;
  out.indices.resize(delta_points);
  for (std::size_t j = 0; j < delta_points; ++j) {
    std::uint32_t v = 0;
    for (std::size_t b = 0; b < 4; ++b) {
      v |= std::uint32_t(static_cast<unsigned char>(bytes[4 * j + b])) << (8 * b);
    }
    out.indices[j] = v;
  }
  out.points = decode_raw_points(bytes.substr(4 * delta_points), delta_points, has_normals,
                                 precision);
  return out;
}

}  // namespace mps::wire
