#include "mps/wire/codec.h"

#include "mps/io.h"

#include <Eigen/Geometry>
#include <draco/attributes/point_attribute.h>
#include <draco/compression/config/compression_shared.h>
#include <draco/compression/decode.h>
#include <draco/compression/expert_encode.h>
#include <draco/core/decoder_buffer.h>
#include <draco/core/encoder_buffer.h>
#include <draco/core/varint_decoding.h>
#include <draco/core/varint_encoding.h>
#include <draco/compression/entropy/symbol_decoding.h>
#include <draco/compression/entropy/symbol_encoding.h>
#include <draco/point_cloud/point_cloud.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <optional>
#include <utility>

#include "mps/error.h"
#include "mps/knn.h"
#include "mps/synthesis.h"

namespace mps::wire {
namespace {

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

// --- the detail payload ---------------------------------------------------------------------
// "MPD2", a flags byte, the point count (varint), the quantization steps when quantized, then
// symbol streams, each a varint count and Draco's entropy coding (draco::EncodeSymbols: rANS
// over a per-stream frequency table, tagged for wide alphabets).
constexpr char kDetailMagic[4] = {'M', 'P', 'D', '2'};
/// "MPD3": the same layout, the points grouped by t0 (non-decreasing), so that t0 travels as the
/// number of points of each coarse point instead of a rank and an explicit index per point:
/// after the point count, a varint G (1 + the last t0) and a stream of G counts replace t0's two
/// streams. t1 and t2 follow as in MPD2.
constexpr char kGroupedDetailMagic[4] = {'M', 'P', 'D', '3'};
constexpr std::uint8_t kFlagLossless = 1;
constexpr std::uint8_t kFlagTilde = 2;
/// Corrections follow the scalars (DetailLevel::corrected): their count, the gaps between
/// ascending indices, then three component streams for the exact variant and, with kFlagTilde,
/// three for the fast one. Components are in units of the base triangle's mean edge, as beta.
constexpr std::uint8_t kFlagCorrections = 4;
/// MPD3 only: t1 and t2 are ranks among the nearest points of t0 in the coarser level as the
/// decoder holds it (NearestRanks), not in the move-to-front context; rank 0 still escapes.
constexpr std::uint8_t kFlagNearestRanks = 8;
/// MPD3 only: the corrections' components have a step of their own (a double after the others).
constexpr std::uint8_t kFlagCorrectionStep = 16;
/// MPD3 with kFlagNearestRanks only: beta_step is a length g, and point i's beta1 and beta2
/// travel as the coordinates (a, b) of r - p_t0 on a square grid of side g in the plane of its
/// triangle (TangentGrid), so that r is within g / sqrt(2) of its place whatever the triangle's
/// size and shape. The corrections' components then travel in lengths of correction_step.
constexpr std::uint8_t kFlagRelativeBeta = 32;

// The grid of kFlagRelativeBeta on triangle (p0, p1, p2), computed alike by both sides from the
// coarser level as the decoder holds it: u along p1 - p0, v = n_T x u, r - p0 = g (a u + b v),
// and beta from r - p0 = beta1 e1 + beta2 e2. A degenerate triangle (no n_T) takes
// a = beta1 l / g, b = beta2 l / g instead, l = |e1| + |e2| (1 when 0).
struct TangentGrid {
  Vec3 e1, e2, u, v;
  Scalar span = 1;
  bool plane = false;
  TangentGrid(const Vec3& p0, const Vec3& p1, const Vec3& p2) : e1(p1 - p0), e2(p2 - p0) {
    const Scalar l1 = e1.norm(), l2 = e2.norm();
    span = l1 + l2 > 0 && std::isfinite(l1 + l2) ? l1 + l2 : Scalar(1);
    const Vec3 c = e1.cross(e2);
    const Scalar cn = c.norm();
    plane = l1 > 0 && l2 > 0 && cn > 1e-9 * l1 * l2 && std::isfinite(cn);
    if (plane) {
      u = e1 / l1;
      v = (c / cn).cross(u);
    }
  }
  std::array<Scalar, 2> coordinates(Scalar beta1, Scalar beta2, Scalar g) const {
    if (!plane) return {beta1 * span / g, beta2 * span / g};
    const Vec3 d = beta1 * e1 + beta2 * e2;
    return {d.dot(u) / g, d.dot(v) / g};
  }
  std::array<Scalar, 2> betas(Scalar a, Scalar b, Scalar g) const {
    if (!plane) return {a * g / span, b * g / span};
    const Vec3 d = g * (a * u + b * v);
    const Scalar aa = e1.dot(e1), ab = e1.dot(e2), bb = e2.dot(e2);
    const Scalar det = aa * bb - ab * ab;
    return {(bb * e1.dot(d) - ab * e2.dot(d)) / det, (aa * e2.dot(d) - ab * e1.dot(d)) / det};
  }
};

// The scale of each corrected point's frame (correction_frame: the mean edge), for
// kFlagRelativeBeta's corrections, which travel in lengths of correction_step.
std::vector<Scalar> frame_scales(const DetailLevel& details, const PointSet& coarse) {
  std::vector<Scalar> out(details.corrected.size());
  for (std::size_t j = 0; j < out.size(); ++j) {
    const auto& t = details.triangles[details.corrected[j]];
    const Scalar s =
        correction_frame(coarse.positions[t[0]], coarse.positions[t[1]], coarse.positions[t[2]])
            .col(0)
            .norm();
    out[j] = s > 0 && std::isfinite(s) ? s : Scalar(1);
  }
  return out;
}

std::uint32_t zigzag(std::int64_t v) {
  return static_cast<std::uint32_t>((static_cast<std::uint64_t>(v) << 1) ^
                                    static_cast<std::uint64_t>(v >> 63));
}
std::int64_t unzigzag(std::uint32_t s) {
  return static_cast<std::int64_t>(s >> 1) ^ -static_cast<std::int64_t>(s & 1);
}

void write_stream(const std::vector<std::uint32_t>& symbols, draco::EncoderBuffer& out) {
  draco::EncodeVarint<std::uint64_t>(symbols.size(), &out);
  if (symbols.empty()) return;
  if (!draco::EncodeSymbols(symbols.data(), static_cast<int>(symbols.size()), 1, nullptr, &out)) {
    throw InvalidInput("detail payload: entropy coding failed");
  }
}

std::vector<std::uint32_t> read_stream(draco::DecoderBuffer& in, std::uint64_t expected) {
  std::uint64_t count = 0;
  if (!draco::DecodeVarint(&count, &in) || count != expected) {
    throw InvalidInput("detail payload: corrupted or truncated (symbol count)");
  }
  std::vector<std::uint32_t> symbols(count);
  if (count > 0 && !draco::DecodeSymbols(static_cast<std::uint32_t>(count), 1, &in,
                                         symbols.data())) {
    throw InvalidInput("detail payload: corrupted or truncated (entropy-coded symbols)");
  }
  return symbols;
}

// Context of the triangle indices, replayed identically by the decoder. Consecutive fine points
// are near each other in most orders (scans, grids, clustering), and a coarse point is a vertex of
// the triangles of about nine fine points: each coarse point keeps a move-to-front list of the
// coarse points it shared a triangle with. t0 is coded as its rank among the previous triangle's
// vertices and t0's neighbours, t1 and t2 as their ranks among t0's neighbours; rank 0 escapes to
// an explicit index (t0 against the previous t0, t1 and t2 against t0).
class TriangleContext {
 public:
  static constexpr std::size_t kNeighbours = 12;
  explicit TriangleContext(std::size_t coarse_points) : lists_(coarse_points), sizes_(coarse_points, 0) {}

