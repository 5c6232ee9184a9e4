// Writes the seeds of fuzz/corpus_stages: real detail payloads (MPD2 and MPD3, quantized and
// lossless, with delta_tilde and corrections) encoded against detail_fuzz.h's coarser level, each
// cut for each stage of fuzz_detail_stages.cpp to its header followed by that stage's bytes, and
// prefixed with the stage's byte.   mps-fuzz-stage-seeds fuzz/corpus_stages
// Deterministic: rerunning it rewrites the same files.

#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include "detail_fuzz.h"
#include "detail_stages.h"
#include "mps/wire/codec.h"

namespace {

using namespace mps;
using fuzz::Stage;

/// 600 tuples over the 40 x 25 grid, t0 non-decreasing (MPD3) unless `shuffled` (MPD2); every
/// 37th point corrected.
DetailLevel tuples(bool shuffled) {
  DetailLevel d;
  std::uint64_t state = 7;
  const auto unit = [&] {  // a fixed LCG: the seeds must not depend on the library's generators
    state = state * 6364136223846793005ULL + 1442695040888963407ULL;
    return double(state >> 11) / double(1ULL << 53);
  };
  for (Index i = 0; i < 600; ++i) {
    const Index t0 = shuffled ? (i * 7919) % 1000 : i * 1000 / 600;
    const Index x = t0 % 40, y = t0 / 40;
    d.triangles.push_back({t0, x < 39 ? t0 + 1 : t0 - 1, y < 24 ? t0 + 40 : t0 - 40});
    d.beta1.push_back(DetailScalar(0.5 * unit()));
    d.beta2.push_back(DetailScalar(0.5 * unit()));
    d.delta.push_back(DetailScalar(0.02 * (unit() - 0.5)));
    d.delta_tilde.push_back(DetailScalar(0.02 * (unit() - 0.5)));
    if (i % 37 == 5) {
      d.corrected.push_back(i);
      d.correction.push_back({DetailScalar(1e-3 * unit()), DetailScalar(-1e-3 * unit()), 0});
      d.fast_correction.push_back({0, DetailScalar(1e-3 * unit()), DetailScalar(2e-3)});
    }
  }
  return d;
}

std::size_t header_bytes(const std::string& payload) {
  draco::DecoderBuffer in;
  in.Init(payload.data(), payload.size());
  in.set_bitstream_version(draco::kDracoPointCloudBitstreamVersion);
  wire::detail_stages::read_header(payload, in, fuzz::coarse_level().size(),
                                   &fuzz::coarse_level());
  return payload.size() - in.remaining_size();
}

void write(const std::filesystem::path& file, Stage stage, const std::string& header,
           const std::string& rest) {
  std::ofstream out(file, std::ios::binary);
  out.put(char(stage));
  out << header << rest;
}

/// One payload's seeds: its bytes from each stage's start, behind its header.
void write_seeds(const std::filesystem::path& dir, const std::string& name,
                 const std::string& payload) {
  wire::DetailFieldBytes f;
  wire::decode_details(payload, fuzz::coarse_level().size(), &f, &fuzz::coarse_level());
  const std::size_t h = header_bytes(payload);
  const std::string header = payload.substr(0, h);
  const std::size_t betas = h + f.t0 + f.t1 + f.t2;
  const std::size_t scalars = betas + f.beta1 + f.beta2;
  const std::size_t corrections = scalars + f.delta + f.delta_tilde;
  write(dir / (name + "_header"), Stage::kHeader, header, payload.substr(h));
  write(dir / (name + "_triangles"), Stage::kTriangles, header, payload.substr(h));
  if ((payload[3]) == '3') {
    write(dir / (name + "_grouped_t0"), Stage::kGroupedT0, header, payload.substr(h));
  }
  write(dir / (name + "_betas"), Stage::kBetas, header, payload.substr(betas));
  write(dir / (name + "_scalars"), Stage::kScalars, header, payload.substr(scalars));
  write(dir / (name + "_corrections"), Stage::kCorrections, header, payload.substr(corrections));
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: mps-fuzz-stage-seeds DIR\n");
    return 2;
  }
  const std::filesystem::path dir = argv[1];
  std::filesystem::create_directories(dir);
  const PointSet& coarse = fuzz::coarse_level();
  wire::DetailEncoding quantized{.correction_step = 1e-5, .with_delta_tilde = true};
  wire::DetailEncoding relative = quantized;
  relative.relative_beta = true;
  const wire::DetailEncoding lossless{.lossless = true, .with_delta_tilde = true};
  write_seeds(dir, "mpd2", wire::encode_details(tuples(true), quantized));
  write_seeds(dir, "mpd2_lossless", wire::encode_details(tuples(true), lossless));
  write_seeds(dir, "mpd3_nearest", wire::encode_details(tuples(false), quantized, nullptr, &coarse));
  write_seeds(dir, "mpd3_relative", wire::encode_details(tuples(false), relative, nullptr, &coarse));
  write_seeds(dir, "mpd3_lossless", wire::encode_details(tuples(false), lossless, nullptr, &coarse));
  return 0;
}
