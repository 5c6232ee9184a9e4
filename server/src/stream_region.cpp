#include "stream_region.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <cstdio>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <utility>

#include "mps/error.h"

namespace mps::server {
namespace {

bool finite(const Vec3& v) { return v.allFinite(); }

Vec3 vec(const v1::Vector3& v) { return Vec3(v.x(), v.y(), v.z()); }

// Level 0's points that the margin is measured over (see StreamRegion in mps.proto).
constexpr std::size_t kMarginSamples = 64;

// The median, over kMarginSamples points of `base` (evenly by index), of the distance to the k-th
// nearest neighbour in `base`, by brute force: level 0 is the smallest level (2,000 points, or
// 1 % of a large input), and the result is remembered per hierarchy. The median: points on a
// boundary of the scan have far neighbours, and would set a margin several spacings wide.
Scalar sampled_knn_radius(const std::vector<Vec3>& base, std::size_t k) {
  if (base.size() < 2 || k == 0) return 0;
  k = std::min(k, base.size() - 1);
  const std::size_t samples = std::min(kMarginSamples, base.size());
  std::vector<Scalar> d2(base.size());
  std::vector<Scalar> radii;
  for (std::size_t s = 0; s < samples; ++s) {
    const Vec3& p = base[s * base.size() / samples];
    for (std::size_t i = 0; i < base.size(); ++i) d2[i] = (base[i] - p).squaredNorm();
    // Index k: the point itself is at distance 0, index 0.
    std::nth_element(d2.begin(), d2.begin() + std::ptrdiff_t(k), d2.end());
    radii.push_back(d2[k]);
  }
  std::nth_element(radii.begin(), radii.begin() + std::ptrdiff_t(samples / 2), radii.end());
  return std::sqrt(radii[samples / 2]);
}

// Of one hierarchy's level 0: r0 (the median distance to the k-th neighbour, the margins') and
// s0 (to the nearest, the spacings').
struct BaseRadii {
  Scalar knn = 0;
  Scalar nearest = 0;
};

// Each hierarchy's, while it lives: a stream of a repeated region costs no pass over level 0.
BaseRadii base_radii(const std::shared_ptr<const Hierarchy>& hierarchy) {
  static std::mutex mutex;
  static std::map<const Hierarchy*, std::pair<std::weak_ptr<const Hierarchy>, BaseRadii>> known;
  {
    const std::lock_guard lock(mutex);
    const auto it = known.find(hierarchy.get());
    if (it != known.end() && !it->second.first.expired()) return it->second.second;
  }
  const BaseRadii radii{sampled_knn_radius(hierarchy->base.positions, hierarchy->mls.k),
                        sampled_knn_radius(hierarchy->base.positions, 1)};
  const std::lock_guard lock(mutex);
  std::erase_if(known, [](const auto& entry) { return entry.second.first.expired(); });
  known[hierarchy.get()] = {hierarchy, radii};
  return radii;
}

// r * sqrt(n0 / n_l) for each level: a length of level 0 carried to level l (spacing grows as
// 1/sqrt(points) on a surface).
std::vector<Scalar> scaled_to_levels(const Model& model, Scalar r) {
  std::vector<Scalar> out(std::size_t(model.level_count()), 0);
  const Scalar n0 = Scalar(std::max<std::size_t>(model.point_count(0), 1));
  for (int l = 0; l < model.level_count(); ++l) {
    out[std::size_t(l)] = r * std::sqrt(n0 / Scalar(std::max<std::size_t>(model.point_count(l), 1)));
  }
  return out;
}

void add_hex(std::string& key, Scalar v) {
  char buf[40];
  std::snprintf(buf, sizeof buf, " %a", v);
  key += buf;
}

}  // namespace

std::optional<StreamRegion> checked_region(const v1::StreamLevelsRequest& request) {
  if (!request.has_region()) return std::nullopt;
  const v1::StreamRegion& r = request.region();
  if (!r.has_box() || !r.box().has_min() || !r.box().has_max()) {
    throw InvalidInput("a stream region needs a box with min and max");
  }
  StreamRegion region;
  region.min = vec(r.box().min());
  region.max = vec(r.box().max());
  if (!finite(region.min) || !finite(region.max)) {
    throw InvalidInput("the region's box has a coordinate that is not finite");
  }
  for (int a = 0; a < 3; ++a) {
    if (region.min[a] > region.max[a]) {
      throw InvalidInput("the region's box has min > max on axis " + std::string(1, "xyz"[a]));
    }
  }
  if (r.planes_size() > kMaxRegionPlanes) {
    throw InvalidInput("a stream region has at most " + std::to_string(kMaxRegionPlanes) +
                       " planes, not " + std::to_string(r.planes_size()));
  }
  for (const v1::RegionPlane& p : r.planes()) {
    RegionPlane plane{vec(p.normal()), p.offset()};
    if (!finite(plane.normal) || !std::isfinite(plane.offset) || plane.normal.squaredNorm() == 0) {
      throw InvalidInput("a region plane needs a finite, non-zero normal and a finite offset");
    }
    region.planes.push_back(plane);
  }
  return region;
}

v1::StreamRegion request_region(const StreamRegion& region) {
  const auto set = [](const Vec3& v, v1::Vector3* out) {
    out->set_x(v.x());
    out->set_y(v.y());
    out->set_z(v.z());
  };
  v1::StreamRegion out;
  set(region.min, out.mutable_box()->mutable_min());
  set(region.max, out.mutable_box()->mutable_max());
  for (const RegionPlane& p : region.planes) {
    v1::RegionPlane* plane = out.add_planes();
    set(p.normal, plane->mutable_normal());
    plane->set_offset(p.offset);
  }
  return out;
}

std::vector<Scalar> region_margins(const Model& model) {
  std::vector<Scalar> margins = scaled_to_levels(model, base_radii(model.hierarchy_ptr()).knn);
  margins.back() = 0;
  return margins;
}

std::optional<LevelOfDetail> checked_detail(const Model& model,
                                            const v1::StreamLevelsRequest& request) {
  if (!request.has_detail()) return std::nullopt;
  const v1::StreamLevelOfDetail& d = request.detail();
  const bool spacing = d.target_spacing() != 0;
  const bool camera = d.has_camera_position();
  if (spacing == camera) {
    throw InvalidInput("a level of detail needs either a target spacing or a camera");
  }
  LevelOfDetail out;
  out.point_budget = d.point_budget();
  out.spacings = scaled_to_levels(model, base_radii(model.hierarchy_ptr()).nearest);
  const Scalar inf = std::numeric_limits<Scalar>::infinity();
  out.radii.assign(out.spacings.size(), inf);
  if (spacing) {
    if (!(std::isfinite(d.target_spacing()) && d.target_spacing() > 0)) {
      throw InvalidInput("the target spacing must be positive and finite");
    }
    for (std::size_t l = 1; l < out.radii.size(); ++l) {
      out.radii[l] = out.spacings[l - 1] > d.target_spacing() ? inf : 0;
    }
    return out;
  }
  out.camera = vec(d.camera_position());
  const double fov = d.vertical_fov_degrees() * M_PI / 180;
  if (!finite(out.camera) || !(fov > 0 && fov < M_PI) || d.viewport_height_px() == 0 ||
      !(std::isfinite(d.max_screen_error_px()) && d.max_screen_error_px() > 0)) {
    throw InvalidInput("a camera needs a finite position, a field of view in (0, 180) degrees, "
                       "a viewport height and a positive screen-space error");
  }
  const Scalar per_length =
      Scalar(d.viewport_height_px()) / (2 * std::tan(fov / 2) * d.max_screen_error_px());
  for (std::size_t l = 1; l < out.radii.size(); ++l) out.radii[l] = out.spacings[l - 1] * per_length;
  return out;
}

bool in_region(const Vec3& p, const StreamRegion& region, Scalar margin) {
  for (int a = 0; a < 3; ++a) {
    if (!(p[a] >= region.min[a] - margin && p[a] <= region.max[a] + margin)) return false;
  }
  for (const RegionPlane& plane : region.planes) {
    if (!(plane.normal.dot(p) + plane.offset >= -margin * plane.normal.norm())) return false;
  }
  return true;
}

bool LevelFilter::keeps(const Vec3& p) const {
  if (region != nullptr && !in_region(p, *region, margin)) return false;
  return radius == std::numeric_limits<Scalar>::infinity() || (p - center).norm() <= radius;
}

PointSet points_in_region(const PointSet& points, const LevelFilter& filter) {
  PointSet out;
  out.attributes = attribute_layout(points.attributes);
  if (filter.keeps_nothing()) return out;
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (!filter.keeps(points.positions[i])) continue;
    out.positions.push_back(points.positions[i]);
    if (points.has_normals()) out.normals.push_back(points.normals[i]);
    for (std::size_t a = 0; a < points.attributes.size(); ++a) {
      const PointAttribute& from = points.attributes[a];
      const auto c = std::size_t(from.components);
      out.attributes[a].values.insert(out.attributes[a].values.end(),
                                      from.values.begin() + std::ptrdiff_t(i * c),
                                      from.values.begin() + std::ptrdiff_t((i + 1) * c));
    }
  }
  return out;
}

