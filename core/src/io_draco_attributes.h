#pragma once
// PointSet::attributes in Draco point clouds (io_draco.cpp): colour as the COLOR attribute, every
// other channel as a GENERIC one. Draco payloads carry no names here (the header check refuses
// metadata), so GENERIC attributes read back as generic0, generic1, ... in attribute order.

#include <draco/point_cloud/point_cloud.h>
#include <draco/point_cloud/point_cloud_builder.h>

#include "mps/point_set.h"

namespace mps::io_detail {

/// Adds one attribute per channel to `builder` (started with points.size() points).
void add_draco_attributes(const PointAttributes& attributes, std::size_t points,
                          draco::PointCloudBuilder& builder);

/// The COLOR attribute (the first one) and every GENERIC attribute of `cloud`. Throws
/// InvalidInput on a component count or data type no channel can hold, or a value that cannot be
/// read.
PointAttributes read_draco_attributes(const draco::PointCloud& cloud);

}  // namespace mps::io_detail
