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
  kAttrRanks = 1,
  kAttrExplicit = 2,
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

// Move-to-front list of recently used coarse indices, replayed identically by the decoder.
class RecentIndices {
 public:
  static constexpr std::size_t kSize = 32;
  /// 1-based rank of `index` in the list, 0 if absent.
  int rank(Index index) const {
    for (std::size_t i = 0; i < list_.size(); ++i) {
      if (list_[i] == index) return int(i) + 1;
    }
    return 0;
  }
  Index at(int rank) const { return list_.at(std::size_t(rank - 1)); }
  std::size_t size() const { return list_.size(); }
  void use(Index index) {
    const int r = rank(index);
    if (r > 0) {
      list_.erase(list_.begin() + (r - 1));
    } else if (list_.size() == kSize) {
      list_.pop_back();
    }
    list_.insert(list_.begin(), index);
  }

 private:
  std::vector<Index> list_;
};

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
  // Ranks and explicit indices, computed in point order as the decoder will replay them.
  std::vector<std::array<std::int32_t, 3>> ranks(n), explicit_values(n);
  {
    RecentIndices recent;
    std::int64_t previous = 0;
    for (std::size_t i = 0; i < n; ++i) {
      for (int k = 0; k < 3; ++k) {
        const Index index = details.triangles[i][k];
        const int r = recent.rank(index);
        ranks[i][k] = r;
        explicit_values[i][k] = r > 0 ? 0 : static_cast<std::int32_t>(std::int64_t(index) - previous);
        if (r == 0) previous = index;
        recent.use(index);
      }
    }
  }
  const int ranks_id = add_attribute<std::int32_t>(
      pc, generic, 3, draco::DT_INT32, kAttrRanks,
      [&](auto i, std::int32_t* v) { std::copy(ranks[i].begin(), ranks[i].end(), v); });
  const int explicit_id = add_attribute<std::int32_t>(
      pc, generic, 3, draco::DT_INT32, kAttrExplicit, [&](auto i, std::int32_t* v) {
        std::copy(explicit_values[i].begin(), explicit_values[i].end(), v);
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
  // Both index attributes are already decorrelated; delta prediction would only add entropy.
  encoder.SetAttributePredictionScheme(ranks_id, draco::PREDICTION_NONE);
  encoder.SetAttributePredictionScheme(explicit_id, draco::PREDICTION_NONE);
  if (!encoding.lossless) {
    const int beta_bits = clamp_bits(encoding.beta_bits, "beta");
    const int delta_bits = clamp_bits(encoding.delta_bits, "delta");
    encoder.SetAttributeQuantization(betas_id, beta_bits);
    encoder.SetAttributeQuantization(delta_id, delta_bits);
    if (tilde_id >= 0) encoder.SetAttributeQuantization(tilde_id, delta_bits);
  }
  return encode(pc, encoder, encoding.speed);
}

DetailLevel decode_details(std::string_view bytes, std::size_t coarse_points) {
  const auto pc = decode_cloud(bytes, "detail payload");
  const auto& ranks = attribute_by_role(*pc, kAttrRanks, 3, "index ranks");
  const auto& explicit_values = attribute_by_role(*pc, kAttrExplicit, 3, "explicit indices");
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
  std::array<std::int32_t, 3> r{};
  std::array<std::int32_t, 3> e{};
  std::array<float, 2> b{};
  float d = 0;
  RecentIndices recent;
  std::int64_t previous = 0;
  for (draco::PointIndex::ValueType i = 0; i < n; ++i) {
    read_value(ranks, i, 3, r.data(), "detail payload");
    read_value(explicit_values, i, 3, e.data(), "detail payload");
    for (int k = 0; k < 3; ++k) {
      std::int64_t index = 0;
      if (r[k] > 0) {
        if (std::size_t(r[k]) > recent.size()) {
          throw InvalidInput("detail payload: bad index rank at point " + std::to_string(i));
        }
        index = recent.at(r[k]);
      } else {
        index = previous + e[k];
        previous = index;
      }
      if (!in_range(index)) {
        throw InvalidInput("detail payload: triangle of point " + std::to_string(i) +
                           " references a point outside the coarser level (" +
                           std::to_string(coarse_points) + " points)");
      }
      out.triangles[i][k] = static_cast<Index>(index);
      recent.use(static_cast<Index>(index));
    }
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

DetailEncoding matched_detail_encoding(const DetailLevel& details, const PointSet& coarse,
                                       Scalar side, int position_bits) {
  DetailEncoding out;
  const std::size_t n = details.size();
  if (n == 0 || !(side > 0)) return out;
  const Scalar step = side / Scalar((std::uint64_t(1) << clamp_bits(position_bits, "position")) - 1);
  Scalar edge = 0;
  float beta_lo = details.beta1[0], beta_hi = details.beta1[0];
  float delta_lo = details.delta[0], delta_hi = details.delta[0];
  for (std::size_t i = 0; i < n; ++i) {
    const auto& t = details.triangles[i];
    if (t[1] < coarse.size() && t[0] < coarse.size()) {
      edge += (coarse.positions[t[1]] - coarse.positions[t[0]]).norm();
    }
    beta_lo = std::min({beta_lo, details.beta1[i], details.beta2[i]});
    beta_hi = std::max({beta_hi, details.beta1[i], details.beta2[i]});
    delta_lo = std::min(delta_lo, details.delta[i]);
    delta_hi = std::max(delta_hi, details.delta[i]);
    if (details.has_delta_tilde()) {
      delta_lo = std::min(delta_lo, details.delta_tilde[i]);
      delta_hi = std::max(delta_hi, details.delta_tilde[i]);
    }
  }
  edge /= Scalar(n);  // mean edge: the bound holds on average (RMS), not for every point
  // Levels of quantization so that one step moves a point by at most about `step`, plus a bit.
  const auto bits_for = [](Scalar span) {
    return std::clamp(int(std::ceil(std::log2(std::max(span, Scalar(1)) + 1))) + 1, 4, 30);
  };
  out.beta_bits = bits_for(Scalar(beta_hi - beta_lo) * edge / step);
  out.delta_bits = bits_for(Scalar(delta_hi - delta_lo) / step);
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