std::string with_point_count(std::uint64_t count, const std::string& payload) {
  std::string out(kPointCountBytes, '\0');
  for (std::size_t b = 0; b < kPointCountBytes; ++b) out[b] = char((count >> (8 * b)) & 0xff);
  return out + payload;
}

std::uint64_t point_count_of(const std::string& stored) {
  std::uint64_t count = 0;
  for (std::size_t b = 0; b < kPointCountBytes; ++b) {
    count |= std::uint64_t(static_cast<unsigned char>(stored[b])) << (8 * b);
  }
  return count;
}

std::string region_key(const LevelFilter& filter) {
  std::string key = "region";
  if (filter.region != nullptr) {
    const StreamRegion& region = *filter.region;
    for (int a = 0; a < 3; ++a) add_hex(key, region.min[a]);
    for (int a = 0; a < 3; ++a) add_hex(key, region.max[a]);
    for (const RegionPlane& p : region.planes) {
      key += " plane";
      for (int a = 0; a < 3; ++a) add_hex(key, p.normal[a]);
      add_hex(key, p.offset);
    }
    key += " margin";
    add_hex(key, filter.margin);
  }
  key += " ball";
  for (int a = 0; a < 3; ++a) add_hex(key, filter.center[a]);
  add_hex(key, filter.radius);
  return key;
}

}  // namespace mps::server
