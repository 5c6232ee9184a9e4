// The gRPC handlers of AddPoints and ErasePoints (issue 27): admission, the scan's arrival (as an
// Upload's), then apply_points_change (points_change.h).

#include <string>
#include <utility>

#include "logic.h"
#include "mps/error.h"
#include "points_change.h"
#include "service.h"
#include "upload_receiver.h"

namespace mps::server {
namespace {

// Runs `body`, mapping whatever it throws to a status (as service.cpp's handlers do).
template <typename Body>
grpc::Status guarded_change(Body&& body) {
  try {
    const grpc::Status status = body();
    if (status.ok() || !status.error_details().empty()) return status;
    return error_status(status.error_code(), status.error_message());
  } catch (...) {
    return to_status(std::current_exception());
  }
}

// Points of `points` as a PointSet's positions and normals hold them.
std::size_t point_bytes(const PointSet& points) {
  return (points.positions.size() + points.normals.size()) * sizeof(Vec3);
}

}  // namespace

grpc::Status MpsService::AddPoints(grpc::ServerContext* context,
                                   grpc::ServerReader<v1::UploadRequest>* reader,
                                   v1::PointsChangeResponse* response) {
  return guarded_change([&] {
    const Caller caller = admit(context, "AddPoints");
    // A scan holds a thread while it arrives, as an upload does, and counts among the uploads.
    const TenantUploads::Slot slot =
        uploads_.acquire(caller.tenant, registry_.limits().max_tenant_uploads);
    ReceivedUpload upload;
    const grpc::Status received = receive_upload(context, reader, registry_, watchdog_,
                                                 caller.tenant, &upload, /*adding=*/true);
    if (!received.ok()) return received;
    const std::string id = upload.header.add_to();
    registry_.check_owner(id, caller.tenant);
    const Limits& limits = registry_.limits();
    upload.held.grow(decode_bytes(upload.payload.size(), limits), upload.what + " being decoded");
    const PointSet scan = decode_upload(upload.payload.view(), upload.header.format(), limits);
    upload.payload = UploadBuffer();
    upload.held.resize(point_bytes(scan));
    PointsChange change;
    change.id = id;
    change.expected_version = upload.header.expected_version();
    change.what = "an add of " + std::to_string(scan.size()) + " points to '" + id + "'";
    change.cancelled = [context] { return context->IsCancelled(); };
    change.make = [&](const PointSet& finest, v1::PointsChangeResponse* out) {
      check_same_attributes(finest, scan);
      out->set_points_added(scan.size());
      out->set_points_outside_model(points_outside(scan, bounding_box(finest.positions)));
      return add_points(finest, scan);
    };
    apply_points_change(registry_, change, response);
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::ErasePoints(grpc::ServerContext* context,
                                     const v1::ErasePointsRequest* request,
                                     v1::PointsChangeResponse* response) {
  return guarded_change([&] {
    admit(context, "ErasePoints", &request->id());
    const EraseRegion region = erase_region_of(*request);
    PointsChange change;
    change.id = request->id();
    change.expected_version = request->expected_version();
    change.what = "the erase of '" + request->id() + "'";
    change.cancelled = [context] { return context->IsCancelled(); };
    change.make = [&](const PointSet& finest, v1::PointsChangeResponse* out) {
      std::size_t removed = 0;
      PointSet kept = erase_points(finest, region, &removed);
      out->set_points_removed(removed);
      return kept;
    };
    apply_points_change(registry_, change, response);
    return grpc::Status::OK;
  });
}

}  // namespace mps::server