  /// The t0 candidates after `previous` (distinct, in a fixed order).
  const std::vector<Index>& t0_candidates(const std::array<Index, 3>& previous, bool first) {
    candidates_.clear();
    if (first) return candidates_;
    const auto add = [&](Index c) {
      if (std::find(candidates_.begin(), candidates_.end(), c) == candidates_.end()) {
        candidates_.push_back(c);
      }
    };
    for (Index c : previous) add(c);
    const std::size_t p = previous[0];
    for (std::size_t k = 0; k < sizes_[p]; ++k) add(lists_[p][k]);
    return candidates_;
  }
  std::size_t neighbour_count(Index a) const { return sizes_[a]; }
  Index neighbour(Index a, std::size_t rank) const { return lists_[a][rank - 1]; }
  /// 1-based rank of b among a's neighbours, 0 if absent.
  std::uint32_t rank(Index a, Index b) const {
    for (std::size_t k = 0; k < sizes_[a]; ++k) {
      if (lists_[a][k] == b) return static_cast<std::uint32_t>(k + 1);
    }
    return 0;
  }
  void use(const std::array<Index, 3>& t) {
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) {
        if (t[a] != t[b]) touch(t[a], t[b]);
      }
    }
  }

 private:
  void touch(Index a, Index b) {
    auto& list = lists_[a];
    std::size_t& size = sizes_[a];
    std::size_t k = 0;
    while (k < size && list[k] != b) ++k;
    if (k == size) {
      if (size < kNeighbours) ++size;
      k = size - 1;
    }
    for (; k > 0; --k) list[k] = list[k - 1];
    list[0] = b;
  }
  std::vector<std::array<Index, kNeighbours>> lists_;
  std::vector<std::size_t> sizes_;
  std::vector<Index> candidates_;
};

