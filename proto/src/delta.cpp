#include "mps/wire/delta.h"

#include <cstring>
#include <string>

#include "mps/error.h"

namespace mps::wire {
namespace {

bool same_bits(const Vec3& a, const Vec3& b) {
  return std::memcmp(a.data(), b.data(), sizeof(Vec3)) == 0;
}

}  // namespace

PointDelta point_delta(const PointSet& before, const PointSet& after, bool with_normals) {
  // Without normals only the positions are compared: a positions-only stream may hold a level
  // whose normals were made (another client asked) against one whose normals were not yet.
  if (before.size() != after.size() ||
      (with_normals && before.has_normals() != after.has_normals())) {
    throw InvalidInput("point_delta: levels of " + std::to_string(before.size()) + " and " +
                       std::to_string(after.size()) + " points, or normals on one side only");
  }
  const bool normals = with_normals && after.has_normals();
  PointDelta out;
  for (std::size_t i = 0; i < after.size(); ++i) {
    if (same_bits(before.positions[i], after.positions[i]) &&
        (!normals || same_bits(before.normals[i], after.normals[i]))) {
      continue;
    }
    out.indices.push_back(Index(i));
    out.points.positions.push_back(after.positions[i]);
    if (normals) out.points.normals.push_back(after.normals[i]);
  }
  return out;
}

void apply_point_delta(PointSet& level, const PointDelta& delta) {
  const std::size_t n = delta.indices.size();
  if (delta.points.size() != n ||
      (delta.points.has_normals() && delta.points.normals.size() != n)) {
    throw InvalidInput("delta: " + std::to_string(n) + " indices for " +
                       std::to_string(delta.points.size()) + " points");
  }
  if (n > 0 && delta.points.has_normals() != level.has_normals()) {
    throw InvalidInput(level.has_normals() ? "delta: no normals for a level that has them"
                                           : "delta: normals for a level without them");
  }
  for (std::size_t j = 0; j < n; ++j) {
    if (delta.indices[j] >= level.size() || (j > 0 && delta.indices[j] <= delta.indices[j - 1])) {
      throw InvalidInput("delta: point index " + std::to_string(delta.indices[j]) +
                         " out of range of the level's " + std::to_string(level.size()) +
                         " points or not ascending");
    }
  }
  for (std::size_t j = 0; j < n; ++j) {
    level.positions[delta.indices[j]] = delta.points.positions[j];
    if (delta.points.has_normals()) level.normals[delta.indices[j]] = delta.points.normals[j];
  }
}

}  // namespace mps::wire
