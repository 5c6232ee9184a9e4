#pragma once
// What registry.cpp and registry_residency.cpp share of an entry's records (for those two
// files only): its bytes, its summary as the store keeps it, and the error of damaged records.

#include <cstddef>
#include <exception>
#include <string>

#include "logic.h"
#include "registry.h"

namespace mps::server::detail {

/// Bytes a point set holds (positions and normals).
inline std::size_t input_bytes(const PointSet& points) {
  return (points.positions.size() + points.normals.size()) * sizeof(Vec3);
}

// A hierarchy whose stored records a checksum, the database or a decoder refused: it is lost (and
// stays listed, so that it can be deleted); the others are served as before.
inline ServiceError unreadable(const std::string& id, const std::exception& e) {
  std::string why = e.what();
  if (why.rfind("store: ", 0) == 0) why.erase(0, 7);
  return ServiceError(grpc::StatusCode::DATA_LOSS,
                      "hierarchy '" + id + "' cannot be read from the store: " + why,
                      error_info(v1::ErrorInfo::SERVER_ERROR, id));
}

// What List shows of `view` (an entry that holds its input), as the store keeps it: without the
// fields that are not the version's (name and id are columns of their own, the bytes change
// without a new version).
inline v1::HierarchyInfo summary_of(const EntryView& view) {
  v1::HierarchyInfo info;
  fill_info(view, &info, false);
  info.clear_id();
  info.clear_name();
  info.clear_held_bytes();
  info.clear_stored_bytes();
  info.clear_damage();
  return info;
}

}  // namespace mps::server::detail

namespace mps::server {
using detail::input_bytes;
using detail::summary_of;
using detail::unreadable;
}  // namespace mps::server
