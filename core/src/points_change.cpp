#include "mps/points_change.h"

#include <cmath>

#include "mps/attributes.h"
#include "mps/error.h"

namespace mps {
namespace {

bool finite(const Vec3& v) { return v.allFinite(); }

// The channels' layouts as one line, for a refusal.
std::string layout_of(const PointAttributes& attributes) {
  if (attributes.empty()) return "none";
  std::string out;
  for (const PointAttribute& a : attributes) {
    if (!out.empty()) out += ", ";
    out += describe_attribute(a);
  }
  return out;
}

}  // namespace

bool EraseRegion::contains(const Vec3& p) const {
  if (shape == Shape::kSphere) return (p - center).squaredNorm() <= radius * radius;
  return (p.array() >= box.min.array()).all() && (p.array() <= box.max.array()).all();
}

void check_erase_region(const EraseRegion& region, const std::string& what) {
  if (region.shape == EraseRegion::Shape::kSphere) {
    if (!finite(region.center) || !std::isfinite(region.radius)) {
      throw InvalidInput(what + ": the sphere's centre and radius must be finite");
    }
    if (!(region.radius > 0)) throw InvalidInput(what + ": the sphere's radius must be > 0");
    return;
  }
  if (!finite(region.box.min) || !finite(region.box.max)) {
    throw InvalidInput(what + ": the box's corners must be finite");
  }
  for (int axis = 0; axis < 3; ++axis) {
    if (region.box.min[axis] > region.box.max[axis]) {
      throw InvalidInput(what + ": the box's min exceeds its max on axis " +
                         std::string(1, char('x' + axis)));
    }
  }
}

PointSet erase_points(const PointSet& points, const EraseRegion& region, std::size_t* removed) {
  PointSet out;
  out.attributes = attribute_layout(points.attributes);
  const bool normals = points.has_normals();
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (region.contains(points.positions[i])) continue;
    out.positions.push_back(points.positions[i]);
    if (normals) out.normals.push_back(points.normals[i]);
    for (std::size_t c = 0; c < points.attributes.size(); ++c) {
      const PointAttribute& from = points.attributes[c];
      const std::size_t k = std::size_t(from.components);
      out.attributes[c].values.insert(out.attributes[c].values.end(),
                                      from.values.begin() + std::ptrdiff_t(i * k),
                                      from.values.begin() + std::ptrdiff_t((i + 1) * k));
    }
  }
  if (removed != nullptr) *removed = points.size() - out.size();
  return out;
}

void check_same_attributes(const PointSet& model, const PointSet& scan) {
  const PointAttributes& a = model.attributes;
  const PointAttributes& b = scan.attributes;
  bool same = a.size() == b.size();
  for (std::size_t c = 0; same && c < a.size(); ++c) {
    same = a[c].name == b[c].name && a[c].type == b[c].type && a[c].components == b[c].components;
  }
  if (!same) {
    throw InvalidInput("the scan's attributes (" + layout_of(b) +
                       ") differ from the hierarchy's (" + layout_of(a) +
                       "); the hierarchy is unchanged");
  }
}

PointSet add_points(const PointSet& points, const PointSet& scan) {
  check_same_attributes(points, scan);
  PointSet out = points;
  out.positions.insert(out.positions.end(), scan.positions.begin(), scan.positions.end());
  if (points.has_normals() && scan.has_normals()) {
    out.normals.insert(out.normals.end(), scan.normals.begin(), scan.normals.end());
  } else {
    out.normals.clear();
  }
  for (std::size_t c = 0; c < out.attributes.size(); ++c) {
    const std::vector<double>& more = scan.attributes[c].values;
    out.attributes[c].values.insert(out.attributes[c].values.end(), more.begin(), more.end());
  }
  return out;
}

std::size_t points_outside(const PointSet& scan, const BoundingBox& box) {
  EraseRegion inside;
  inside.box = box;
  std::size_t count = 0;
  for (const Vec3& p : scan.positions) count += inside.contains(p) ? 0 : 1;
  return count;
}

}  // namespace mps
