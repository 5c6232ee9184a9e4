// Writes the seeds of fuzz/corpus_attributes: real MPA1 blocks of every layout of
// attribute_fuzz.h (levels of 1, 9 and 300 points, values drawn by a fixed generator, some far
// from their interpolation so that the varint and float methods appear beside rANS), each
// prefixed with the layout's byte and the point count as fuzz_attribute_residuals.cpp reads them.
//   mps-fuzz-attribute-seeds fuzz/corpus_attributes
// Deterministic: rerunning it rewrites the same files.

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>

#include "attribute_fuzz.h"
#include "mps/attribute_details.h"
#include "mps/wire/detail_attributes.h"

namespace {

using namespace mps;

// Values of `layout` for `points` points within every type's range, one in 16 far off.
PointAttributes fine_attributes(const PointAttributes& layout, std::size_t points,
                                std::uint64_t seed) {
  std::uint64_t state = seed;
  const auto unit = [&] {  // a fixed LCG: the seeds must not depend on the library's generators
    state = state * 6364136223846793005ULL + 1442695040888963407ULL;
    return double(state >> 11) / double(1ULL << 53);
  };
  PointAttributes out = layout;
  for (PointAttribute& a : out) {
    for (std::size_t v = 0; v < points * std::size_t(a.components); ++v) {
      const bool far = v % 16 == 5;
      double x = 0;
      if (a.is_color() && is_float_type(a.type)) {
        x = unit();
      } else if (is_float_type(a.type)) {
        x = far ? 1e6 * (unit() - 0.5) : 20 * unit();
      } else if (a.type == AttributeType::kUint8) {
        x = std::floor(255 * unit());
      } else if (a.type == AttributeType::kInt8) {
        x = std::floor(200 * unit()) - 100;
      } else {
        x = std::floor((far ? 60000 : 50) * unit());
      }
      a.values.push_back(to_storage(x, a.type));
    }
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: mps-fuzz-attribute-seeds DIR\n");
    return 2;
  }
  const std::filesystem::path dir = argv[1];
  std::filesystem::create_directories(dir);
  const auto& layouts = fuzz::attribute_layouts();
  for (std::size_t k = 0; k < layouts.size(); ++k) {
    for (const std::size_t points : {std::size_t(1), std::size_t(9), std::size_t(300)}) {
      DetailLevel details = fuzz::attribute_tuples(points);
      const PointAttributes fine = fine_attributes(layouts[k], points, 11 + k * 31 + points);
      const PointAttributes coarse = fuzz::coarse_attributes(layouts[k]);
      details.attribute_residuals = attribute_residuals(coarse, fine, details);
      const std::string block =
          wire::encode_attribute_residuals(details.attribute_residuals, layouts[k], points);
      // A seed must reach the synthesis: its block decodes and rebuilds the values it came from.
      details.attribute_residuals = wire::decode_attribute_residuals(block, layouts[k], points);
      const PointAttributes back = synthesize_attributes(coarse, details);
      for (std::size_t c = 0; c < back.size(); ++c) {
        if (back[c].values != fine[c].values) {
          std::fprintf(stderr, "layout %zu, %zu points: the seed does not round trip\n", k, points);
          return 1;
        }
      }
      std::string seed(1, char(k));
      seed += char(points & 0xFF);
      seed += char(points >> 8);
      seed += block;
      std::ofstream(dir / ("mpa1_layout" + std::to_string(k) + "_" + std::to_string(points)),
                    std::ios::binary)
          << seed;
    }
  }
  return 0;
}
