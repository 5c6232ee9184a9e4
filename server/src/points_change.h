#pragma once
// AddPoints and ErasePoints (issue 27): a new version of an analysed hierarchy whose finest level
// is the current one plus a scan's points, or minus the points inside a region, analysed again
// into levels with the hierarchy's analysis parameters and installed as any analysis is (writer
// lock, the store's analysis claim, memory reservations, durable before the answer).
//
// The first, simplest form: the whole new point set is analysed again (tiled as the hierarchy was
// tiled). The new version keeps its finest level exactly as the change made it (its state holds
// every level, as an edit of the finest level does), so that any series of adds and erases keeps
// the finest level exactly the union of what was added minus what was erased, bit for bit.

#include <cstdint>
#include <functional>
#include <optional>
#include <string>

#include "mps/points_change.h"
#include "mps/v1/mps.pb.h"
#include "registry.h"

namespace mps::server {

/// The analysis parameters a change re-analyses with: the hierarchy's MLS k and detail scaling,
/// the version's synthesis variant and the tile size its analysis ran with (`stats`, when known;
/// else the server's default). The depth is automatic: a change may add or remove levels.
v1::AnalysisOptions reanalysis_options(const Model& model,
                                       const std::optional<AnalysisStats>& stats,
                                       std::uint64_t default_tile_points);

/// One change: how it makes the new finest level from the current one.
struct PointsChange {
  std::string id;
  std::uint64_t expected_version = 0;  ///< 0: no check (ABORTED on a mismatch otherwise)
  std::string what;                    ///< "an add to 'h1'", for messages and reservations
  /// The new finest level from `finest`; sets the counts of `out` (added, removed, outside).
  std::function<PointSet(const PointSet& finest, v1::PointsChangeResponse* out)> make;
  /// Polled through the analysis: true stops it with mps::Cancelled (nothing installed).
  std::function<bool()> cancelled;
};

/// Applies `change` to the current version of its hierarchy and installs the result; fills
/// `out` (id, version, counts, finest_points, duration, analysis). FAILED_PRECONDITION before
/// analysis, or when fewer points than an analysis needs would remain; ABORTED for a stale
/// expected_version; a change that adds and removes nothing answers the current version.
void apply_points_change(Registry& registry, const PointsChange& change,
                         v1::PointsChangeResponse* out);

/// The ErasePoints request's region: INVALID_ARGUMENT (mps::InvalidInput) for a missing one,
/// a missing corner or centre, or one check_erase_region refuses.
EraseRegion erase_region_of(const v1::ErasePointsRequest& request);

/// The fewest points a change may leave (what an analysis needs: 16, and the MLS k).
std::size_t fewest_points_after_change(const Model& model);

}  // namespace mps::server
