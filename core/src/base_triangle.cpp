#include "base_triangle.h"

#include "tangent_basis.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>

// Section 4.2.2 of the paper, with the NOTES.md errata (the fan aims at 2*pi/3). Every decision is
// made on the projections of the candidates on the reference plane H through q normal to n(q),
// in a fixed 2D basis of H, so the selection is a deterministic function of q, n(q) and P^{l-1}.
//
// The candidate filter. The extracted text reads "filter out of N(q) all points for which their
// projection on H is closer than (1+eps) r from q, where r is the distance of the farthest point
// in N(q)", which as written removes every point. We implement its two stated purposes:
//  - Figure 4(a) drops a point "considered too close" to q: its BSP half-plane would pass next to
//    q and cut away half of the fan (a false boundary). We drop projections closer than eps * r.
//  - "to help keep n_T close to its constraints" (n_T close to the normals of S near q): we drop
//    points well off H, those whose projection is shorter than their distance by more than a
//    factor (1 + eps) (elevation above H beyond acos(1/1.1) ~ 24.6 degrees: the other side of a
//    thin part, or the far side of a crease).
//
// Beyond the paper (DetailOptions::exhaustive_candidates): when the heuristic fan triangle (first =
// closest, second nearest 2*pi/3, third nearest the bisector of the rest) does not enclose q, or
// when the BSP neighbourhood looks like a boundary although the filtered N(q) surrounds q, we
// search the candidates exhaustively for the enclosing triangle whose largest angular gap around q
// is smallest. A triangle encloses q exactly when none of its three angular gaps around q exceeds
// pi. The alternative triangles of the fallbacks are in alternative_triangles.cpp.

