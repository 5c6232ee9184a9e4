#pragma once
// The two kinds of tile job (mps/tile_jobs.h) and their bytes. Internal to mps_core: the tiled
// analysis (tiled_analysis.cpp) makes the jobs and reads the outputs; run_tile_job decodes,
// computes and encodes. The bytes are this build's memory images of the values (little-endian
// doubles and floats), led by a version tag: replicas that share jobs run the same build.

#include <cstdint>
#include <span>
#include <vector>

#include "mps/details.h"
#include "mps/levels.h"
#include "mps/mls.h"
#include "mps/point_set.h"

namespace mps::detail {

/// A tile's coarsening: its context (the tile's points and the halo, in the level's order) and
/// which of them are the tile's own.
struct CoarsenJob {
  CoarseningOptions options;
  PointSet context;
  std::vector<std::uint8_t> own;  ///< 1 for each context point of the tile
};

/// The centroids of the context's coarsening whose nearest cluster member is one of the tile's
/// points, with their cluster means of the attributes.
struct CoarsenOutput {
  PointSet kept;
  std::uint64_t made = 0;     ///< centroids of the whole context
  std::uint64_t failing = 0;  ///< of those, clusters still failing after refinement
};

/// A tile's details: its points over the coarser level inside `box` (in the level's order),
/// and over that level as fast synthesis rebuilds it where that differs (levels below the
/// first).
struct DetailsJob {
  MlsOptions mls;
  DetailOptions options;
  BoundingBox box;
  PointSet coarse;
  bool separate_fast = false;
  PointSet fast_coarse;
  std::vector<Vec3> fine;
};

/// The extraction of every point of the job (triangles index the job's coarse points) and how
/// far each one's synthesis read.
struct DetailsOutput {
  DetailExtraction extraction;
  std::vector<float> reach;
};

std::vector<std::uint8_t> encode(const CoarsenJob& job);
std::vector<std::uint8_t> encode(const CoarsenOutput& output);
std::vector<std::uint8_t> encode(const DetailsJob& job);
std::vector<std::uint8_t> encode(const DetailsOutput& output);

CoarsenJob decode_coarsen_job(std::span<const std::uint8_t> bytes);
CoarsenOutput decode_coarsen_output(std::span<const std::uint8_t> bytes);
DetailsJob decode_details_job(std::span<const std::uint8_t> bytes);
DetailsOutput decode_details_output(std::span<const std::uint8_t> bytes);

CoarsenOutput run(const CoarsenJob& job);
DetailsOutput run(const DetailsJob& job);

}  // namespace mps::detail
