#pragma once
// The service's logic as plain functions over core types and proto messages: no gRPC server, no
// network, so tests call them directly. The gRPC service class (service.h) only moves messages.

#include <grpcpp/support/status.h>

#include <cstddef>
#include <cstdint>
#include <exception>
#include <functional>
#include <memory>
#include <string>
#include <string_view>

#include "mps/editing.h"
#include "mps/hierarchy.h"
#include "mps/tile_jobs.h"
#include "mps/v1/mps.pb.h"
#include "mps/wire/codec.h"
#include "registry.h"
#include "stream.h"
#include "stream_plan.h"

namespace mps::server {

/// The one mapping from exceptions to gRPC status: ServiceError keeps its code,
/// mps::InvalidInput -> INVALID_ARGUMENT, mps::Cancelled -> CANCELLED, std::bad_alloc ->
/// RESOURCE_EXHAUSTED, anything else -> INTERNAL. Every status carries an ErrorInfo in its
/// details (error_status).
grpc::Status to_status(std::exception_ptr error);

/// An error status whose details are a serialized v1::RpcStatus (google.rpc.Status) holding
/// `info`; a REASON_UNSPECIFIED info gets the usual reason of `code`.
grpc::Status error_status(grpc::StatusCode code, const std::string& message,
                          v1::ErrorInfo info = {});

/// Decodes an uploaded payload and checks it: RESOURCE_EXHAUSTED over the point limit,
/// INVALID_ARGUMENT for a malformed payload, NaN/Inf, or fewer than 16 points.
PointSet decode_upload(std::string_view bytes, v1::PayloadFormat format, const Limits& limits);

/// Bytes an analysis of `input` will hold (for the memory budget): every level's points plus the
/// structure, about 1.5x the input's points, and the Model's kd-trees (Model::index_bytes).
std::size_t estimated_model_bytes(const PointSet& input);

/// Working memory an analysis of `input` needs beside its result (for the memory budget): kd-trees,
/// normals, clusters and every level's scratch. Measured: 452 MiB peak for the 1.1M points of
/// happy-1m, input and result included; 400 bytes per point covers it. Plus 2 MiB per analysis
/// for its threads, which matters below ~5,000 points.
/// `tile_threads` tiles of `tile_points` analysed at once (Limits::tile_threads) hold a working
/// set each.
std::size_t estimated_analysis_bytes(const PointSet& input, std::size_t tile_points = 0,
                                     int tile_threads = 1);

struct AnalysisOutcome {
  std::shared_ptr<const Model> model;
  AnalysisStats stats;  ///< total_seconds includes building the Model's levels
};
/// Analyses `input` and builds version's Model. Throws InvalidInput, or Cancelled when `progress`
/// returns false.
/// `runner` runs its tile jobs (null: in this process, computing each one).
AnalysisOutcome run_analysis(const PointSet& input, const v1::AnalysisOptions& options,
                             const ProgressCallback& progress = {},
                             std::shared_ptr<TileJobRunner> runner = nullptr);
/// The same with core options, including those the contract does not expose (benchmarks try
/// other clusterings with it).
AnalysisOutcome run_analysis(const PointSet& input, const AnalysisOptions& options,
                             SynthesisVariant variant, const ProgressCallback& progress = {});

/// `level` as an int: INVALID_ARGUMENT (mps::InvalidInput, naming `what` and the model's levels)
/// unless the model has it.
int checked_level(const Model& model, std::int64_t level, const char* what);

/// The box every edit's result is checked against: level 0 as analysed, which no edit changes
/// (the Model's levels carry the edits; the hierarchy it shares does not), so a series of edits
/// cannot walk the model away step by step.
BoundingBox edit_reference(const Model& model);

/// How far an edit may move a model: every point of every level of an edit's result (and of a
/// stream's live band scaling) must lie within this many bounding-box diagonals of the centre of
/// level 0 as analysed, in each coordinate. Far enough for any deformation a user means, near
/// enough that coordinates, their differences and squares stay finite and precise.
inline constexpr double kEditReachDiagonals = 1000;

/// INVALID_ARGUMENT (mps::InvalidInput, naming `what`, the point and the level) unless every
/// position of `points` is finite and within kEditReachDiagonals of `reference`'s centre, and
/// every normal is finite.
void check_edit_extent(const PointSet& points, const BoundingBox& reference, int level,
                       const char* what);

struct EditOutcome {
  /// Null when the edit changes nothing (no point moves, or band factors equal to the committed
  /// ones): it creates no version.
  std::shared_ptr<const Model> model;
  /// Points of the edited level whose position changed (0 for band scaling).
  std::size_t points_moved = 0;
  /// An attribute edit (issue 26): selected points whose values changed.
  std::size_t attribute_points_changed = 0;
  /// The model's finer levels are deferred (Model::deformed_deferred): someone must run
  /// model->finish(), on a thread of its own.
  bool deferred = false;
};
/// The Model after one edit of `model`. INVALID_ARGUMENT for a bad level, transform or index, or
/// an edited level that check_edit_extent refuses; `model` is never changed. A deformation
/// without request.wait_for_levels() is deferred: its finer levels are checked as they are made,
/// and one that check_edit_extent refuses answers its readers INVALID_ARGUMENT (see EditRequest
/// in mps.proto); otherwise every level is made and checked here.
/// What the caller of an edit controls of its work.
struct EditControl {
  /// Polled between the levels a band scaling synthesizes: true (the caller has gone, its
  /// deadline passed, the server shuts down) stops the work with mps::Cancelled.
  std::function<bool()> cancelled;
  /// Called after each level a band scaling synthesizes, before `cancelled` is polled (tests
  /// pause a scale mid-way here).
  std::function<void(int level)> level_made;
};
EditOutcome apply_edit(const Model& model, const v1::EditRequest& request,
                       const EditControl& control = {});

/// INVALID_ARGUMENT (mps::InvalidInput, naming `what`, the band and the factors it allows) when a
/// band factor surely takes points out of the edit reach (kEditReachDiagonals), before anything
/// is synthesized: a point moves f times its detail from the coarser surface, so a factor f whose
/// |f| times the band's largest detail exceeds 4 reaches cannot keep it (band factors of 1e300
/// ran for 17 minutes on happy-1m). Factors that pass are still checked level by level as they
/// are made (check_edit_extent).
void check_band_reach(const Model& model, const std::vector<Scalar>& factors, const char* what);

/// One page of List: at most page_size (0: 100, capped at 1000) of `views` (in creation order)
/// after the one the token names, and no more than fit `max_bytes` (the message limit; at least
/// one). INVALID_ARGUMENT for a negative size or a token not issued here.
void list_page(const std::vector<EntryView>& views, const v1::ListRequest& request,
               v1::ListResponse* response, std::size_t max_bytes = SIZE_MAX);

/// Fills Info's message from a registry view.
void fill_info(const EntryView& view, v1::HierarchyInfo* out, bool with_analysis = true);

/// One level of a model as a PLY file.
std::string export_level(const Model& model, int level, bool ascii, bool double_precision);

/// Memory an ExportLevel call holds (for the memory budget): the PLY of `level` (0 for a level
/// the model lacks, which export_level refuses) and the copies of one chunk in its message and in
/// gRPC's send buffer.
std::size_t estimated_export_bytes(const Model& model, std::int64_t level, bool ascii);

}  // namespace mps::server