namespace mps::detail {
namespace {

constexpr Scalar kPi = std::numbers::pi_v<Scalar>;
constexpr Scalar kTwoPi = 2 * kPi;

/// Projects the points `indices` on H; keeps those passing the filter (see the top comment).
/// `close_radius` is eps * r for the closeness test (0 disables it).
void gather(const std::vector<Vec3>& positions, const std::vector<Index>& indices, const Vec3& q,
            const Vec3& n, const Vec3& u, const Vec3& v, Scalar epsilon, Scalar close_radius,
            Scalar coincident, std::vector<Candidate>& out) {
  out.clear();
  for (const Index i : indices) {
    const Vec3 d = positions[i] - q;
    const Scalar x = d.dot(u);
    const Scalar y = d.dot(v);
    const Scalar z = d.dot(n);
    const Scalar rho = std::sqrt(x * x + y * y);  // std::hypot is several times slower
    if (rho <= coincident || rho < close_radius) continue;
    if ((1 + epsilon) * rho < d.norm()) continue;  // well off H
    out.push_back({i, x, y, z, rho, 0});
  }
}

bool by_angle(const Candidate& a, const Candidate& b) {
  return a.angle < b.angle || (a.angle == b.angle && a.index < b.index);
}

/// Angles around q measured from `reference` (which gets exactly 0), in [0, 2 pi); sorts by them.
void sort_by_angle(std::vector<Candidate>& fan, const Candidate& reference) {
  const Scalar a0 = std::atan2(reference.y, reference.x);
  for (Candidate& c : fan) {
    if (c.index == reference.index) {
      c.angle = 0;
      continue;
    }
    Scalar a = std::atan2(c.y, c.x) - a0;
    while (a < 0) a += kTwoPi;
    while (a >= kTwoPi) a -= kTwoPi;
    c.angle = a;
  }
  std::sort(fan.begin(), fan.end(), by_angle);
}

/// Largest angular gap between consecutive candidates of a fan sorted by angle; `after` receives
/// the index of the candidate the gap starts at.
Scalar largest_gap(const std::vector<Candidate>& fan, std::size_t* after = nullptr) {
  Scalar best = -1;
  for (std::size_t i = 0; i < fan.size(); ++i) {
    const Scalar next = i + 1 < fan.size() ? fan[i + 1].angle : fan[0].angle + kTwoPi;
    const Scalar gap = next - fan[i].angle;
    if (gap > best) {
      best = gap;
      if (after) *after = i;
    }
  }
  return best;
}

/// A sliver in projection, or a triangle whose normal leaves n(q) by more than
/// acos(min_normal_cosine).
bool is_sliver(const Candidate& a, const Candidate& b, const Candidate& c,
               const BaseTriangleOptions& o) {
  const Vec3 e0(b.x - a.x, b.y - a.y, b.z - a.z);
  const Vec3 e1(c.x - a.x, c.y - a.y, c.z - a.z);
  const Vec3 e2(c.x - b.x, c.y - b.y, c.z - b.z);
  const Vec3 normal = e0.cross(e1);  // in the frame (u, v, n(q))
  const Scalar area2 = std::abs(normal.z());
  const Scalar longest = std::max(
      {e0.head<2>().squaredNorm(), e1.head<2>().squaredNorm(), e2.head<2>().squaredNorm()});
  return !(area2 > o.sliver_area * longest) || !(area2 >= o.min_normal_cosine * normal.norm());
}

/// Largest angular gap of the triangle (i < j < k in a fan sorted by angle).
Scalar triangle_gap(const std::vector<Candidate>& fan, std::size_t i, std::size_t j,
                    std::size_t k) {
  return std::max({fan[j].angle - fan[i].angle, fan[k].angle - fan[j].angle,
                   kTwoPi - fan[k].angle + fan[i].angle});
}

/// Exhaustive search of a fan sorted by angle: the enclosing, non-sliver triangle of smallest
/// largest gap. Only the o.exhaustive_limit nearest candidates take part.
bool exhaustive(const std::vector<Candidate>& fan, const BaseTriangleOptions& o,
                BaseTriangle& out) {
  const std::size_t n = fan.size();
  const std::size_t limit = o.exhaustive_limit;
  if (n < 3 || limit < 3) return false;
  Scalar limit_rho = std::numeric_limits<Scalar>::infinity();
  if (n > limit) {
    std::vector<Scalar> rhos;
    rhos.reserve(n);
    for (const Candidate& c : fan) rhos.push_back(c.rho);
    std::nth_element(rhos.begin(), rhos.begin() + std::ptrdiff_t(limit - 1), rhos.end());
    limit_rho = rhos[limit - 1];
  }
  Scalar best = kPi * (1 + 1e-12);  // an enclosing triangle has every gap <= pi
  bool found = false;
  // The fan is sorted by angle, so the gap i -> j grows with j and j -> k with k: once either
  // reaches the best gap so far, no later j (or k) can beat it, and the loops stop there. The
  // result is that of the full search in the same order.
  for (std::size_t i = 0; i < n; ++i) {
    if (fan[i].rho > limit_rho) continue;
    for (std::size_t j = i + 1; j < n; ++j) {
      if (fan[j].angle - fan[i].angle >= best) break;
      if (fan[j].rho > limit_rho) continue;
      for (std::size_t k = j + 1; k < n; ++k) {
        if (fan[k].angle - fan[j].angle >= best) break;
        if (fan[k].rho > limit_rho || kTwoPi - fan[k].angle + fan[i].angle >= best) continue;
        const Scalar gap = triangle_gap(fan, i, j, k);
        if (gap < best && !is_sliver(fan[i], fan[j], fan[k], o)) {
          best = gap;
          out.vertices = {fan[i].index, fan[j].index, fan[k].index};
          found = true;
        }
      }
    }
  }
  out.exhaustive = out.exhaustive || found;
  return found;
}

/// The regular case on candidates sorted by distance: BSP neighbourhood, angular fan, selection.
/// Returns false when it detects a boundary (fewer than 3 BSP neighbours, or a gap above pi).
bool regular_case(const std::vector<Candidate>& candidates, std::vector<Candidate>& fan,
                  const BaseTriangleOptions& o, BaseTriangle& out) {
  // BSP neighbourhood (Figure 4b): each kept point a removes the half-plane beyond the line
  // through a perpendicular to a - q.
  fan.clear();
  for (const Candidate& c : candidates) {
    bool keep = true;
    for (const Candidate& a : fan) {
      if ((c.x - a.x) * a.x + (c.y - a.y) * a.y > 0) {
        keep = false;
        break;
      }
    }
    if (keep) fan.push_back(c);
  }
  if (fan.size() < 3) return false;
  const Candidate closest = fan[0];
  sort_by_angle(fan, closest);
  if (largest_gap(fan) > kPi) return false;

  // Figure 4(c): the closest point at angle 0, then the one nearest 2 pi / 3, then the one after
  // it nearest the bisector of the remaining angle (2 pi - theta) / 2.
  std::size_t second = 0;
  Scalar best = std::numeric_limits<Scalar>::infinity();
  for (std::size_t i = 1; i < fan.size(); ++i) {
    const Scalar d = std::abs(fan[i].angle - kTwoPi / 3);
    if (d < best) {
      best = d;
      second = i;
    }
  }
  const Scalar theta = fan[second].angle;
  const Scalar target = theta + (kTwoPi - theta) / 2;
  std::size_t third = 0;
  best = std::numeric_limits<Scalar>::infinity();
  for (std::size_t i = second + 1; i < fan.size(); ++i) {
    const Scalar d = std::abs(fan[i].angle - target);
    if (d < best) {
      best = d;
      third = i;
    }
  }
  // The paper keeps the fan triangle whether or not it encloses q; beyond it, the exhaustive
  // search replaces one that does not.
  const bool searched = o.exhaustive_limit >= 3;
  if (third > second && (!searched || triangle_gap(fan, 0, second, third) <= kPi) &&
      !is_sliver(fan[0], fan[second], fan[third], o)) {
    out.vertices = {fan[0].index, fan[second].index, fan[third].index};
    return true;
  }
  return exhaustive(fan, o, out);
}

/// Figure 4(d): the two candidates bounding the largest angular gap, and the one farthest from
/// the segment between them, on the far side from q when there is one.
bool boundary_case(std::vector<Candidate>& fan, const BaseTriangleOptions& o, BaseTriangle& out) {
  if (fan.size() < 3) return false;
  std::sort(fan.begin(), fan.end(), by_distance);
  const Candidate closest = fan[0];
  sort_by_angle(fan, closest);
  std::size_t i0 = 0;
  largest_gap(fan, &i0);
  const Candidate& a = fan[i0];
  const Candidate& b = fan[(i0 + 1) % fan.size()];
  const Scalar ex = b.x - a.x, ey = b.y - a.y;
  const Scalar len = std::sqrt(ex * ex + ey * ey);
  if (!(len > 0)) return false;
  const Scalar mx = -ey / len, my = ex / len;
  // Side of q (the origin) relative to the segment's line.
  const Scalar side_q = -(a.x * mx + a.y * my);
  const Scalar sign = side_q > 0 ? Scalar(-1) : Scalar(1);  // prefer the side opposite to q
  std::size_t far = fan.size();
  std::size_t any = fan.size();
  Scalar best_far = 0, best_any = 0;
  for (std::size_t i = 0; i < fan.size(); ++i) {
    if (fan[i].index == a.index || fan[i].index == b.index) continue;
    if (is_sliver(a, b, fan[i], o)) continue;
    const Scalar d = (fan[i].x - a.x) * mx + (fan[i].y - a.y) * my;
    if (sign * d > best_far) {
      best_far = sign * d;
      far = i;
    }
    if (std::abs(d) > best_any) {
      best_any = std::abs(d);
      any = i;
    }
  }
  const std::size_t c = far < fan.size() ? far : any;
  if (c >= fan.size()) return false;
  out.vertices = {a.index, b.index, fan[c].index};
  return true;
}

}  // namespace

BaseTriangleOptions base_triangle_options(const DetailOptions& options, std::size_t k) {
  BaseTriangleOptions o;
  o.k = k;
  o.filter_epsilon = options.filter_epsilon;
  o.wide_k = options.wide_neighbourhood_k;
  o.wide_elevation = options.wide_elevation;
  o.min_normal_cosine = options.min_triangle_cosine;
  o.sliver_area = options.sliver_area;
  o.exhaustive_limit = options.exhaustive_candidates;
  return o;
}

}  // namespace mps::detail

