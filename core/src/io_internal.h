#pragma once
// Format readers behind read_point_set(bytes, format). Internal to mps_core: every function takes
// untrusted bytes and throws InvalidInput with a message naming the format and the problem.

#include <string>
#include <string_view>

#include "mps/point_set.h"

namespace mps::io_detail {

PointSet read_ply(std::string_view bytes);
PointSet read_obj(std::string_view bytes);
PointSet read_off(std::string_view bytes);
PointSet read_xyz(std::string_view bytes);

/// Checks what every reader promises: finite coordinates, finite non-zero normals (then
/// normalized). `format` prefixes the messages.
void finish_read(PointSet& points, const char* format);

}  // namespace mps::io_detail
