// Fuzz entry point for each stage of the detail decoder on its own (proto/src/detail_stages.h),
// so that the fuzzer need not get every stage before one right to reach it. The first byte picks
// the stage; the rest is a detail payload's header followed by that stage's bytes (the seeds in
// fuzz/corpus_stages are real payloads cut so, by fuzz/make_stage_seeds.cpp). The header is read
// first, against the fixed coarser level of detail_fuzz.h; a stage that needs the triangles
// (relative betas, the corrections' frames) gets a fixed, valid set of them. A stage may only
// return or throw mps::InvalidInput: a crash, a hang, a sanitizer report or another exception is
// a bug.

#include <cstddef>
#include <cstdint>
#include <string_view>
#include <vector>

#include "detail_fuzz.h"
#include "detail_stages.h"
#include "mps/error.h"

namespace {

namespace stages = mps::wire::detail_stages;
using mps::Index;

/// Valid triangles over the coarser level for `points` tuples (a stage's own input is its bytes).
std::vector<std::array<Index, 3>> stand_in_triangles(std::size_t points, std::size_t coarse) {
  std::vector<std::array<Index, 3>> out(points);
  for (std::size_t i = 0; i < points; ++i) {
    out[i] = {Index(i % coarse), Index((i + 1) % coarse), Index((i + 40) % coarse)};
  }
  return out;
}

void run_stage(mps::fuzz::Stage stage, std::string_view bytes) {
  const mps::PointSet& coarse = mps::fuzz::coarse_level();
  const std::size_t n = coarse.size();
  draco::DecoderBuffer in;
  in.Init(bytes.data(), bytes.size());
  in.set_bitstream_version(draco::kDracoPointCloudBitstreamVersion);
  const stages::DetailHeader h = stages::read_header(bytes, in, n, &coarse);
  mps::DetailLevel out;
  switch (stage) {
    case mps::fuzz::Stage::kHeader: break;
    case mps::fuzz::Stage::kGroupedT0: stages::read_grouped_t0(in, h, n); break;
    case mps::fuzz::Stage::kTriangles: {
      const std::vector<Index> t0 =
          h.grouped ? stages::read_grouped_t0(in, h, n) : std::vector<Index>{};
      const stages::TriangleSymbols symbols = stages::read_triangle_symbols(in, h, [](int) {});
      stages::decode_triangles(symbols, t0, h, n, &coarse);
      break;
    }
    case mps::fuzz::Stage::kScalars:
      stages::read_scalars(in, h.points, h.lossless(), h.delta_step, "delta");
      break;
    case mps::fuzz::Stage::kBetas: {
      out.triangles = stand_in_triangles(h.points, n);
      mps::wire::DetailFieldBytes sizes;
      stages::read_betas(in, h, &coarse, out, [](std::size_t&) {}, sizes);
      break;
    }
    case mps::fuzz::Stage::kCorrections:
      out.triangles = stand_in_triangles(h.points, n);
      stages::read_corrections(in, h, &coarse, out);
      break;
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size == 0) return 0;
  const auto stage = static_cast<mps::fuzz::Stage>(data[0] % mps::fuzz::kStages);
  try {
    run_stage(stage, std::string_view(reinterpret_cast<const char*>(data) + 1, size - 1));
  } catch (const mps::InvalidInput&) {
    // The expected answer to a malformed input.
  }
  return 0;
}
