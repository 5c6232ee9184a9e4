#include "stream_sender.h"

#include "fault_points.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"

namespace mps::server {

bool StreamSender::send_header(const v1::StreamHeader& header) const {
  v1::StreamLevelsResponse message;
  message.set_id(id_);
  message.set_version(version_);
  *message.mutable_header() = header;
  return emit_(message);
}

bool StreamSender::send_level(const LevelPayload& payload) const {
  const auto chunks = wire::split_chunks(payload.data, chunk_bytes_);
  v1::StreamLevelsResponse out;
  out.set_id(id_);
  out.set_version(version_);
  v1::LevelChunk* chunk = out.mutable_chunk();
  chunk->set_level(std::uint32_t(payload.level));
  chunk->set_encoding(payload.encoding);
  chunk->set_point_count(payload.points);
  chunk->set_chunk_count(std::uint32_t(chunks.size()));
  chunk->set_payload_bytes(payload.data.size());
  chunk->set_has_normals(payload.has_normals);
  chunk->set_delta_base_version(payload.delta_base_version);
  chunk->set_delta_points(payload.delta_points);
  chunk->set_attribute_bytes(payload.attribute_bytes);
  wire::to_proto(payload.ready_ms / 1000, chunk->mutable_ready_after());
  wire::to_proto(payload.synthesis_ms / 1000, chunk->mutable_synthesis_duration());
  for (std::size_t i = 0; i < chunks.size(); ++i) {
    chunk->set_chunk_index(std::uint32_t(i));
    chunk->set_data(chunks[i].data(), chunks[i].size());
    if (!emit_(out)) return false;
  }
  if (fault::any_armed()) {
    fault::hit("stream.sent-level-" + std::to_string(payload.level), cancelled_);
  }
  return true;
}

}  // namespace mps::server
