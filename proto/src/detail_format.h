#pragma once
// The parts of the detail payload's format (detail_codec.cpp) that both directions replay: its
// magic and flags, the symbol streams, and the contexts the triangle indices are ranked in.
// Internal to mps_wire.

#include <draco/compression/config/compression_shared.h>
#include <draco/compression/entropy/symbol_decoding.h>
#include <draco/compression/entropy/symbol_encoding.h>
#include <draco/core/decoder_buffer.h>
#include <draco/core/encoder_buffer.h>
#include <draco/core/varint_decoding.h>
#include <draco/core/varint_encoding.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <utility>
#include <vector>

#include "mps/error.h"
#include "mps/knn.h"
#include "mps/synthesis.h"

namespace mps::wire::detail_format {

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
inline std::vector<Scalar> frame_scales(const DetailLevel& details, const PointSet& coarse) {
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

inline std::uint32_t zigzag(std::int64_t v) {
  return static_cast<std::uint32_t>((static_cast<std::uint64_t>(v) << 1) ^
                                    static_cast<std::uint64_t>(v >> 63));
}
inline std::int64_t unzigzag(std::uint32_t s) {
  return static_cast<std::int64_t>(s >> 1) ^ -static_cast<std::int64_t>(s & 1);
}

inline void write_stream(const std::vector<std::uint32_t>& symbols, draco::EncoderBuffer& out) {
  draco::EncodeVarint<std::uint64_t>(symbols.size(), &out);
  if (symbols.empty()) return;
  if (!draco::EncodeSymbols(symbols.data(), static_cast<int>(symbols.size()), 1, nullptr, &out)) {
    throw InvalidInput("detail payload: entropy coding failed");
  }
}

inline std::vector<std::uint32_t> read_stream(draco::DecoderBuffer& in, std::uint64_t expected) {
  std::uint64_t count = 0;
  if (!draco::DecodeVarint(&count, &in) || count != expected) {
    throw InvalidInput("detail payload: corrupted or truncated (symbol count)");
  }
  std::vector<std::uint32_t> symbols(count);
  if (count > 0 &&
      !draco::DecodeSymbols(static_cast<std::uint32_t>(count), 1, &in, symbols.data())) {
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
  explicit TriangleContext(std::size_t coarse_points)
      : lists_(coarse_points), sizes_(coarse_points, 0) {}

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

inline std::uint32_t float_bits(float v) {
  std::uint32_t u = 0;
  std::memcpy(&u, &v, sizeof u);
  return u;
}
inline float bits_float(std::uint32_t u) {
  float v = 0;
  std::memcpy(&v, &u, sizeof v);
  return v;
}

inline void check_step(Scalar step, const char* what) {
  if (!(step > 0) || !std::isfinite(step)) {
    throw InvalidInput(std::string("detail quantization: the ") + what +
                       " step must be positive and finite");
  }
}

}  // namespace mps::wire::detail_format
