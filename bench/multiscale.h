#pragma once
// The multiscale point-set representation that the paper compares against (Pauly, Kobbelt,
// Gross, "Point-based multiscale surface representation", ACM TOG 2006), as the paper describes
// it in Sections 2.2 and 4.1, built from the same pieces as our analysis so that Table 2 compares
// representations, not implementations:
//   - every level keeps all N points, and every MLS uses the same fixed k;
//   - smoothing Phi: level l-1 is the MLS projection of level l onto the surface of Lambda^j(P^l),
//     j = L - l + 1, i.e. an increasingly downsampled set (factor ~3^j: the kernel widens);
//     Lambda is our clustering with the same options, the projection our MlsSurface;
//   - details are scalar normal displacements: level l point i = q_i + d_i n(q_i), where q_i is
//     the projection of level l-1's point i onto the MLS surface of level l-1.
// Analysis encodes the details coarse to fine against the *reconstructed* coarser level (closed
// loop), so synthesis reproduces exactly what analysis computed; what it cannot reproduce is the
// tangential part of p - q, which a scalar displacement drops (reported as its fidelity).
// Normals of a synthesized level are n(q) of the coarser surface: cheaper than our covariance
// normals, so the baseline is if anything favoured.

#include <cstddef>
#include <vector>

#include "mps/clustering.h"
#include "mps/mls.h"
#include "mps/point_set.h"
#include "mps/stats.h"

namespace mps::bench {

struct MultiscaleOptions {
  /// Levels, input included (same count as our hierarchy).
  int levels = 6;
  /// Lambda, applied j times for the smoothing of level l-1 (same options as our coarsening).
  ClusteringOptions clustering;
  /// Phi: projection onto the MLS of the downsampled set (same k as our smoothing).
  MlsOptions smoothing{.k = 16};
  /// S_{P^l} of the detail encoding and of synthesis (same k as our detail MLS).
  MlsOptions mls;
  /// Worker threads; 0 leaves OpenMP's default (every core).
  int threads = 0;
};

struct MultiscaleRepresentation {
  PointSet base;  ///< level 0: N points with normals
  /// displacements[l] builds level l from level l-1 (N floats); displacements[0] is empty.
  std::vector<std::vector<float>> displacements;

  int level_count() const { return static_cast<int>(displacements.size()); }
  /// Level 0 as float32 positions and normals plus every displacement.
  std::size_t bytes() const;
  /// Level 0's points plus every displacement.
  std::size_t elements() const;
};

struct MultiscaleAnalysis {
  MultiscaleRepresentation representation;
  /// The finest level as synthesis will reproduce it (closed-loop encoding).
  PointSet reconstructed;
  /// Points of the downsampled set that smoothed each level (index = level, 0 coarsest; the
  /// finest has none).
  std::vector<std::size_t> smoothing_set_points;
  std::vector<StageTime> stages;
  double total_seconds = 0;
};

/// Analyses `input` (which must have normals) into options.levels levels.
MultiscaleAnalysis analyze_multiscale(const PointSet& input, const MultiscaleOptions& options);

/// Synthesizes every level from level 0 and returns the finest.
PointSet synthesize_multiscale(const MultiscaleRepresentation& representation,
                               const MultiscaleOptions& options,
                               std::vector<StageTime>* stages = nullptr);

}  // namespace mps::bench
