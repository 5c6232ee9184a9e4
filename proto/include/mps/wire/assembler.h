#pragma once
// Client side of StreamLevels: reassembles each level's chunks, decodes the Draco payloads and,
// in details mode, synthesizes the finer levels locally with mps_core, exactly as the server
// would; applies the deltas of a followed stream that accepts them to the levels it keeps.
// Plain code without a network, so tests can feed it messages directly.

#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "mps/hierarchy.h"
#include "mps/v1/mps.pb.h"

namespace mps::wire {

struct ReceivedLevel {
  std::uint64_t version = 0;
  int level = 0;
  PointSet points;
  v1::LevelEncoding encoding = v1::LEVEL_ENCODING_UNSPECIFIED;
  std::size_t payload_bytes = 0;   ///< bytes of this level's payload on the wire
  double ready_ms = 0;             ///< server: level ready, since its part of the stream began
  double server_synthesis_ms = 0;  ///< server: time synthesizing it for this stream
  double client_synthesis_ms = 0;  ///< client: time synthesizing it from details
  /// Non-zero: the level came as a delta against that version (the points are the whole level,
  /// the delta applied); delta_points changed.
  std::uint64_t delta_base_version = 0;
  std::size_t delta_points = 0;
};

/// The points of `points` inside `region` with margin 0, in their order: what a client keeps of
/// the target level of a details region stream (StreamHeader.details_region).
PointSet inside_region(const PointSet& points, const v1::StreamRegion& region);

/// Level `level` as a details-mode client synthesizes it from level - 1 as it holds it (`coarse`)
/// and the level's decoded tuples: `synthesis` carries the stream's MLS options, scaling and normal
/// k, `options` its variant and band factors (StreamHeader.synthesis through from_proto). The
/// server replays it to know what the client holds.
PointSet synthesize_received_level(const Hierarchy& synthesis, const SynthesisOptions& options,
                                   int level, PointSet coarse, DetailLevel details);

class StreamAssembler {
 public:
  /// Feeds the next message of a stream. Returns the level this message completed, if any.
  /// Throws InvalidInput on a message out of order, a level of a different version than its
  /// header, a payload that does not decode, or a delta against a version of the level other
  /// than the one held. Levels are kept (for the deltas to come) while the headers say deltas.
  std::optional<ReceivedLevel> add(const v1::StreamLevelsResponse& message);

  /// The header of the version being received (default before the first one).
  const v1::StreamHeader& header() const { return header_; }
  std::uint64_t version() const { return version_; }
  /// Payload bytes received so far (chunks' data only).
  std::size_t payload_bytes() const { return payload_bytes_; }

 private:
  // add's steps: a header starts a version; chunks gather into a level's payload (true once it
  // is whole); the payload decodes into the level's points (a delta, points, or details
  // synthesized on the level before); the level is kept for what comes next.
  void start_version(const v1::StreamLevelsResponse& message);
  bool append_chunk(const v1::LevelChunk& chunk);
  ReceivedLevel decode_level(const v1::LevelChunk& chunk);
  void apply_delta(const v1::LevelChunk& chunk, ReceivedLevel& out);
  void synthesize_details(ReceivedLevel& out);
  void keep_level(const ReceivedLevel& out);

  v1::StreamHeader header_;
  std::uint64_t version_ = 0;
  bool have_header_ = false;
  Hierarchy synthesis_hierarchy_;  // MLS parameters, scaling and normal k of the stream
  SynthesisOptions synthesis_;
  PointAttributes attributes_;     // the channels the header lists (no values)
  int last_level_ = -1;            // last completed level of this version
  PointSet last_points_;           // its points (the coarse level of the next details)
  int pending_level_ = -1;
  std::uint32_t pending_chunks_ = 0;
  std::string pending_;
  std::uint64_t pending_attribute_bytes_ = 0;  // the level's LevelChunk.attribute_bytes
  std::size_t payload_bytes_ = 0;
  // With deltas: every level as last received, and the version it belongs to (0: none).
  std::vector<PointSet> held_;
  std::vector<std::uint64_t> held_version_;
};

}  // namespace mps::wire
