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
#include "mps/v1/mps.pb.h"
#include "mps/wire/codec.h"
#include "registry.h"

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
std::size_t estimated_analysis_bytes(const PointSet& input);

struct AnalysisOutcome {
  std::shared_ptr<const Model> model;
  AnalysisStats stats;  ///< total_seconds includes building the Model's levels
};
/// Analyses `input` and builds version's Model. Throws InvalidInput, or Cancelled when `progress`
/// returns false.
AnalysisOutcome run_analysis(const PointSet& input, const v1::AnalysisOptions& options,
                             const ProgressCallback& progress = {});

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

/// A validated StreamLevels request against one Model.
struct StreamPlan {
  int start_level = 0;
  int target_level = 0;
  v1::TransferMode mode = v1::TRANSFER_MODE_POINTS;
  /// Levels up to this one go as points; finer ones as details (details mode).
  int last_points_level = 0;
  /// The request's band factors make the levels above the anchor synthesized for this stream.
  bool live = false;
  SynthesisOptions synthesis;  ///< effective: committed factors times requested ones
  /// How the levels sent as points travel (DRACO, RAW_FLOAT64 or RAW_FLOAT32), negotiated from
  /// the request's accepted encodings.
  v1::LevelEncoding points_encoding = v1::LEVEL_ENCODING_DRACO;
  wire::PointEncoding points;  ///< Draco's settings, when points_encoding is DRACO
  /// Quantization.spacing_relative: coarser levels get fewer position bits (points mode).
  bool spacing_relative = false;
  wire::DetailEncoding details;
  /// Details mode, quantized, any_order: each detail level's tuples grouped by t0 (MPD3) and the
  /// client's levels in that order; delta_tilde only where Eq. 15 needs it.
  bool grouped_details = false;
  /// Bits of detail scalars over their range; 0 shares points mode's finest-level error over the
  /// levels (see DetailsBudget in logic.cpp).
  int detail_bits = 0;
  v1::Quantization quantization;  ///< defaults resolved
  std::size_t chunk_bytes = std::size_t(1) << 20;
  /// Later versions of this stream go as deltas against the version it sent last: the request
  /// follows and accepts them, points mode, no live band factors, and an encoding that maps each
  /// number on its own (lossless Draco, RAW_FLOAT64, RAW_FLOAT32; see accept_deltas in mps.proto).
  bool deltas = false;
};
/// `max_message_bytes` is the server's message limit (--max-message-mb): chunks are cut so that a
/// whole message, the chunk with its other fields, fits it.
StreamPlan plan_stream(const Model& model, const v1::StreamLevelsRequest& request,
                       std::size_t max_message_bytes = SIZE_MAX);

/// Room a streamed or exported message takes beside its chunk's data: the id, the version and
/// the chunk's other fields with their tags and lengths (under 200 bytes), rounded up.
inline constexpr std::size_t kChunkFramingBytes = 4096;

/// The most data a chunk of a message may carry: 1 MiB, or less where the message limit less
/// the framing (and the id the message repeats) is smaller.
std::size_t max_chunk_data(std::size_t max_message_bytes, std::size_t id_bytes);

/// What a stream holds beside its levels (for the memory budget): one chunk in its message and
/// one in gRPC's send buffer, and the header.
std::size_t stream_base_bytes(const StreamPlan& plan);

/// Working memory of encoding one level of `points` points for a stream (for the memory budget),
/// held only while the level is encoded: the encoder's copy of the level and its output, and the
/// entropy coder's symbol tables, which grow with 2^bits (points) or 2^detail_bits (details).
std::size_t level_encoding_bytes(const StreamPlan& plan, std::size_t points, bool details);

/// Most detail_bits a stream may ask for: the entropy coder's frequency table takes 16 bytes per
/// symbol of the range (detail_bits 30 cost 8 GiB for one stream).
inline constexpr int kMaxDetailBits = 20;

/// Most position_bits and normal_bits a stream may ask for, and the most the server gives a level
/// itself (details mode's base level). Draco's rANS coder holds a frequency table of every
/// prediction residual's value, about 4 bytes times 2^bits on a sparse level (bits 30 took
/// 4.26 GB for 537 points, measured; 24: 64 MiB, 20: 4 MiB). 20 bits are a millionth of the
/// level's box, finer than any scanner: lossless streams carry the stored doubles.
inline constexpr int kMaxQuantizationBits = 20;

/// Sends one version's part of a stream: header, then each level's chunks, coarse to fine, each
/// level as soon as it is ready. `emit` returns false when the client is gone; `cancelled` is
/// polled between levels. Returns false if stopped early. With a `cache`, the payloads of the
/// snapshot's levels come from it (encoded once per version, level and encoding); levels
/// synthesized for this stream alone (live band factors) are encoded for it. The bytes sent are
/// the same either way.
/// With plan.deltas and a `base` (the version this stream sent last, of the same hierarchy),
/// each level goes as a delta against base's (LevelChunk.delta_base_version), unless more than
/// half of its points changed.
using Emit = std::function<bool(const v1::StreamLevelsResponse&)>;
/// With a `reservation`, the stream's hold on the memory budget follows what it holds: its
/// message buffers (stream_base_bytes), a level's encoding work while it encodes, then the
/// payload it sends (its own, or shared with the cache); RESOURCE_EXHAUSTED when that does not
/// fit.
bool stream_version(const std::string& id, const Snapshot& snapshot, const StreamPlan& plan,
                    const Emit& emit, const std::function<bool()>& cancelled,
                    PayloadCache* cache = nullptr, const Snapshot* base = nullptr,
                    MemoryBudget::Reservation* reservation = nullptr);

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