namespace mps {

Scalar detail_scale(const Vec3& p0, const Vec3& p1, const Vec3& p2, DetailScaling scaling) {
  if (scaling == DetailScaling::kNone) return 1;
  const Scalar longest2 =
      std::max({(p1 - p0).squaredNorm(), (p2 - p0).squaredNorm(), (p2 - p1).squaredNorm()});
  if (!(longest2 > 0)) return 1;
  const Scalar floor = Scalar(1e-6) * std::sqrt(longest2);
  const Scalar area = std::max(Scalar(0.5) * (p1 - p0).cross(p2 - p0).norm(), floor * floor);
  return scaling == DetailScaling::kArea ? area : std::sqrt(area);
}

}  // namespace mps

namespace mps::detail {

BaseTriangle select_base_triangle(const MlsSurface& surface, const Vec3& q, const Vec3& n,
                                  const BaseTriangleOptions& options,
                                  BaseTriangleScratch& scratch) {
  BaseTriangle out;
  const KnnIndex& index = surface.index();
  const std::vector<Vec3>& positions = index.positions();
  const Scalar eps = options.filter_epsilon;
  Vec3 u, v;
  tangent_basis(n, u, v);

  if (options.k == surface.options().k) {
    surface.neighbourhood(q, scratch.indices, scratch.squared_distances);
  } else {
    index.knn(q, options.k, scratch.indices, scratch.squared_distances);
  }
  if (scratch.indices.empty()) {
    out.fallback = true;
    return out;
  }
  const Scalar r = std::sqrt(scratch.squared_distances.back());
  gather(positions, scratch.indices, q, n, u, v, eps, eps * r, kCoincident * r, scratch.candidates);
  std::sort(scratch.candidates.begin(), scratch.candidates.end(), by_distance);
  if (regular_case(scratch.candidates, scratch.fan, options, out)) return out;

  // Sphere-neighbourhood retry: sampling-density jumps of the downsampling fake boundaries.
  if (options.sphere_radius > 0) {
    const Scalar radius = options.sphere_radius;
    index.radius_unordered(q, radius, scratch.sphere_indices, scratch.squared_distances);
    gather(positions, scratch.sphere_indices, q, n, u, v, eps, eps * radius, kCoincident * radius,
           scratch.candidates);
    std::sort(scratch.candidates.begin(), scratch.candidates.end(), by_distance);
    if (regular_case(scratch.candidates, scratch.fan, options, out)) {
      out.sphere_retry = true;
      return out;
    }
  }

  // The filtered N(q) may surround q although its BSP neighbourhood does not.
  const auto enclosing_search = [&](const std::vector<Index>& indices, Scalar radius,
                                    Scalar elevation) {
    gather(positions, indices, q, n, u, v, elevation, 0, kCoincident * radius, scratch.fan);
    if (scratch.fan.size() < 3) return false;
    std::sort(scratch.fan.begin(), scratch.fan.end(), by_distance);
    const Candidate closest = scratch.fan[0];
    sort_by_angle(scratch.fan, closest);
    return largest_gap(scratch.fan) <= kPi && exhaustive(scratch.fan, options, out);
  };
  if (enclosing_search(scratch.indices, r, eps)) return out;

  // The wider retry (BaseTriangleOptions::wide_k), in the same two steps, over candidates up to
  // 60 degrees off H (wide_elevation): near a sharp fold (an ear's rim, a crease) the points that
  // enclose q lie on the other side of the fold.
  if (options.wide_k > options.k && index.size() > scratch.indices.size()) {
    index.knn(q, options.wide_k, scratch.sphere_indices, scratch.squared_distances);
    const Scalar wide_r = std::sqrt(scratch.squared_distances.back());
    for (const Scalar elevation : {eps, options.wide_elevation}) {
      gather(positions, scratch.sphere_indices, q, n, u, v, elevation, eps * wide_r,
             kCoincident * wide_r, scratch.candidates);
      std::sort(scratch.candidates.begin(), scratch.candidates.end(), by_distance);
      if (regular_case(scratch.candidates, scratch.fan, options, out) ||
          enclosing_search(scratch.sphere_indices, wide_r, elevation)) {
        out.sphere_retry = true;
        return out;
      }
    }
    // The boundary rule works on N(q).
    gather(positions, scratch.indices, q, n, u, v, eps, 0, kCoincident * r, scratch.fan);
  }

  out.boundary_case = true;
  if (boundary_case(scratch.fan, options, out)) return out;

  // Nothing usable (collinear or coincident neighbours, or the filter removed everything): the
  // nearest points of N(q), unfiltered; the caller checks whether they span an area.
  out.fallback = true;
  const std::size_t m = scratch.indices.size();
  out.vertices = {scratch.indices[0], scratch.indices[std::min<std::size_t>(1, m - 1)],
                  scratch.indices[std::min<std::size_t>(2, m - 1)]};
  return out;
}

}  // namespace mps::detail
