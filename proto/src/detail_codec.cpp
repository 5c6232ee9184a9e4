// The detail payload of one level (MPD2, and MPD3 for tuples grouped by t0), in stages: each
// direction writes or reads the header, the triangle indices, the barycentric coordinates, delta
// and delta_tilde, the corrections and the closing length, in that order, each stage a function
// that checks its own bounds (decoding) or its own preconditions (encoding). codec.h documents the
// format; wire_codec_test pins its bytes.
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
#include <functional>
#include <limits>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "codec_internal.h"
#include "detail_format.h"
#include "detail_stages.h"
#include "mps/error.h"
#include "mps/knn.h"
#include "mps/synthesis.h"
#include "mps/wire/codec.h"

namespace mps::wire {
namespace {

using namespace detail_format;  // NOLINT(google-build-using-namespace): this file is its user
using detail_stages::DetailHeader;
using detail_stages::TriangleSymbols;

// --- the stages of a detail payload ------------------------------------------------------------
// Both directions run the same stages in the same order: the header, the triangle indices, the
// barycentric coordinates, delta and delta_tilde, the corrections, the closing length. Each
// decoding stage checks its own bounds and throws InvalidInput naming what it found wrong.

/// Bytes per field as a payload is written or read: each stage marks where its field ends.
class FieldMeter {
 public:
  explicit FieldMeter(std::size_t at) : last_(at) {}
  void mark(std::size_t at, std::size_t& field) {
    field += at - last_;
    last_ = at;
  }

