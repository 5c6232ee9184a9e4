#pragma once
// An upload written to the store as it arrives (issue 29): a PLY payload (binary or ascii, with
// or without attributes) decoded message by message (ply_stream.h), its points checked as core's
// reader and decode_upload check them and written in chunks through the registry's
// PendingUpload. It holds one chunk and one message at a time, whatever the model's size; the
// hierarchy exists only once Registry::commit_upload has committed it, and a stream dropped
// before then leaves nothing. What is stored, and each refusal with its message, is what the
// whole payload read by read_point_set would give (upload_stream_checks.h says in which order).

#include <cstddef>
#include <functional>
#include <memory>
#include <string_view>

#include "ply_stream.h"
#include "registry.h"
#include "upload_stream_checks.h"

namespace mps::server {

class StoredUpload {
 public:
  /// RESOURCE_EXHAUSTED at once when the header declares more vertices than max_upload_points.
  /// `cancelled` (the call's) ends a hold armed at upload.chunk_stored.
  StoredUpload(PendingUpload pending, PlyLayout layout, const Limits& limits,
               std::function<bool()> cancelled);

  /// Bytes of the payload's body, in order (the header is `layout`'s).
  void feed(std::string_view bytes) { stream_->feed(bytes); }
  /// The payload ended: INVALID_ARGUMENT as the whole payload's reading would refuse it (a
  /// truncated one, a bad value, fewer than 16 points); the last chunk is written.
  void finish();
  /// What the stream read, once finished.
  const InputSummary& summary() const { return summary_; }
  PendingUpload take_pending() { return std::move(pending_); }

  /// Points in a chunk of `layout`: Limits::upload_chunk_points, fewer for a vertex of many
  /// attributes (a chunk's values stay within kMostChunkBytes) or a header that declares fewer.
  static std::size_t chunk_points(const PlyLayout& layout, const Limits& limits);
  /// What one holds of the memory budget at most beside its message: a chunk's values (as
  /// doubles), their lossless encoding and the sealed record (about 4 times the values), and a
  /// value carried between messages (carried_bytes(), counted apart).
  static std::size_t held_bytes(const PlyLayout& layout, const Limits& limits);
  /// Bytes of a value cut by the end of a message (an ascii number may be long).
  std::size_t carried_bytes() const { return stream_->carried_bytes(); }

  static constexpr std::size_t kMostChunkBytes = std::size_t(16) << 20;

 private:
  void store(PointSet& chunk);

  PendingUpload pending_;
  std::function<bool()> cancelled_;
  InputSummary summary_;
  UploadChecks checks_;
  std::unique_ptr<PlyStream> stream_;
};

}  // namespace mps::server
