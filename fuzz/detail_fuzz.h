#pragma once
// What the detail-payload fuzzers and their seed maker share: the coarser level payloads are
// decoded against, and the stages fuzz_detail_stages.cpp reaches.

#include "mps/point_set.h"

namespace mps::fuzz {

/// 1,000 points on a wavy 40 x 25 grid (ranks among nearest points, relative betas). The seeds
/// that need it were encoded against it (fuzz/corpus/wire_details_mpd3, fuzz/corpus_stages).
inline const PointSet& coarse_level() {
  static const PointSet level = [] {
    PointSet p;
    for (int y = 0; y < 25; ++y) {
      for (int x = 0; x < 40; ++x) {
        p.positions.emplace_back(0.1 * x, 0.1 * y, 0.02 * ((x * 7 + y * 3) % 5));
      }
    }
    return p;
  }();
  return level;
}

/// The stages fuzz_detail_stages.cpp reaches, by its first byte (modulo kStages): the order of
/// decode_details.
enum class Stage : unsigned char {
  kHeader,       ///< magic, flags, count, steps
  kGroupedT0,    ///< MPD3's group counts
  kTriangles,    ///< the rank streams and the triangles they decode to
  kScalars,      ///< one scalar stream (delta's)
  kBetas,        ///< beta1 and beta2
  kCorrections,  ///< the corrected indices and components
};
constexpr int kStages = 6;

}  // namespace mps::fuzz
