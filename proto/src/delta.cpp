#include "mps/wire/delta.h"

#include <cstring>
#include <string>

#include "mps/error.h"

namespace mps::wire {
namespace {

bool same_bits(const Vec3& a, const Vec3& b) {
  return std::memcmp(a.data(), b.data(), sizeof(Vec3)) == 0;
}


// Channel `name` of `points`, as a delta needs it: InvalidInput if it is missing or short.
const PointAttribute& channel_of(const PointSet& points, const std::string& name) {
  const PointAttribute* a = find_attribute(points.attributes, name);
  if (a == nullptr || a->point_count() != points.size()) {
    throw InvalidInput("point_delta: the level has no attribute channel '" + name + "'");
  }
  return *a;
}

bool same_values(const PointAttribute& a, const PointAttribute& b, std::size_t i) {
  const std::size_t m = std::size_t(a.components);
  return std::memcmp(a.values.data() + i * m, b.values.data() + i * m, m * sizeof(double)) == 0;
}

}  // namespace

PointDelta point_delta(const PointSet& before, const PointSet& after, bool with_normals,
                       const std::vector<std::string>& attributes) {
  if (attributes.empty()) return point_delta(before, after, with_normals);
  if (before.size() != after.size()) return point_delta(before, after, with_normals);  // throws
  std::vector<const PointAttribute*> old_channels, new_channels;
  for (const std::string& name : attributes) {
    old_channels.push_back(&channel_of(before, name));
    new_channels.push_back(&channel_of(after, name));
    if (old_channels.back()->type != new_channels.back()->type ||
        old_channels.back()->components != new_channels.back()->components) {
      throw InvalidInput("point_delta: channel '" + name + "' differs in type between versions");
    }
  }
  // The points whose position or normal moved, then those whose values alone changed.
  const PointDelta moved = point_delta(before, after, with_normals);
  std::vector<std::uint8_t> listed(after.size(), 0);
  for (const Index i : moved.indices) listed[i] = 1;
  for (std::size_t i = 0; i < after.size(); ++i) {
    for (std::size_t k = 0; k < attributes.size() && !listed[i]; ++k) {
      if (!same_values(*old_channels[k], *new_channels[k], i)) listed[i] = 1;
    }
  }
  const bool normals = with_normals && after.has_normals();
  PointDelta out;
  for (const PointAttribute* a : new_channels) {
    out.points.attributes.push_back({a->name, a->type, a->components, {}});
  }
  for (std::size_t i = 0; i < after.size(); ++i) {
    if (!listed[i]) continue;
    out.indices.push_back(Index(i));
    out.points.positions.push_back(after.positions[i]);
    if (normals) out.points.normals.push_back(after.normals[i]);
    for (std::size_t k = 0; k < new_channels.size(); ++k) {
      const std::size_t m = std::size_t(new_channels[k]->components);
      const auto from = new_channels[k]->values.begin() + std::ptrdiff_t(i * m);
      out.points.attributes[k].values.insert(out.points.attributes[k].values.end(), from,
                                             from + std::ptrdiff_t(m));
    }
  }
  return out;
}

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
  // Channels (issue 26): each must be one of the level's, of its type and components.
  std::vector<PointAttribute*> targets;
  for (const PointAttribute& given : delta.points.attributes) {
    PointAttribute* target = nullptr;
    for (PointAttribute& a : level.attributes) target = a.name == given.name ? &a : target;
    if (target == nullptr || target->type != given.type ||
        target->components != given.components || target->point_count() != level.size() ||
        given.values.size() != n * std::size_t(given.components)) {
      throw InvalidInput("delta: attribute channel '" + given.name.substr(0, 64) +
                         "' does not fit the level");
    }
    targets.push_back(target);
  }
  for (std::size_t j = 0; j < n; ++j) {
    level.positions[delta.indices[j]] = delta.points.positions[j];
    if (delta.points.has_normals()) level.normals[delta.indices[j]] = delta.points.normals[j];
    for (std::size_t k = 0; k < targets.size(); ++k) {
      const std::size_t m = std::size_t(targets[k]->components);
      std::memcpy(targets[k]->values.data() + std::size_t(delta.indices[j]) * m,
                  delta.points.attributes[k].values.data() + j * m, m * sizeof(double));
    }
  }
}

}  // namespace mps::wire
