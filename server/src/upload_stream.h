#pragma once
// An upload written to the store as it arrives (issue 29): a binary PLY payload decoded message
// by message (ply_stream.h), its points checked as core's reader checks them and written in
// chunks of Limits::upload_chunk_points through the registry's PendingUpload. It holds one chunk
// and one message at a time, whatever the model's size; the hierarchy exists only once
// Registry::commit_upload has committed it, and a stream dropped before then leaves nothing.

#include <cstddef>
#include <functional>
#include <memory>
#include <string_view>

#include "ply_stream.h"
#include "registry.h"

namespace mps::server {

class StoredUpload {
 public:
  /// RESOURCE_EXHAUSTED at once when the header declares more vertices than max_upload_points.
  /// `cancelled` (the call's) ends a hold armed at upload.chunk_stored.
  StoredUpload(PendingUpload pending, PlyLayout layout, const Limits& limits,
               std::function<bool()> cancelled);

  /// Bytes of the payload's body, in order (the header is `layout`'s).
  void feed(std::string_view bytes) { stream_->feed(bytes); }
  /// The payload ended: INVALID_ARGUMENT for a truncated one or fewer than 16 points; the last
  /// chunk is written.
  void finish();
  /// What the stream read, once finished.
  const InputSummary& summary() const { return summary_; }
  PendingUpload take_pending() { return std::move(pending_); }

  /// What one holds of the memory budget at most beside its message: the chunk's points (as
  /// doubles), their lossless encoding and the sealed record (about 4 times the points), and an
  /// instance carried between messages (at most a message).
  static std::size_t held_bytes(const Limits& limits);

 private:
  void store(PointSet& chunk);

  PendingUpload pending_;
  std::function<bool()> cancelled_;
  InputSummary summary_;
  std::unique_ptr<PlyStream> stream_;
};

}  // namespace mps::server
