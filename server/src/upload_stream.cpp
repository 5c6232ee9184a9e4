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
    : pending_(std::move(pending)), cancelled_(std::move(cancelled)) {
  // decode_upload's refusal, before any of the points is read.
  if (layout.vertex_count() > limits.max_upload_points) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the upload has " + std::to_string(layout.vertex_count()) +
                           " points; the server's limit is " +
                           std::to_string(limits.max_upload_points),
                       limit_info("max-upload-points", limits.max_upload_points));
  }
  summary_.has_normals = layout.has_normals();
  stream_ = std::make_unique<PlyStream>(std::move(layout), limits.upload_chunk_points,
                                        [this](PointSet& chunk) { store(chunk); });
}

std::size_t StoredUpload::held_bytes(const Limits& limits) {
  const std::size_t chunk = limits.upload_chunk_points * 2 * sizeof(Vec3);
  return 5 * chunk + limits.max_message_bytes;
}

// Core's reader's checks (finish_read), with the point's index in the whole payload.
void StoredUpload::store(PointSet& chunk) {
  const std::uint64_t first = summary_.points;
  for (std::size_t i = 0; i < chunk.size(); ++i) {
    if (!chunk.positions[i].allFinite()) {
      throw InvalidInput("PLY: point " + std::to_string(first + i) +
                         " has a non-finite coordinate (NaN or Inf)");
    }
  }
  for (std::size_t i = 0; i < chunk.normals.size(); ++i) {
    Vec3& n = chunk.normals[i];
    if (!n.allFinite()) {
      throw InvalidInput("PLY: normal " + std::to_string(first + i) +
                         " has a non-finite component (NaN or Inf)");
    }
    const Scalar length = n.norm();
    if (!(length > 0)) {
      throw InvalidInput("PLY: normal " + std::to_string(first + i) + " has zero length");
    }
    n /= length;
  }
  const BoundingBox box = bounding_box(chunk.positions);
  if (first == 0) {
    summary_.box = box;
  } else {
    summary_.box.min = summary_.box.min.cwiseMin(box.min);
    summary_.box.max = summary_.box.max.cwiseMax(box.max);
  }
  summary_.points += chunk.size();
  pending_.writer->append(chunk);
  // A test's moment with some of the input stored and the upload not yet committed.
  fault::hit("upload.chunk_stored", cancelled_);
}

void StoredUpload::finish() {
  stream_->finish();
  if (summary_.points < 16) {
    throw InvalidInput("uploaded point set has " + std::to_string(summary_.points) +
                       " points; at least 16 are needed");
  }
}

}  // namespace mps::server
