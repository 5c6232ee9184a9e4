#include "upload_stream.h"

#include <algorithm>
#include <string>
#include <utility>

#include "fault_points.h"
#include "logic.h"
#include "mps/error.h"

namespace mps::server {

StoredUpload::StoredUpload(PendingUpload pending, PlyLayout layout, const Limits& limits,
                           std::function<bool()> cancelled)
    : pending_(std::move(pending)),
      cancelled_(std::move(cancelled)),
      checks_(layout.channels.size()) {
  // decode_upload's refusal, before any of the points is read.
  if (layout.vertex_count() > limits.max_upload_points) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the upload has " + std::to_string(layout.vertex_count()) +
                           " points; the server's limit is " +
                           std::to_string(limits.max_upload_points),
                       limit_info("max-upload-points", limits.max_upload_points));
  }
  summary_.has_normals = layout.has_normals();
  summary_.attributes = attribute_layout(layout.channels);
  const std::size_t points = chunk_points(layout, limits);
  stream_ = std::make_unique<PlyStream>(std::move(layout), points,
                                        [this](PointSet& chunk) { store(chunk); });
}

std::size_t StoredUpload::chunk_points(const PlyLayout& layout, const Limits& limits) {
  // No more than the header declares: a small upload holds (and reserves) what it is.
  const std::size_t point = layout.values_per_point() * sizeof(double);
  const std::size_t most = std::min<std::uint64_t>(
      limits.upload_chunk_points, std::max<std::uint64_t>(layout.vertex_count(), 1));
  return std::clamp<std::size_t>(kMostChunkBytes / point, 1, most);
}

std::size_t StoredUpload::held_bytes(const PlyLayout& layout, const Limits& limits) {
  // A chunk of positions and normals (48 bytes a point) was measured at 4.6 times its bytes at
  // its peak (service.cpp's store_write_bytes); attributes are doubles too.
  const std::size_t chunk =
      chunk_points(layout, limits) * std::max<std::size_t>(6, layout.values_per_point()) *
      sizeof(double);
  return 5 * chunk + limits.max_message_bytes;
}

// Checked as the whole payload would be (upload_stream_checks.h), then written, until a point is
// refused: the upload then fails at its end, and what is written goes with it.
void StoredUpload::store(PointSet& chunk) {
  const std::uint64_t first = summary_.points;
  checks_.check(chunk, first);
  summary_.points += chunk.size();
  if (checks_.failed()) return;
  const BoundingBox box = bounding_box(chunk.positions);
  if (first == 0) {
    summary_.box = box;
  } else {
    summary_.box.min = summary_.box.min.cwiseMin(box.min);
    summary_.box.max = summary_.box.max.cwiseMax(box.max);
  }
  pending_.writer->append(chunk);
  // A test's moment with some of the input stored and the upload not yet committed.
  fault::hit("upload.chunk_stored", cancelled_);
}

void StoredUpload::finish() {
  stream_->finish();
  checks_.finish(summary_.points);
}

}  // namespace mps::server