// t1 and t2 as ranks among geometric candidates, computed from the coarser level's positions as
// the decoder holds them (so the encoder must be given exactly those): t1 among the kNearest
// points nearest p_t0 (t0 left out), t2 among the same points without t1, ordered by their
// squared distance to the midpoint of p_t0 and p_t1 (a fan triangle's third vertex lies near
// both), ties by index. 1-based; 0: not a candidate (escape).
class NearestRanks {
 public:
  static constexpr std::size_t kNearest = 16;
  explicit NearestRanks(const PointSet& coarse) : coarse_(coarse), index_(coarse.positions) {}

  /// Candidates for t1 around t0 (cached while t0 stays the same: grouped order).
  const std::vector<Index>& first(Index t0) {
    if (t0 != t0_) {
      t0_ = t0;
      index_.knn(coarse_.positions[t0], kNearest + 1, found_, distances_);
      first_.clear();
      for (Index c : found_) {
        if (c != t0 && first_.size() < kNearest) first_.push_back(c);
      }
    }
    return first_;
  }
  /// Candidates for t2 once t1 is known.
  const std::vector<Index>& second(Index t0, Index t1) {
    const std::vector<Index>& around = first(t0);
    const Vec3 mid = 0.5 * (coarse_.positions[t0] + coarse_.positions[t1]);
    keyed_.clear();
    for (Index c : around) {
      if (c != t1) keyed_.push_back({(coarse_.positions[c] - mid).squaredNorm(), c});
    }
    std::sort(keyed_.begin(), keyed_.end());
    second_.clear();
    for (const auto& k : keyed_) second_.push_back(k.second);
    return second_;
  }
  static std::uint32_t rank_in(const std::vector<Index>& candidates, Index v) {
    const auto it = std::find(candidates.begin(), candidates.end(), v);
    return it == candidates.end() ? 0 : static_cast<std::uint32_t>(it - candidates.begin() + 1);
  }

 private:
  const PointSet& coarse_;
  KnnIndex index_;
  Index t0_ = std::numeric_limits<Index>::max();
  std::vector<Index> found_, first_, second_;
  std::vector<Scalar> distances_;
  std::vector<std::pair<Scalar, Index>> keyed_;
};

std::uint32_t float_bits(float v) {
  std::uint32_t u = 0;
  std::memcpy(&u, &v, sizeof u);
  return u;
}
float bits_float(std::uint32_t u) {
  float v = 0;
  std::memcpy(&v, &u, sizeof v);
  return v;
}