 private:
  std::size_t last_;
};

// -- encoding --

/// The points the triangles index (1 + the largest index), after checking that the tuples and
/// the encoding can be written at all.
Index check_encodable(const DetailLevel& details, const DetailEncoding& encoding) {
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
  const std::size_t corrected = details.corrected.size();
  if (details.correction.size() != corrected ||
      (tilde && corrected > 0 && details.fast_correction.size() != corrected)) {
    throw InvalidInput("encode_details: correction arrays differ in size");
  }
  for (std::size_t j = 0; j < corrected; ++j) {
    const Index i = details.corrected[j];
    if (i >= n || (j > 0 && i <= details.corrected[j - 1])) {
      throw InvalidInput("encode_details: corrected indices not ascending within the level");
    }
  }
  return coarse_points;
}

/// What the header will say: the layout (MPD3 where t0 never decreases; nearest ranks where the
/// coarser level is given) and the steps.
DetailHeader plan_header(const DetailLevel& details, const DetailEncoding& encoding,
                         const PointSet* coarse, Index coarse_points) {
  const std::size_t n = details.size();
  DetailHeader h;
  h.points = n;
  h.grouped = n > 0;
  for (std::size_t i = 1; i < n && h.grouped; ++i) {
    h.grouped = details.triangles[i - 1][0] <= details.triangles[i][0];
  }
  const bool nearest = h.grouped && coarse != nullptr;
  if (nearest && coarse_points > coarse->size()) {
    throw InvalidInput("encode_details: triangle index outside the coarser level given");
  }
  const bool correction_step = h.grouped && !encoding.lossless && encoding.correction_step > 0;
  const bool relative_beta = nearest && !encoding.lossless && encoding.relative_beta;
  if (correction_step) check_step(encoding.correction_step, "correction");
  h.flags = (encoding.lossless ? kFlagLossless : 0) | (encoding.with_delta_tilde ? kFlagTilde : 0) |
            (!details.corrected.empty() ? kFlagCorrections : 0) |
            (nearest ? kFlagNearestRanks : 0) | (correction_step ? kFlagCorrectionStep : 0) |
            (relative_beta ? kFlagRelativeBeta : 0);
  if (!encoding.lossless) {
    h.beta_step = encoding.beta_step;
    h.delta_step = encoding.delta_step;
    h.tilde_step = encoding.tilde_step;
  }
  h.correction_step = correction_step ? encoding.correction_step : encoding.beta_step;
  return h;
}

void write_header(const DetailHeader& h, draco::EncoderBuffer& out) {
  out.Encode(h.grouped ? kGroupedDetailMagic : kDetailMagic, sizeof kDetailMagic);
  out.Encode(h.flags);
  draco::EncodeVarint<std::uint64_t>(h.points, &out);
  if (!h.lossless()) {
    out.Encode(h.beta_step);
    out.Encode(h.delta_step);
    if (h.tilde()) out.Encode(h.tilde_step);
    if (h.own_correction_step()) out.Encode(h.correction_step);
  }
}

/// Each index as a rank in its context (the move-to-front lists, or the nearest points of t0 in
/// the coarser level), the explicit difference where it has none.
TriangleSymbols triangle_symbols(const DetailLevel& details, const DetailHeader& h,
                                 Index coarse_points, const PointSet* coarse) {
  const std::size_t n = details.size();
  TriangleSymbols s;
  for (auto& r : s.ranks) r.reserve(n);
  TriangleContext context(h.nearest() ? 0 : coarse_points);
  std::optional<NearestRanks> near;
  if (h.nearest()) near.emplace(*coarse);
  std::array<Index, 3> previous{0, 0, 0};
  for (std::size_t i = 0; i < n; ++i) {
    const auto& t = details.triangles[i];
    if (!h.grouped) {
      const std::vector<Index>& candidates = context.t0_candidates(previous, i == 0);
      s.ranks[0].push_back(NearestRanks::rank_in(candidates, t[0]));
      if (s.ranks[0].back() == 0) {
        s.explicit_values[0].push_back(zigzag(std::int64_t(t[0]) - previous[0]));
      }
    }
    for (int k = 1; k < 3; ++k) {
      const std::uint32_t r =
          h.nearest()
              ? NearestRanks::rank_in(k == 1 ? near->first(t[0]) : near->second(t[0], t[1]), t[k])
              : context.rank(t[0], t[k]);
      s.ranks[k].push_back(r);
      if (r == 0) s.explicit_values[k].push_back(zigzag(std::int64_t(t[k]) - t[0]));
    }
    if (!h.nearest()) context.use(t);
    previous = t;
  }
  return s;
}

void write_triangles(const DetailLevel& details, const DetailHeader& h, const TriangleSymbols& s,
                     draco::EncoderBuffer& out, FieldMeter& meter, DetailFieldBytes& sizes) {
  if (h.grouped) {
    const Index groups = details.triangles.back()[0] + 1;
    std::vector<std::uint32_t> counts(groups, 0);
    for (const auto& t : details.triangles) ++counts[t[0]];
    draco::EncodeVarint<std::uint64_t>(groups, &out);
    write_stream(counts, out);
  } else {
    write_stream(s.ranks[0], out);
    write_stream(s.explicit_values[0], out);
  }
  meter.mark(out.size(), sizes.t0);
  for (int k = 1; k < 3; ++k) {
    write_stream(s.ranks[k], out);
    write_stream(s.explicit_values[k], out);
    meter.mark(out.size(), k == 1 ? sizes.t1 : sizes.t2);
  }
}

/// A quantized value as its zigzagged integer.
std::uint32_t quantized_symbol(Scalar value_over_step) {
  const Scalar q = std::round(value_over_step);
  if (!(std::abs(q) < Scalar(1 << 30))) {
    throw InvalidInput("encode_details: quantization step too small for the values");
  }
  return zigzag(static_cast<std::int64_t>(q));
}

/// Scalars: raw float bits split in two 16-bit symbol streams (lossless), or quantized by `step`
/// (each times its `scale` first, when given) and zigzagged in one.
void write_scalars(const std::vector<DetailScalar>& values, bool lossless, Scalar step,
                   draco::EncoderBuffer& out, const std::vector<Scalar>* scale = nullptr) {
  const std::size_t count = values.size();
  std::vector<std::uint32_t> a(count), b;
  if (lossless) {
    b.resize(count);
    for (std::size_t i = 0; i < count; ++i) {
      const std::uint32_t u = float_bits(values[i]);
      a[i] = u >> 16;
      b[i] = u & 0xffffu;
    }
  } else {
    for (std::size_t i = 0; i < count; ++i) {
      a[i] = quantized_symbol(Scalar(values[i]) * (scale ? (*scale)[i] : 1) / step);
    }
  }
  write_stream(a, out);
  if (lossless) write_stream(b, out);
}

/// beta1 and beta2: as scalars, or (kFlagRelativeBeta) as r's coordinates on the grid of its
/// triangle's plane.
void write_betas(const DetailLevel& details, const DetailHeader& h, const PointSet* coarse,
                 draco::EncoderBuffer& out, FieldMeter& meter, DetailFieldBytes& sizes) {
  if (!h.relative_beta()) {
    write_scalars(details.beta1, h.lossless(), h.beta_step, out);
    meter.mark(out.size(), sizes.beta1);
    write_scalars(details.beta2, h.lossless(), h.beta_step, out);
    meter.mark(out.size(), sizes.beta2);
    return;
  }
  const std::size_t n = details.size();
  std::array<std::vector<std::uint32_t>, 2> grid;
  for (auto& g : grid) g.resize(n);
  for (std::size_t i = 0; i < n; ++i) {
    const auto& t = details.triangles[i];
    const TangentGrid tangent(coarse->positions[t[0]], coarse->positions[t[1]],
                              coarse->positions[t[2]]);
    const auto ab = tangent.coordinates(details.beta1[i], details.beta2[i], h.beta_step);
    for (std::size_t k = 0; k < 2; ++k) grid[k][i] = quantized_symbol(ab[k]);
  }
  write_stream(grid[0], out);
  meter.mark(out.size(), sizes.beta1);
  write_stream(grid[1], out);
  meter.mark(out.size(), sizes.beta2);
}

/// The corrections: their count, the gaps between their ascending indices, then three component
/// streams for the exact variant and, with delta_tilde, three for the fast one.
void write_corrections(const DetailLevel& details, const DetailHeader& h, const PointSet* coarse,
                       draco::EncoderBuffer& out) {
  const std::size_t corrected = details.corrected.size();
  if (corrected == 0) return;
  draco::EncodeVarint<std::uint64_t>(corrected, &out);
  std::vector<std::uint32_t> gaps(corrected);
  for (std::size_t j = 0; j < corrected; ++j) {
    const Index i = details.corrected[j];
    gaps[j] = j == 0 ? i : i - details.corrected[j - 1] - 1;
  }
  write_stream(gaps, out);
  const std::vector<Scalar> scales =
      h.relative_beta() ? frame_scales(details, *coarse) : std::vector<Scalar>{};
  const auto components = [&](const std::vector<std::array<DetailScalar, 3>>& values) {
    for (std::size_t c = 0; c < 3; ++c) {
      std::vector<DetailScalar> column(corrected);
      for (std::size_t j = 0; j < corrected; ++j) column[j] = values[j][c];
      write_scalars(column, h.lossless(), h.correction_step, out,
                    h.relative_beta() ? &scales : nullptr);
    }
  };
  components(details.correction);
  if (h.tilde()) components(details.fast_correction);
}

}  // namespace

// -- decoding: the stages of detail_stages.h --

namespace detail_stages {

using namespace detail_format;  // NOLINT(google-build-using-namespace)

DetailHeader read_header(std::string_view bytes, draco::DecoderBuffer& in,
                         std::size_t coarse_points, const PointSet* coarse) {
  if (bytes.size() < sizeof kDetailMagic + 1 ||
      (std::memcmp(bytes.data(), kDetailMagic, sizeof kDetailMagic) != 0 &&
       std::memcmp(bytes.data(), kGroupedDetailMagic, sizeof kDetailMagic) != 0)) {
    throw InvalidInput("detail payload: not a detail payload (bad magic)");
  }
  DetailHeader h;
  h.grouped = std::memcmp(bytes.data(), kGroupedDetailMagic, sizeof kDetailMagic) == 0;
  in.Advance(sizeof kDetailMagic);
  const std::uint8_t known =
      kFlagLossless | kFlagTilde | kFlagCorrections |
      (h.grouped ? kFlagNearestRanks | kFlagCorrectionStep | kFlagRelativeBeta : 0);
  if (!in.Decode(&h.flags) || (h.flags & ~known) != 0 || !draco::DecodeVarint(&h.points, &in)) {
    throw InvalidInput("detail payload: corrupted or truncated header");
  }
  if (h.relative_beta() && (!h.nearest() || h.lossless())) {
    throw InvalidInput("detail payload: corrupted header (relative beta without nearest ranks)");
  }
  if (h.nearest() && (coarse == nullptr || coarse->size() != coarse_points)) {
    throw InvalidInput("detail payload: ranks among nearest points need the coarser level");
  }
  // Every point costs at least a few bits: a count beyond the payload's size is corrupt.
  if (h.points > 8 * std::uint64_t(bytes.size()) + 64) {
    throw InvalidInput("detail payload: point count beyond the payload's size");
  }
  if (h.own_correction_step() && h.lossless()) {
    throw InvalidInput("detail payload: corrupted header (a correction step when lossless)");
  }
  if (!h.lossless()) {
    if (!in.Decode(&h.beta_step) || !in.Decode(&h.delta_step) ||
        (h.tilde() && !in.Decode(&h.tilde_step)) ||
        (h.own_correction_step() && !in.Decode(&h.correction_step))) {
      throw InvalidInput("detail payload: corrupted or truncated header");
    }
    check_step(h.beta_step, "beta");
    check_step(h.delta_step, "delta");
    if (h.tilde()) check_step(h.tilde_step, "delta_tilde");
    if (h.own_correction_step()) check_step(h.correction_step, "correction");
  }
  if (!h.own_correction_step()) h.correction_step = h.beta_step;
  return h;
}

/// MPD3's t0 of each point, from the counts per coarse point.
std::vector<Index> read_grouped_t0(draco::DecoderBuffer& in, const DetailHeader& h,
                                   std::size_t coarse_points) {
  std::uint64_t groups = 0;
  if (!draco::DecodeVarint(&groups, &in) || groups == 0 || groups > coarse_points) {
    throw InvalidInput("detail payload: grouped t0 beyond the coarser level (" +
                       std::to_string(coarse_points) + " points)");
  }
  const std::vector<std::uint32_t> counts = read_stream(in, groups);
  std::vector<Index> t0;
  t0.reserve(h.points);
  for (std::size_t g = 0; g < counts.size(); ++g) {
    if (counts[g] > h.points - t0.size()) {
      throw InvalidInput("detail payload: grouped t0 counts exceed the point count");
    }
    t0.insert(t0.end(), counts[g], static_cast<Index>(g));
  }
  if (t0.size() != h.points) {
    throw InvalidInput("detail payload: grouped t0 counts do not add up to the point count");
  }
  return t0;
}

/// The rank streams (and their escapes) of the vertices that travel as ranks.
TriangleSymbols read_triangle_symbols(draco::DecoderBuffer& in, const DetailHeader& h,
                                      const std::function<void(int)>& measured) {
  TriangleSymbols s;
  for (int k = h.grouped ? 1 : 0; k < 3; ++k) {
    s.ranks[k] = read_stream(in, h.points);
    const auto escapes =
        static_cast<std::uint64_t>(std::count(s.ranks[k].begin(), s.ranks[k].end(), 0u));
    s.explicit_values[k] = read_stream(in, escapes);
    measured(k);
  }
  return s;
}

/// The triangles, replaying the encoder's contexts; every index checked against the coarser level.
std::vector<std::array<Index, 3>> decode_triangles(const TriangleSymbols& s,
                                                   const std::vector<Index>& grouped_t0,
                                                   const DetailHeader& h, std::size_t coarse_points,
                                                   const PointSet* coarse) {
  const std::size_t n = h.points;
  std::vector<std::array<Index, 3>> triangles(n);
  TriangleContext context(h.nearest() ? 0 : coarse_points);
  std::optional<NearestRanks> near;
  if (h.nearest()) near.emplace(*coarse);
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
  const auto bad_rank = [](std::size_t i) {
    return InvalidInput("detail payload: bad index rank at point " + std::to_string(i));
  };
  for (std::size_t i = 0; i < n; ++i) {
    std::array<Index, 3> t{};
    if (h.grouped) {
      t[0] = grouped_t0[i];
    } else {
      const std::vector<Index>& candidates = context.t0_candidates(previous, i == 0);
      const std::uint32_t r0 = s.ranks[0][i];
      if (r0 == 0) {
        t[0] = checked(
            std::int64_t(previous[0]) + unzigzag(s.explicit_values[0][next_explicit[0]++]), i);
      } else if (r0 <= candidates.size()) {
        t[0] = candidates[r0 - 1];
      } else {
        throw bad_rank(i);
      }
    }
    for (int k = 1; k < 3; ++k) {
      const std::uint32_t r = s.ranks[k][i];
      if (r == 0) {
        t[k] = checked(std::int64_t(t[0]) + unzigzag(s.explicit_values[k][next_explicit[k]++]), i);
      } else if (h.nearest()) {
        const std::vector<Index>& candidates =
            k == 1 ? near->first(t[0]) : near->second(t[0], t[1]);
        if (r > candidates.size()) throw bad_rank(i);
        t[k] = candidates[r - 1];
      } else if (r <= context.neighbour_count(t[0])) {
        t[k] = context.neighbour(t[0], r);
      } else {
        throw bad_rank(i);
      }
    }
    triangles[i] = t;
    if (!h.nearest()) context.use(t);
    previous = t;
  }
  return triangles;
}

std::vector<DetailScalar> read_scalars(draco::DecoderBuffer& in, std::size_t count, bool lossless,
                                       Scalar step, const char* what,
                                       const std::vector<Scalar>* scale) {
  const std::vector<std::uint32_t> a = read_stream(in, count);
  std::vector<DetailScalar> values(count);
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
  return values;
}

void read_betas(draco::DecoderBuffer& in, const DetailHeader& h, const PointSet* coarse,
                DetailLevel& out, const std::function<void(std::size_t&)>& measured,
                DetailFieldBytes& sizes) {
  const std::size_t n = h.points;
  if (!h.relative_beta()) {
    out.beta1 = read_scalars(in, n, h.lossless(), h.beta_step, "beta1");
    measured(sizes.beta1);
    out.beta2 = read_scalars(in, n, h.lossless(), h.beta_step, "beta2");
    measured(sizes.beta2);
    return;
  }
  const std::vector<std::uint32_t> a = read_stream(in, n);
  measured(sizes.beta1);
  const std::vector<std::uint32_t> b = read_stream(in, n);
  measured(sizes.beta2);
  out.beta1.resize(n);
  out.beta2.resize(n);
  for (std::size_t i = 0; i < n; ++i) {
    const auto& t = out.triangles[i];
    const TangentGrid tangent(coarse->positions[t[0]], coarse->positions[t[1]],
                              coarse->positions[t[2]]);
    const auto betas = tangent.betas(Scalar(unzigzag(a[i])), Scalar(unzigzag(b[i])), h.beta_step);
    out.beta1[i] = static_cast<DetailScalar>(betas[0]);
    out.beta2[i] = static_cast<DetailScalar>(betas[1]);
    if (!std::isfinite(out.beta1[i]) || !std::isfinite(out.beta2[i])) {
      throw InvalidInput("detail payload: non-finite beta at point " + std::to_string(i));
    }
  }
}

void read_corrections(draco::DecoderBuffer& in, const DetailHeader& h, const PointSet* coarse,
                      DetailLevel& out) {
  if (!h.corrections()) return;
  std::uint64_t corrected = 0;
  if (!draco::DecodeVarint(&corrected, &in) || corrected == 0 || corrected > h.points) {
    throw InvalidInput("detail payload: corrupted correction count");
  }
  const std::vector<std::uint32_t> gaps = read_stream(in, corrected);
  out.corrected.resize(corrected);
  std::uint64_t at = 0;
  for (std::size_t j = 0; j < corrected; ++j) {
    at += gaps[j] + (j == 0 ? 0 : 1);
    if (at >= h.points) throw InvalidInput("detail payload: corrected index beyond the level");
    out.corrected[j] = static_cast<Index>(at);
  }
  const std::vector<Scalar> scales =
      h.relative_beta() ? frame_scales(out, *coarse) : std::vector<Scalar>{};
  const auto components = [&](std::vector<std::array<DetailScalar, 3>>& values) {
    values.resize(corrected);
    for (std::size_t c = 0; c < 3; ++c) {
      const std::vector<DetailScalar> column =
          read_scalars(in, corrected, h.lossless(), h.correction_step, "correction",
                       h.relative_beta() ? &scales : nullptr);
      for (std::size_t j = 0; j < corrected; ++j) values[j][c] = column[j];
    }
  };
  components(out.correction);
  if (h.tilde()) components(out.fast_correction);
}

}  // namespace detail_stages

std::string encode_details(const DetailLevel& details, const DetailEncoding& encoding,
                           DetailFieldBytes* field_bytes, const PointSet* coarse) {
  const Index coarse_points = check_encodable(details, encoding);
  const DetailHeader header = plan_header(details, encoding, coarse, coarse_points);
  DetailFieldBytes sizes;
  draco::EncoderBuffer out;
  write_header(header, out);
  const TriangleSymbols symbols = triangle_symbols(details, header, coarse_points, coarse);
  sizes.header = out.size();
  FieldMeter meter(out.size());
  write_triangles(details, header, symbols, out, meter, sizes);
  write_betas(details, header, coarse, out, meter, sizes);
  write_scalars(details.delta, header.lossless(), header.delta_step, out);
  meter.mark(out.size(), sizes.delta);
  if (header.tilde()) write_scalars(details.delta_tilde, header.lossless(), header.tilde_step, out);
  meter.mark(out.size(), sizes.delta_tilde);
  write_corrections(details, header, coarse, out);
  meter.mark(out.size(), sizes.corrections);
  // The payload's length closes it: a truncation the entropy decoder would not notice is refused.
  draco::EncodeVarint<std::uint64_t>(out.size(), &out);
  meter.mark(out.size(), sizes.header);
  if (field_bytes != nullptr) *field_bytes = sizes;
  return std::string(out.data(), out.size());
}

DetailLevel decode_details(std::string_view bytes, std::size_t coarse_points,
                           DetailFieldBytes* field_bytes, const PointSet* coarse) {
  using namespace detail_stages;  // NOLINT(google-build-using-namespace): its stages, in order
  draco::DecoderBuffer in;
  in.Init(bytes.data(), bytes.size());
  in.set_bitstream_version(draco::kDracoPointCloudBitstreamVersion);
  const DetailHeader header = read_header(bytes, in, coarse_points, coarse);
  const auto position = [&] { return bytes.size() - in.remaining_size(); };
  DetailFieldBytes sizes;
  sizes.header = position();
  FieldMeter meter(position());
  const auto measured = [&](std::size_t& field) { meter.mark(position(), field); };

  std::vector<Index> grouped_t0;
  if (header.grouped) {
    grouped_t0 = read_grouped_t0(in, header, coarse_points);
    measured(sizes.t0);
  }
  const TriangleSymbols symbols = read_triangle_symbols(in, header, [&](int k) {
    measured(k == 0 ? sizes.t0 : k == 1 ? sizes.t1 : sizes.t2);
  });
  DetailLevel out;
  out.triangles = decode_triangles(symbols, grouped_t0, header, coarse_points, coarse);
  read_betas(in, header, coarse, out, measured, sizes);
  out.delta = read_scalars(in, header.points, header.lossless(), header.delta_step, "delta");
  measured(sizes.delta);
  if (header.tilde()) {
    out.delta_tilde =
        read_scalars(in, header.points, header.lossless(), header.tilde_step, "delta_tilde");
  }
  measured(sizes.delta_tilde);
  read_corrections(in, header, coarse, out);
  measured(sizes.corrections);

  const std::uint64_t body = position();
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
  Scalar edges = 0;   // mean of |p1 - p0|^2 + |p2 - p0|^2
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

}  // namespace mps::wire
