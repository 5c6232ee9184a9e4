#pragma once
// The last step of a stream: messages out under flow control. The header, then each level's
// payload cut into chunks of the plan's size; `emit` blocks while the client reads slowly and
// returns false when it is gone.

#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>
#include <string_view>

#include "mps/v1/mps.pb.h"
#include "payload_cache.h"

namespace mps::server {

using Emit = std::function<bool(const v1::StreamLevelsResponse&)>;

/// One level ready to send: its bytes (`data`, held by `owner`) and what the client reads them
/// by.
struct LevelPayload {
  int level = 0;
  v1::LevelEncoding encoding = v1::LEVEL_ENCODING_UNSPECIFIED;
  std::size_t points = 0;
  bool has_normals = false;
  PayloadCache::Payload owner;
  std::string_view data;
  double ready_ms = 0;      ///< since the stream began
  double synthesis_ms = 0;  ///< of a level synthesized for this stream
  /// A delta: the version it applies to (0: the level whole) and the points it carries.
  std::uint64_t delta_base_version = 0;
  std::size_t delta_points = 0;
  /// Issue 26, details mode: bytes at the end of `data` that are the level's attribute residuals.
  std::size_t attribute_bytes = 0;
};

class StreamSender {
 public:
  StreamSender(const std::string& id, std::uint64_t version, std::size_t chunk_bytes,
               const Emit& emit, const std::function<bool()>& cancelled)
      : id_(id), version_(version), chunk_bytes_(chunk_bytes), emit_(emit), cancelled_(cancelled) {}

  bool send_header(const v1::StreamHeader& header) const;
  /// Every chunk of `payload`; false when the client is gone. Hits the fault point
  /// stream.sent-level-<level> after the last chunk.
  bool send_level(const LevelPayload& payload) const;

 private:
  const std::string& id_;
  std::uint64_t version_;
  std::size_t chunk_bytes_;
  const Emit& emit_;
  const std::function<bool()>& cancelled_;
};

}  // namespace mps::server