void check_step(Scalar step, const char* what) {
  if (!(step > 0) || !std::isfinite(step)) {
    throw InvalidInput(std::string("detail quantization: the ") + what +
                       " step must be positive and finite");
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

  draco::ExpertEncoder encoder(pc);
  if (encoding.precision == Precision::kQuantized) {
    encoder.SetAttributeQuantization(position_id, clamp_bits(encoding.position_bits, "position"));
    if (normal_id >= 0) {
      encoder.SetAttributeQuantization(normal_id, clamp_bits(encoding.normal_bits, "normal"));
    }
  }
  return encode(pc, encoder, encoding.speed,
                encoding.any_order && encoding.precision == Precision::kQuantized);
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
  draco::ExpertEncoder encoder(pc);
  if (encoding.precision == Precision::kQuantized) {
    encoder.SetAttributeQuantization(position_id, clamp_bits(encoding.position_bits, "position"));
    if (normal_id >= 0) {
      encoder.SetAttributeQuantization(normal_id, clamp_bits(encoding.normal_bits, "normal"));
    }
  }
  return encode(pc, encoder, encoding.speed);
}

PointDelta decode_delta(std::string_view bytes, std::size_t delta_points) {
  PointDelta out;
  if (bytes.empty() && delta_points == 0) return out;
  const auto pc = decode_cloud(bytes, "delta payload");
  out.points = points_of(*pc, "delta payload");
  const draco::PointAttribute* index = pc->GetNamedAttribute(draco::GeometryAttribute::GENERIC);
  if (index == nullptr || index->num_components() != 1) {
    throw InvalidInput("delta payload: no index attribute");
  }
  const auto n = pc->num_points();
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

std::string encode_details(const DetailLevel& details, const DetailEncoding& encoding,
                           DetailFieldBytes* field_bytes, const PointSet* coarse) {
  const std::size_t n = details.size();
  if (details.beta1.size() != n || details.beta2.size() != n || details.delta.size() != n) {
    throw InvalidInput("encode_details: detail arrays differ in size");
  }
  const bool tilde = encoding.with_delta_tilde;
  if (tilde && details.delta_tilde.size() != n) {
    throw InvalidInput("encode_details: delta_tilde requested but not stored");
  }
  Index coarse_points = 0;
  for (const auto& t : details.triangles) {
    coarse_points = std::max({coarse_points, t[0] + 1, t[1] + 1, t[2] + 1});
  }
  if (coarse_points > static_cast<Index>(std::numeric_limits<std::int32_t>::max())) {
    throw InvalidInput("encode_details: triangle index beyond int32");
  }
  if (!encoding.lossless) {
    check_step(encoding.beta_step, "beta");
    check_step(encoding.delta_step, "delta");
    if (tilde) check_step(encoding.tilde_step, "delta_tilde");
  }

  // Grouped by t0 (the order a stream that accepts any order sends): t0 as counts per coarse point.
  bool grouped = n > 0;
  for (std::size_t i = 1; i < n && grouped; ++i) {
    grouped = details.triangles[i - 1][0] <= details.triangles[i][0];
  }
  const bool nearest = grouped && coarse != nullptr;
  if (nearest && coarse_points > coarse->size()) {
    throw InvalidInput("encode_details: triangle index outside the coarser level given");
  }
  const bool correction_step = grouped && !encoding.lossless && encoding.correction_step > 0;
  const bool relative_beta = nearest && !encoding.lossless && encoding.relative_beta;
  if (correction_step) check_step(encoding.correction_step, "correction");
  DetailFieldBytes sizes;
  draco::EncoderBuffer out;
  out.Encode(grouped ? kGroupedDetailMagic : kDetailMagic, sizeof kDetailMagic);
  const std::size_t corrected = details.corrected.size();
  if (details.correction.size() != corrected ||
      (tilde && corrected > 0 && details.fast_correction.size() != corrected)) {
    throw InvalidInput("encode_details: correction arrays differ in size");
  }
  const std::uint8_t flags =
      (encoding.lossless ? kFlagLossless : 0) | (tilde ? kFlagTilde : 0) |
      (corrected > 0 ? kFlagCorrections : 0) | (nearest ? kFlagNearestRanks : 0) |
      (correction_step ? kFlagCorrectionStep : 0) | (relative_beta ? kFlagRelativeBeta : 0);
  out.Encode(flags);
  draco::EncodeVarint<std::uint64_t>(n, &out);
  if (!encoding.lossless) {
    out.Encode(encoding.beta_step);
    out.Encode(encoding.delta_step);
    if (tilde) out.Encode(encoding.tilde_step);
    if (correction_step) out.Encode(encoding.correction_step);
  }

  // Triangle indices: ranks in their contexts, and the explicit indices of rank 0.
  std::array<std::vector<std::uint32_t>, 3> ranks, explicit_values;
  for (auto& r : ranks) r.reserve(n);
  TriangleContext context(nearest ? 0 : coarse_points);
  std::optional<NearestRanks> near;
  if (nearest) near.emplace(*coarse);
  std::array<Index, 3> previous{0, 0, 0};
  for (std::size_t i = 0; i < n; ++i) {
    const auto& t = details.triangles[i];
    if (!grouped) {
      const std::vector<Index>& candidates = context.t0_candidates(previous, i == 0);
      ranks[0].push_back(NearestRanks::rank_in(candidates, t[0]));
      if (ranks[0].back() == 0)
        explicit_values[0].push_back(zigzag(std::int64_t(t[0]) - previous[0]));
    }
    for (int k = 1; k < 3; ++k) {
      const std::uint32_t r =
          nearest
              ? NearestRanks::rank_in(k == 1 ? near->first(t[0]) : near->second(t[0], t[1]), t[k])
              : context.rank(t[0], t[k]);
      ranks[k].push_back(r);
      if (r == 0) explicit_values[k].push_back(zigzag(std::int64_t(t[k]) - t[0]));
    }
    if (!nearest) context.use(t);
    previous = t;
  }
  sizes.header = out.size();
  std::size_t mark = out.size();
  const auto measured = [&](std::size_t& field) {
    field += out.size() - mark;
    mark = out.size();
  };
  if (grouped) {
    const Index groups = details.triangles[n - 1][0] + 1;
    std::vector<std::uint32_t> counts(groups, 0);
    for (const auto& t : details.triangles) ++counts[t[0]];
    draco::EncodeVarint<std::uint64_t>(groups, &out);
    write_stream(counts, out);
  } else {
    write_stream(ranks[0], out);
    write_stream(explicit_values[0], out);
  }
  measured(sizes.t0);
  for (int k = 1; k < 3; ++k) {
    write_stream(ranks[k], out);
    write_stream(explicit_values[k], out);
    measured(k == 1 ? sizes.t1 : sizes.t2);
  }

  // Scalars: raw float bits split in two 16-bit symbols (lossless), or quantized and zigzagged.
  const auto scalars = [&](const std::vector<DetailScalar>& values, Scalar step,
                           const std::vector<Scalar>* scale = nullptr) {
    const std::size_t count = values.size();
    std::vector<std::uint32_t> a(count), b;
    if (encoding.lossless) {
      b.resize(count);
      for (std::size_t i = 0; i < count; ++i) {
        const std::uint32_t u = float_bits(values[i]);
        a[i] = u >> 16;
        b[i] = u & 0xffffu;
      }
    } else {
      for (std::size_t i = 0; i < count; ++i) {
        const Scalar q = std::round(Scalar(values[i]) * (scale ? (*scale)[i] : 1) / step);
        if (!(std::abs(q) < Scalar(1 << 30))) {
          throw InvalidInput("encode_details: quantization step too small for the values");
        }
        a[i] = zigzag(static_cast<std::int64_t>(q));
      }
    }
    write_stream(a, out);
    if (encoding.lossless) write_stream(b, out);
  };
  if (relative_beta) {
    std::array<std::vector<std::uint32_t>, 2> grid;
    for (auto& g : grid) g.resize(n);
    for (std::size_t i = 0; i < n; ++i) {
      const auto& t = details.triangles[i];
      const TangentGrid tangent(coarse->positions[t[0]], coarse->positions[t[1]],
                                coarse->positions[t[2]]);
      const auto ab = tangent.coordinates(details.beta1[i], details.beta2[i], encoding.beta_step);
      for (int k = 0; k < 2; ++k) {
        const Scalar q = std::round(ab[std::size_t(k)]);
        if (!(std::abs(q) < Scalar(1 << 30))) {
          throw InvalidInput("encode_details: quantization step too small for the values");
        }
        grid[std::size_t(k)][i] = zigzag(static_cast<std::int64_t>(q));
      }
    }
    write_stream(grid[0], out);
    measured(sizes.beta1);
    write_stream(grid[1], out);
    measured(sizes.beta2);
  } else {
    scalars(details.beta1, encoding.beta_step);
    measured(sizes.beta1);
    scalars(details.beta2, encoding.beta_step);
    measured(sizes.beta2);
  }
  scalars(details.delta, encoding.delta_step);
  measured(sizes.delta);
  if (tilde) scalars(details.delta_tilde, encoding.tilde_step);
  measured(sizes.delta_tilde);
  if (corrected > 0) {
    draco::EncodeVarint<std::uint64_t>(corrected, &out);
    std::vector<std::uint32_t> gaps(corrected);
    for (std::size_t j = 0; j < corrected; ++j) {
      const Index i = details.corrected[j];
      if (i >= n || (j > 0 && i <= details.corrected[j - 1])) {
        throw InvalidInput("encode_details: corrected indices not ascending within the level");
      }
      gaps[j] = j == 0 ? i : i - details.corrected[j - 1] - 1;
    }
    write_stream(gaps, out);
    const std::vector<Scalar> scales =
        relative_beta ? frame_scales(details, *coarse) : std::vector<Scalar>{};
    const auto components = [&](const std::vector<std::array<DetailScalar, 3>>& values) {
      for (int c = 0; c < 3; ++c) {
        std::vector<DetailScalar> column(corrected);
        for (std::size_t j = 0; j < corrected; ++j) column[j] = values[j][std::size_t(c)];
        scalars(column, correction_step ? encoding.correction_step : encoding.beta_step,
                relative_beta ? &scales : nullptr);
      }
    };
    components(details.correction);
    if (tilde) components(details.fast_correction);
  }
  measured(sizes.corrections);
  // The payload's length closes it: a truncation the entropy decoder would not notice is refused.
  draco::EncodeVarint<std::uint64_t>(out.size(), &out);
  sizes.header += out.size() - mark;
  if (field_bytes != nullptr) *field_bytes = sizes;
  return std::string(out.data(), out.size());
}

DetailLevel decode_details(std::string_view bytes, std::size_t coarse_points,
                           DetailFieldBytes* field_bytes, const PointSet* coarse) {
  if (bytes.size() < sizeof kDetailMagic + 1 ||
      (std::memcmp(bytes.data(), kDetailMagic, sizeof kDetailMagic) != 0 &&
       std::memcmp(bytes.data(), kGroupedDetailMagic, sizeof kDetailMagic) != 0)) {
    throw InvalidInput("detail payload: not a detail payload (bad magic)");
  }
  const bool grouped = std::memcmp(bytes.data(), kGroupedDetailMagic, sizeof kDetailMagic) == 0;
  draco::DecoderBuffer in;
  in.Init(bytes.data(), bytes.size());
  in.set_bitstream_version(draco::kDracoPointCloudBitstreamVersion);
  in.Advance(sizeof kDetailMagic);
  std::uint8_t flags = 0;
  std::uint64_t n = 0;
  const std::uint8_t known =
      kFlagLossless | kFlagTilde | kFlagCorrections |
      (grouped ? kFlagNearestRanks | kFlagCorrectionStep | kFlagRelativeBeta : 0);
  if (!in.Decode(&flags) || (flags & ~known) != 0 || !draco::DecodeVarint(&n, &in)) {
    throw InvalidInput("detail payload: corrupted or truncated header");
  }
  const bool nearest = (flags & kFlagNearestRanks) != 0;
  const bool relative_beta = (flags & kFlagRelativeBeta) != 0;
  if (relative_beta && (!nearest || (flags & kFlagLossless) != 0)) {
    throw InvalidInput("detail payload: corrupted header (relative beta without nearest ranks)");
  }
  if (nearest && (coarse == nullptr || coarse->size() != coarse_points)) {
    throw InvalidInput("detail payload: ranks among nearest points need the coarser level");
  }
  // Every point costs at least a few bits: a count beyond the payload's size is corrupt.
  if (n > 8 * std::uint64_t(bytes.size()) + 64) {
    throw InvalidInput("detail payload: point count beyond the payload's size");
  }
  const bool lossless = (flags & kFlagLossless) != 0;
  const bool tilde = (flags & kFlagTilde) != 0;
  Scalar beta_step = 0, delta_step = 0, tilde_step = 0, correction_step = 0;
  const bool own_correction_step = (flags & kFlagCorrectionStep) != 0;
  if (own_correction_step && lossless) {
    throw InvalidInput("detail payload: corrupted header (a correction step when lossless)");
  }
  if (!lossless) {
    if (!in.Decode(&beta_step) || !in.Decode(&delta_step) || (tilde && !in.Decode(&tilde_step)) ||
        (own_correction_step && !in.Decode(&correction_step))) {
      throw InvalidInput("detail payload: corrupted or truncated header");
    }
    check_step(beta_step, "beta");
    check_step(delta_step, "delta");
    if (tilde) check_step(tilde_step, "delta_tilde");
    if (own_correction_step) check_step(correction_step, "correction");
  }
  if (!own_correction_step) correction_step = beta_step;
  DetailFieldBytes sizes;
  std::size_t mark = bytes.size() - in.remaining_size();
  sizes.header = mark;
  const auto measured = [&](std::size_t& field) {
    const std::size_t at = bytes.size() - in.remaining_size();
    field += at - mark;
    mark = at;
  };
  std::array<std::vector<std::uint32_t>, 3> ranks, explicit_values;
  std::vector<Index> grouped_t0;  // MPD3: t0 of each point, from the counts
  if (grouped) {
    std::uint64_t groups = 0;
    if (!draco::DecodeVarint(&groups, &in) || groups == 0 || groups > coarse_points) {
      throw InvalidInput("detail payload: grouped t0 beyond the coarser level (" +
                         std::to_string(coarse_points) + " points)");
    }
    const std::vector<std::uint32_t> counts = read_stream(in, groups);
    grouped_t0.reserve(n);
    for (std::size_t g = 0; g < counts.size(); ++g) {
      if (counts[g] > n - grouped_t0.size()) {
        throw InvalidInput("detail payload: grouped t0 counts exceed the point count");
      }
      grouped_t0.insert(grouped_t0.end(), counts[g], static_cast<Index>(g));
    }
    if (grouped_t0.size() != n) {
      throw InvalidInput("detail payload: grouped t0 counts do not add up to the point count");
    }
    measured(sizes.t0);
  }
  for (int k = grouped ? 1 : 0; k < 3; ++k) {
    ranks[k] = read_stream(in, n);
    const auto escapes = static_cast<std::uint64_t>(std::count(ranks[k].begin(), ranks[k].end(), 0u));
    explicit_values[k] = read_stream(in, escapes);
    if (k == 0) measured(sizes.t0);
    if (k == 1) measured(sizes.t1);
    if (k == 2) measured(sizes.t2);
  }

  DetailLevel out;
  out.triangles.resize(n);
  TriangleContext context(nearest ? 0 : coarse_points);
  std::optional<NearestRanks> near;
  if (nearest) near.emplace(*coarse);
  std::array<Index, 3> previous{0, 0, 0};
  std::array<std::size_t, 3> next_explicit{0, 0, 0};
  const auto checked = [&](std::int64_t index, std::size_t i) {
    if (index < 0 || static_cast<std::uint64_t>(index) >= coarse_points) {
      throw InvalidInput("detail payload: triangle of point " + std::to_string(i) +
                         " references a point outside the coarser level (" +
                         std::to_string(coarse_points) + " points)");
    }
    return static_cast<Index>(index);
  };
  for (std::size_t i = 0; i < n; ++i) {
    std::array<Index, 3> t{};
    if (grouped) {
      t[0] = grouped_t0[i];
    } else {
      const std::vector<Index>& candidates = context.t0_candidates(previous, i == 0);
      const std::uint32_t r0 = ranks[0][i];
      if (r0 == 0) {
        t[0] = checked(std::int64_t(previous[0]) + unzigzag(explicit_values[0][next_explicit[0]++]),
                       i);
      } else if (r0 <= candidates.size()) {
        t[0] = candidates[r0 - 1];
      } else {
        throw InvalidInput("detail payload: bad index rank at point " + std::to_string(i));
      }
    }
    for (int k = 1; k < 3; ++k) {
      const std::uint32_t r = ranks[k][i];
      if (r == 0) {
        t[k] = checked(std::int64_t(t[0]) + unzigzag(explicit_values[k][next_explicit[k]++]), i);
      } else if (nearest) {
        const std::vector<Index>& candidates =
            k == 1 ? near->first(t[0]) : near->second(t[0], t[1]);
        if (r > candidates.size()) {
          throw InvalidInput("detail payload: bad index rank at point " + std::to_string(i));
        }
        t[k] = candidates[r - 1];
      } else if (r <= context.neighbour_count(t[0])) {
        t[k] = context.neighbour(t[0], r);
      } else {
        throw InvalidInput("detail payload: bad index rank at point " + std::to_string(i));
      }
    }
    out.triangles[i] = t;
    if (!nearest) context.use(t);
    previous = t;
  }

  const auto scalars_of = [&](std::vector<DetailScalar>& values, std::size_t count, Scalar step,
                              const char* what, const std::vector<Scalar>* scale = nullptr) {
    const std::vector<std::uint32_t> a = read_stream(in, count);
    values.resize(count);
    if (lossless) {
      const std::vector<std::uint32_t> b = read_stream(in, count);
      for (std::size_t i = 0; i < count; ++i) {
        if (a[i] > 0xffffu || b[i] > 0xffffu) {
          throw InvalidInput("detail payload: corrupted scalar bits");
        }
        values[i] = bits_float((a[i] << 16) | b[i]);
      }
    } else {
      for (std::size_t i = 0; i < count; ++i) {
        values[i] =
            static_cast<DetailScalar>(Scalar(unzigzag(a[i])) * step / (scale ? (*scale)[i] : 1));
      }
    }
    for (std::size_t i = 0; i < count; ++i) {
      if (!std::isfinite(values[i])) {
        throw InvalidInput(std::string("detail payload: non-finite ") + what + " at point " +
                           std::to_string(i));
      }
    }
  };
  const auto scalars = [&](std::vector<DetailScalar>& values, Scalar step, const char* what,
                           const std::vector<Scalar>* scale = nullptr) {
    scalars_of(values, n, step, what, scale);
  };
  if (relative_beta) {
    const std::vector<std::uint32_t> a = read_stream(in, n);
    measured(sizes.beta1);
    const std::vector<std::uint32_t> b = read_stream(in, n);
    out.beta1.resize(n);
    out.beta2.resize(n);
    for (std::size_t i = 0; i < n; ++i) {
      const auto& t = out.triangles[i];
      const TangentGrid tangent(coarse->positions[t[0]], coarse->positions[t[1]],
                                coarse->positions[t[2]]);
      const auto betas = tangent.betas(Scalar(unzigzag(a[i])), Scalar(unzigzag(b[i])), beta_step);
      out.beta1[i] = static_cast<DetailScalar>(betas[0]);
      out.beta2[i] = static_cast<DetailScalar>(betas[1]);
      if (!std::isfinite(out.beta1[i]) || !std::isfinite(out.beta2[i])) {
        throw InvalidInput("detail payload: non-finite beta at point " + std::to_string(i));
      }
    }
  } else {
    scalars(out.beta1, beta_step, "beta1");
    measured(sizes.beta1);
    scalars(out.beta2, beta_step, "beta2");
  }
  measured(sizes.beta2);
  scalars(out.delta, delta_step, "delta");
  measured(sizes.delta);
  if (tilde) scalars(out.delta_tilde, tilde_step, "delta_tilde");
  measured(sizes.delta_tilde);
  if ((flags & kFlagCorrections) != 0) {
    std::uint64_t corrected = 0;
    if (!draco::DecodeVarint(&corrected, &in) || corrected == 0 || corrected > n) {
      throw InvalidInput("detail payload: corrupted correction count");
    }
    const std::vector<std::uint32_t> gaps = read_stream(in, corrected);
    out.corrected.resize(corrected);
    std::uint64_t at = 0;
    for (std::size_t j = 0; j < corrected; ++j) {
      at += gaps[j] + (j == 0 ? 0 : 1);
      if (at >= n) throw InvalidInput("detail payload: corrected index beyond the level");
      out.corrected[j] = static_cast<Index>(at);
    }
    const std::vector<Scalar> scales =
        relative_beta ? frame_scales(out, *coarse) : std::vector<Scalar>{};
    const auto components = [&](std::vector<std::array<DetailScalar, 3>>& values) {
      values.resize(corrected);
      std::vector<DetailScalar> column;
      for (int c = 0; c < 3; ++c) {
        scalars_of(column, corrected, correction_step, "correction",
                   relative_beta ? &scales : nullptr);
        for (std::size_t j = 0; j < corrected; ++j) values[j][std::size_t(c)] = column[j];
      }
    };
    components(out.correction);
    if (tilde) components(out.fast_correction);
  }
  measured(sizes.corrections);
  const std::uint64_t body = bytes.size() - in.remaining_size();
  std::uint64_t length = 0;
  if (!draco::DecodeVarint(&length, &in) || length != body || in.remaining_size() != 0) {
    throw InvalidInput("detail payload: corrupted or truncated (length mismatch)");
  }
  sizes.header += bytes.size() - body;
  if (field_bytes != nullptr) *field_bytes = sizes;
  return out;
}

DetailEncoding detail_encoding_for_bits(const DetailLevel& details, int bits) {
  DetailEncoding out;
  const int b = clamp_bits(bits, "detail");
  const auto span = [&](std::initializer_list<const std::vector<DetailScalar>*> arrays) {
    Scalar lo = 0, hi = 0;
    for (const auto* a : arrays) {
      for (const DetailScalar v : *a) lo = std::min(lo, Scalar(v)), hi = std::max(hi, Scalar(v));
    }
    return std::max(hi - lo, Scalar(1e-30)) / Scalar((std::uint64_t(1) << b) - 1);
  };
  out.beta_step = span({&details.beta1, &details.beta2});
  out.delta_step = span({&details.delta});
  out.tilde_step = details.has_delta_tilde() ? span({&details.delta_tilde}) : out.delta_step;
  return out;
}

DetailEncoding matched_detail_encoding(const DetailLevel& details, const PointSet& coarse,
                                       DetailScaling scaling, Scalar rms) {
  DetailEncoding out = detail_encoding_for_bits(details, 16);
  const std::size_t n = details.size();
  if (n == 0 || !(rms > 0) || !std::isfinite(rms)) return out;
  Scalar edges = 0;  // mean of |p1 - p0|^2 + |p2 - p0|^2
  Scalar scale2 = 0;  // mean square of delta's scale factor
  for (const auto& t : details.triangles) {
    if (std::max({t[0], t[1], t[2]}) >= coarse.size()) {
      throw InvalidInput("matched_detail_encoding: triangle outside the coarse level");
    }
    const Vec3& p0 = coarse.positions[t[0]];
    const Vec3 e1 = coarse.positions[t[1]] - p0;
    const Vec3 e2 = coarse.positions[t[2]] - p0;
    edges += e1.squaredNorm() + e2.squaredNorm();
    const Scalar area = 0.5 * e1.cross(e2).norm();
    const Scalar s = scaling == DetailScaling::kArea     ? area
                     : scaling == DetailScaling::kLength ? std::sqrt(area)
                                                         : 1;
    scale2 += s * s;
  }
  edges /= Scalar(n);
  scale2 /= Scalar(n);
  // A uniform quantization step q has variance q^2 / 12. r = p0 + beta1 e1 + beta2 e2 moves
  // tangentially by a variance q_beta^2 / 12 (|e1|^2 + |e2|^2), p along n(q) by q_delta^2 / 12
  // (times delta's scale): the three directions get a third of the variance each.
  const Scalar variance = rms * rms;
  if (edges > 0) out.beta_step = std::sqrt(12 * (2 * variance / 3) / edges);
  if (scale2 > 0) out.delta_step = std::sqrt(12 * (variance / 3) / scale2);
  // delta_tilde only seeds the intersection of Eq. 15 with q's neighbourhood on the line: a
  // coarser step keeps it on the right sheet.
  out.tilde_step = out.delta_step * kTildeStepFactor;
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
