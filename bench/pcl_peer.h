#pragma once
// The peer of issue 15: one PCL MovingLeastSquares pass over the same input, in the same run, so
// that our analysis and synthesis are reported as ratios to it rather than as absolute seconds on
// a shared machine. Built only where CMake finds PCL (libpcl-dev); elsewhere available() is false.

#include <cstddef>

#include "mps/point_set.h"

namespace mps::bench {

struct PclMlsSettings {
  int polynomial_order = 1;
  /// Search radius in units of the mean nearest-neighbour spacing.
  Scalar radius_in_spacings = 3.5;
  int threads = 2;
  /// Normals computed too (our analysis yields them).
  bool compute_normals = true;
};

struct PclMlsRun {
  double seconds = 0;      ///< wall clock of MovingLeastSquares::process (kd-tree build included)
  double cpu_seconds = 0;  ///< process CPU time over the same span
  std::size_t output_points = 0;
};

/// Whether this mps-bench was built with PCL.
bool pcl_available();
/// "PCL 1.13.0", or why there is none.
const char* pcl_version();

/// Mean distance from each point to its nearest other point (our kd-tree, not timed by the peer).
Scalar mean_spacing(const PointSet& points);

/// One MovingLeastSquares pass over `points` (positions only) with search radius `radius`.
/// Throws std::runtime_error when PCL is not available.
PclMlsRun run_pcl_mls(const PointSet& points, Scalar radius, const PclMlsSettings& settings);

}  // namespace mps::bench
