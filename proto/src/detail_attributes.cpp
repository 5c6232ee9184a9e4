#include "mps/wire/detail_attributes.h"

#include <draco/compression/config/compression_shared.h>
#include <draco/core/decoder_buffer.h>
#include <draco/core/encoder_buffer.h>
#include <draco/core/varint_decoding.h>
#include <draco/core/varint_encoding.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

#include "detail_format.h"
#include "mps/error.h"

namespace mps::wire {
namespace {

constexpr std::string_view kMagic = "MPA1";
enum Method : std::uint8_t { kVarints = 0, kSymbols = 1, kFloatPairs = 2 };
// Symbols beyond this would make the rANS frequency tables large (see kMaxDetailBits).
constexpr double kMaxSymbolResidual = 1 << 15;

std::uint64_t zigzag64(std::int64_t v) {
  return (static_cast<std::uint64_t>(v) << 1) ^ static_cast<std::uint64_t>(v >> 63);
}
std::int64_t unzigzag64(std::uint64_t s) {
  return static_cast<std::int64_t>(s >> 1) ^ -static_cast<std::int64_t>(s & 1);
}

void write_integers(const std::vector<double>& values, draco::EncoderBuffer& out) {
  bool small = true;
  for (const double v : values) small = small && std::abs(v) < kMaxSymbolResidual;
  const std::uint8_t method = small ? kSymbols : kVarints;
  out.Encode(method);
  if (small) {
    std::vector<std::uint32_t> symbols(values.size());
    for (std::size_t i = 0; i < values.size(); ++i) {
      symbols[i] = detail_format::zigzag(std::int64_t(values[i]));
    }
    detail_format::write_stream(symbols, out);
    return;
  }
  for (const double v : values) draco::EncodeVarint<std::uint64_t>(zigzag64(std::int64_t(v)), &out);
}

void write_floats(const std::vector<double>& values, draco::EncoderBuffer& out) {
  out.Encode(std::uint8_t(kFloatPairs));
  for (const double v : values) out.Encode(v);  // little endian, as every supported host
}

std::vector<double> read_integers(draco::DecoderBuffer& in, std::uint8_t method,
                                  std::size_t count) {
  if (method == kSymbols) {
    const std::vector<std::uint32_t> symbols = detail_format::read_stream(in, count);
    std::vector<double> out(count);
    for (std::size_t i = 0; i < count; ++i) out[i] = double(detail_format::unzigzag(symbols[i]));
    return out;
  }
  // A varint takes a byte at least: a count the block cannot hold allocates nothing.
  if (in.remaining_size() < 0 || std::uint64_t(in.remaining_size()) < count) {
    throw InvalidInput("attribute residuals: truncated integer residuals");
  }
  std::vector<double> out(count);
  for (std::size_t i = 0; i < count; ++i) {
    std::uint64_t s = 0;
    if (!draco::DecodeVarint(&s, &in)) {
      throw InvalidInput("attribute residuals: truncated integer residuals");
    }
    out[i] = double(unzigzag64(s));
  }
  return out;
}

std::vector<double> read_floats(draco::DecoderBuffer& in, std::size_t count) {
  if (in.remaining_size() < 0 || std::uint64_t(in.remaining_size()) / 8 < count) {
    throw InvalidInput("attribute residuals: truncated float residuals");
  }
  std::vector<double> out(count);
  for (std::size_t i = 0; i < count; ++i) {
    in.Decode(&out[i]);
    // The pair's second value may be +inf: its fallback (the first is then the value itself).
    const bool fallback = i % 2 == 1 && out[i] == std::numeric_limits<double>::infinity();
    if (!std::isfinite(out[i]) && !fallback) {
      throw InvalidInput("attribute residuals: a float residual that is not finite");
    }
  }
  return out;
}

}  // namespace

std::string encode_attribute_residuals(const std::vector<std::vector<double>>& residuals,
                                       const PointAttributes& layout, std::size_t points) {
  if (residuals.size() != layout.size()) {
    throw InvalidInput("attribute residuals: one vector per channel expected");
  }
  draco::EncoderBuffer out;
  out.Encode(kMagic.data(), kMagic.size());
  draco::EncodeVarint<std::uint64_t>(points, &out);
  draco::EncodeVarint<std::uint64_t>(layout.size(), &out);
  for (std::size_t k = 0; k < layout.size(); ++k) {
    const bool floats = is_float_type(layout[k].type);
    const std::size_t expected = points * std::size_t(layout[k].components) * (floats ? 2 : 1);
    if (residuals[k].size() != expected) {
      throw InvalidInput("attribute residuals: channel '" + layout[k].name + "' has " +
                         std::to_string(residuals[k].size()) + " residuals, expected " +
                         std::to_string(expected));
    }
    floats ? write_floats(residuals[k], out) : write_integers(residuals[k], out);
  }
  return std::string(out.data(), out.size());
}

std::vector<std::vector<double>> decode_attribute_residuals(std::string_view bytes,
                                                            const PointAttributes& layout,
                                                            std::size_t points) {
  if (bytes.substr(0, kMagic.size()) != kMagic) {
    throw InvalidInput("attribute residuals: no MPA1 magic");
  }
  draco::DecoderBuffer in;
  in.Init(bytes.data() + kMagic.size(), bytes.size() - kMagic.size());
  // The symbol coder reads by the bitstream version it is told (as detail_codec.cpp's).
  in.set_bitstream_version(draco::kDracoPointCloudBitstreamVersion);
  std::uint64_t n = 0, channels = 0;
  if (!draco::DecodeVarint(&n, &in) || !draco::DecodeVarint(&channels, &in) || n != points ||
      channels != layout.size()) {
    throw InvalidInput("attribute residuals: the point or channel count does not fit the level");
  }
  std::vector<std::vector<double>> out;
  for (const PointAttribute& channel : layout) {
    std::uint8_t method = 0;
    if (!in.Decode(&method)) throw InvalidInput("attribute residuals: truncated");
    const bool floats = is_float_type(channel.type);
    if (floats != (method == kFloatPairs) || method > kFloatPairs) {
      throw InvalidInput("attribute residuals: method " + std::to_string(int(method)) +
                         " does not fit channel '" + channel.name + "'");
    }
    const std::size_t count = points * std::size_t(channel.components);
    out.push_back(floats ? read_floats(in, 2 * count) : read_integers(in, method, count));
  }
  if (in.remaining_size() != 0) throw InvalidInput("attribute residuals: trailing bytes");
  return out;
}

}  // namespace mps::wire
