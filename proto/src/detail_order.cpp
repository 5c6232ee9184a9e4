#include "mps/wire/detail_order.h"

#include <Eigen/Geometry>
#include <Eigen/LU>

#include <algorithm>
#include <cmath>
#include <iterator>
#include <limits>
#include <numeric>
#include <string>

#include "mps/error.h"
#include "mps/knn.h"
#include "mps/synthesis.h"
#include "mps/wire/assembler.h"

namespace mps::wire {

GroupedDetails group_by_t0(const DetailLevel& details, const std::vector<Index>& coarse_new_index) {
  const std::size_t n = details.size();
  std::vector<std::array<Index, 3>> triangles = details.triangles;
  if (!coarse_new_index.empty()) {
    for (auto& t : triangles) {
      for (Index& v : t) {
        if (v >= coarse_new_index.size()) {
          throw InvalidInput("group_by_t0: triangle index " + std::to_string(v) +
                             " outside the coarser level");
        }
        v = coarse_new_index[v];
      }
    }
  }
  std::vector<Index> order(n);  // order[new] = old
  std::iota(order.begin(), order.end(), Index(0));
  // Identical triangles side by side: after the first, t1 and t2 are rank 1 in their context.
  std::stable_sort(order.begin(), order.end(),
                   [&](Index a, Index b) { return triangles[a] < triangles[b]; });
  GroupedDetails out;
  out.new_index.resize(n);
  for (std::size_t k = 0; k < n; ++k) out.new_index[order[k]] = static_cast<Index>(k);
  DetailLevel& d = out.details;
  const auto permute = [&](const std::vector<DetailScalar>& from, std::vector<DetailScalar>& to) {
    if (from.empty()) return;
    to.resize(n);
    for (std::size_t k = 0; k < n; ++k) to[k] = from[order[k]];
  };
  d.triangles.resize(n);
  for (std::size_t k = 0; k < n; ++k) d.triangles[k] = triangles[order[k]];
  permute(details.beta1, d.beta1);
  permute(details.beta2, d.beta2);
  permute(details.delta, d.delta);
  permute(details.delta_tilde, d.delta_tilde);
  const std::size_t m = details.corrected.size();
  std::vector<std::size_t> rows(m);
  std::iota(rows.begin(), rows.end(), std::size_t(0));
  std::sort(rows.begin(), rows.end(), [&](std::size_t a, std::size_t b) {
    return out.new_index[details.corrected[a]] < out.new_index[details.corrected[b]];
  });
  for (const std::size_t j : rows) {
    d.corrected.push_back(out.new_index[details.corrected[j]]);
    d.correction.push_back(details.correction[j]);
    if (!details.fast_correction.empty()) d.fast_correction.push_back(details.fast_correction[j]);
  }
  return out;
}

PointSet reordered(const PointSet& points, const std::vector<Index>& new_index) {
  if (new_index.empty()) return points;
  if (new_index.size() != points.size()) throw InvalidInput("reordered: sizes differ");
  PointSet out;
  out.positions.resize(points.size());
  if (points.has_normals()) out.normals.resize(points.size());
  for (std::size_t i = 0; i < points.size(); ++i) {
    out.positions[new_index[i]] = points.positions[i];
    if (points.has_normals()) out.normals[new_index[i]] = points.normals[i];
  }
  return out;
}

namespace {

Scalar max_coordinate_error(const Vec3& a, const Vec3& b) { return (a - b).cwiseAbs().maxCoeff(); }

struct Replayed {
  std::string payload;
  DetailLevel decoded;
  PointSet level;
};

}  // namespace

namespace {

// Moves each tuple so that synthesis on `surface` (the client's coarser level) lands at its
// target: beta by the tangential miss (r moves q along the surface about one to one), quantized
// on the payload's grid (relative_beta: a length step over the triangle's span), then delta by
// the miss along n(q) with beta fixed. What is left is the quantization of delta and beta.
void fit_to_client(DetailLevel& d, const MlsSurface& surface, const std::vector<Vec3>& target,
                   const LevelSynthesisOptions& options, const DetailEncoding& encoding) {
  const std::vector<Vec3>& coarse = surface.points().positions;
  const std::size_t n = d.size();
  const LevelSynthesis first = synthesize_level(surface, d, options);
  for (std::size_t i = 0; i < n; ++i) {
    const auto& t = d.triangles[i];
    const Vec3 normal = surface.frame(first.base_points[i]).normal;
    const auto tangent = [&](const Vec3& v) { return Vec3(v - normal * normal.dot(v)); };
    const Vec3 miss = tangent(target[i] - first.points.positions[i]);
    const Vec3 e1 = coarse[t[1]] - coarse[t[0]], e2 = coarse[t[2]] - coarse[t[0]];
    const Vec3 a = tangent(e1), b = tangent(e2);
    const Scalar aa = a.dot(a), ab = a.dot(b), bb = b.dot(b);
    const Scalar det = aa * bb - ab * ab;
    Scalar b1 = d.beta1[i], b2 = d.beta2[i];
    if (det > 1e-12 * aa * bb && std::isfinite(det) && miss.allFinite()) {
      b1 += (bb * a.dot(miss) - ab * b.dot(miss)) / det;
      b2 += (aa * b.dot(miss) - ab * a.dot(miss)) / det;
    }
    d.beta1[i] = DetailScalar(b1);
    d.beta2[i] = DetailScalar(b2);
  }
  // beta as the client will decode it.
  const PointSet& coarse_points = surface.points();
  const DetailLevel decoded = decode_details(encode_details(d, encoding, nullptr, &coarse_points),
                                             coarse_points.size(), nullptr, &coarse_points);
  d.beta1 = decoded.beta1;
  d.beta2 = decoded.beta2;
  const LevelSynthesis second = synthesize_level(surface, d, options);
  for (std::size_t i = 0; i < n; ++i) {
    const auto& t = d.triangles[i];
    const Vec3& q = second.base_points[i];
    const Vec3 normal = surface.frame(q).normal;
    const Scalar k = options.band_factor *
                     detail_scale(coarse[t[0]], coarse[t[1]], coarse[t[2]], options.scaling);
    const Scalar delta = normal.dot(target[i] - q) / k;
    if (k != 0 && std::isfinite(delta) && q.allFinite()) d.delta[i] = DetailScalar(delta);
  }
}

// The client needs r, not the triangle the analysis chose: each point gets the triangle of its
// t0 and t0's two nearest coarse points (rank 1 in both of the payload's candidate lists, so t1
// and t2 cost almost nothing), r expressed in it, where that triangle is well shaped and faces
// along the surface; the original one elsewhere.
void canonical_triangles(DetailLevel& d, const MlsSurface& surface) {
  const std::vector<Vec3>& coarse = surface.points().positions;
  const KnnIndex& index = surface.index();
  constexpr std::size_t kNearest = 16;  // as the payload's candidate lists
  std::vector<Index> found;
  std::vector<Scalar> distances;
  Index t0 = std::numeric_limits<Index>::max();
  Index c1 = 0, c2 = 0;
  bool usable = false;
  for (std::size_t i = 0; i < d.size(); ++i) {
    auto& t = d.triangles[i];
    if (t[0] != t0) {
      t0 = t[0];
      index.knn(coarse[t0], kNearest + 1, found, distances);
      std::vector<Index> around;
      for (Index c : found) {
        if (c != t0 && around.size() < kNearest) around.push_back(c);
      }
      usable = around.size() >= 2;
      if (usable) {
        c1 = around[0];
        const Vec3 mid = 0.5 * (coarse[t0] + coarse[c1]);
        Scalar best = std::numeric_limits<Scalar>::infinity();
        for (std::size_t k = 1; k < around.size(); ++k) {
          const Scalar dist = (coarse[around[k]] - mid).squaredNorm();
          if (dist < best || (dist == best && around[k] < c2)) best = dist, c2 = around[k];
        }
        const Vec3 e1 = coarse[c1] - coarse[t0], e2 = coarse[c2] - coarse[t0];
        const Vec3 cross = e1.cross(e2);
        const Vec3 normal = surface.frame(coarse[t0]).normal;
        usable = cross.norm() > 0.3 * e1.norm() * e2.norm() &&
                 std::abs(cross.normalized().dot(normal)) > 0.7;
      }
    }
    if (!usable || (t[1] == c1 && t[2] == c2)) continue;
    const Vec3& p0 = coarse[t[0]];
    const Vec3 r = (1 - Scalar(d.beta1[i]) - Scalar(d.beta2[i])) * p0 +
                   Scalar(d.beta1[i]) * coarse[t[1]] + Scalar(d.beta2[i]) * coarse[t[2]];
    const Vec3 a = coarse[c1] - p0, b = coarse[c2] - p0, v = r - p0;
    const Scalar aa = a.dot(a), ab = a.dot(b), bb = b.dot(b), det = aa * bb - ab * ab;
    d.beta1[i] = DetailScalar((bb * a.dot(v) - ab * b.dot(v)) / det);
    d.beta2[i] = DetailScalar((aa * b.dot(v) - ab * a.dot(v)) / det);
    t[1] = c1;
    t[2] = c2;
  }
}

}  // namespace

namespace {

// Points within this share of the bound are left alone; the rest are corrected to well within.
constexpr Scalar kKeep = 0.9;
constexpr Scalar kCorrectedShare = 0.25;
// Steps in units of the bound, the cheapest on the bumpy sphere at 11 and 14 bits (1.0 / 1.0:
// 1.50x; 1.25 / 1.25: 1.43-1.45x; 1.5 / 1.25: 1.43-1.46x with three times the corrections).
constexpr Scalar kTangentStep = 1.25;
constexpr Scalar kNormalStep = 1.25;

// The band factor of the details that build `level` (band level - 1), as the client applies it.
Scalar band_factor_of(const SynthesisOptions& options, int level) {
  return level >= 1 && std::size_t(level - 1) < options.band_factors.size()
             ? options.band_factors[std::size_t(level - 1)]
             : Scalar(1);
}

// r within beta_step / sqrt(2) (a square grid) and p within |f| delta_step / 2 of where the fit
// put them; the few points that miss kKeep of the bound get corrections.
void set_bounded_steps(DetailEncoding& encoding, const DetailLevel& details,
                       const PointSet& client_coarse, DetailScaling scaling, Scalar factor,
                       Scalar bound) {
  const std::size_t n = details.size();
  encoding.lossless = false;
  encoding.relative_beta = true;
  encoding.beta_step = kTangentStep * bound;
  Scalar scale2 = 0;
  for (const auto& t : details.triangles) {
    const Scalar k = detail_scale(client_coarse.positions[t[0]], client_coarse.positions[t[1]],
                                  client_coarse.positions[t[2]], scaling);
    scale2 += k * k;
  }
  const Scalar scale = n > 0 && scale2 > 0 ? std::sqrt(scale2 / Scalar(n)) : Scalar(1);
  encoding.delta_step = kNormalStep * bound / (scale * std::max(std::abs(factor), Scalar(1e-6)));
  encoding.tilde_step = encoding.delta_step * kTildeStepFactor;
}

// The client's side of the loop: what it decodes and synthesizes from a payload, and which
// points land farther than kKeep of the bound from their targets.
struct ClosedLoop {
  const PointSet& client_coarse;
  const std::vector<Vec3>& target;
  const Hierarchy& synthesis;
  const SynthesisOptions& options;
  int level;
  Scalar bound;
  DetailEncoding encoding;

  Replayed replay(const DetailLevel& d) const {
    Replayed r;
    r.payload = encode_details(d, encoding, nullptr, &client_coarse);
    r.decoded = decode_details(r.payload, client_coarse.size(), nullptr, &client_coarse);
    r.level = synthesize_received_level(synthesis, options, level, client_coarse, r.decoded);
    return r;
  }
  std::vector<Index> misses(const Replayed& r) const {
    std::vector<Index> out;
    for (std::size_t i = 0; i < target.size(); ++i) {
      if (!(max_coordinate_error(r.level.positions[i], target[i]) <= kKeep * bound)) {
        out.push_back(static_cast<Index>(i));
      }
    }
    return out;
  }
};

// canonical_triangles, then fit_to_client twice: the second pass starts where the first left
// the points that moved far.
void fit_on_client_surface(DetailLevel& d, const ClosedLoop& loop, Scalar factor) {
  if (!(factor != 0 && std::isfinite(factor))) return;
  const MlsSurface surface(loop.client_coarse, loop.synthesis.mls);
  LevelSynthesisOptions lo;
  lo.variant = loop.options.variant;
  lo.band_factor = factor;
  lo.scaling = loop.synthesis.scaling;
  lo.normal_k = loop.synthesis.normal_k;
  canonical_triangles(d, surface);
  fit_to_client(d, surface, loop.target, lo, loop.encoding);
  fit_to_client(d, surface, loop.target, lo, loop.encoding);
}

// c = F^-1 (target - p') / f for each point of `corrected`, with p' the point as `r` synthesized
// it without its correction (`r` already held one for the points of r.decoded.corrected).
std::vector<std::array<DetailScalar, 3>> corrections_for(const DetailLevel& d, const Replayed& r,
                                                         const std::vector<Index>& corrected,
                                                         const ClosedLoop& loop, Scalar factor) {
  const auto& coarse = loop.client_coarse.positions;
  const std::vector<Index>& had = r.decoded.corrected;
  std::vector<std::array<DetailScalar, 3>> values(corrected.size());
  for (std::size_t j = 0; j < corrected.size(); ++j) {
    const Index i = corrected[j];
    const auto& t = d.triangles[i];
    const Mat3 frame = correction_frame(coarse[t[0]], coarse[t[1]], coarse[t[2]]);
    Vec3 without = r.level.positions[i];
    const auto it = std::lower_bound(had.begin(), had.end(), i);
    if (it != had.end() && *it == i) {
      const auto& c = r.decoded.correction[std::size_t(it - had.begin())];
      without -= factor * (frame * Vec3(Scalar(c[0]), Scalar(c[1]), Scalar(c[2])));
    }
    const Vec3 wanted = frame.inverse() * ((loop.target[i] - without) / factor);
    for (int c = 0; c < 3; ++c) values[j][std::size_t(c)] = DetailScalar(wanted[c]);
  }
  return values;
}

// Corrections for every point already corrected and every one still missing; `r` becomes the
// replay with them. Returns how many points gained one.
std::size_t add_corrections(DetailLevel& d, Replayed& r, const std::vector<Index>& missed,
                            ClosedLoop& loop, Scalar factor) {
  const std::vector<Index>& had = r.decoded.corrected;
  std::vector<Index> corrected;
  std::set_union(had.begin(), had.end(), missed.begin(), missed.end(),
                 std::back_inserter(corrected));
  if (corrected.empty() || !(factor != 0 && std::isfinite(factor))) return 0;
  std::vector<std::array<DetailScalar, 3>> values = corrections_for(d, r, corrected, loop, factor);
  // relative_beta: components in lengths of correction_step, each off by at most half of it,
  // the point by sqrt(3) / 2 |f| correction_step.
  loop.encoding.correction_step = kCorrectedShare * loop.bound / std::abs(factor);
  d.corrected = corrected;
  d.correction = values;
  // The fast variant's corrections travel with delta_tilde; an exact stream does not use them.
  if (loop.encoding.with_delta_tilde && d.has_delta_tilde())
    d.fast_correction = std::move(values);
  else
    d.fast_correction.clear();
  const std::size_t added = corrected.size() - had.size();
  r = loop.replay(d);
  return added;
}

}  // namespace

BoundedDetails encode_bounded_details(const DetailLevel& details, const PointSet& client_coarse,
                                      const std::vector<Vec3>& target, const Hierarchy& synthesis,
                                      const SynthesisOptions& options, int level,
                                      DetailEncoding encoding, Scalar bound) {
  const std::size_t n = details.size();
  if (target.size() != n) throw InvalidInput("encode_bounded_details: target of another size");
  if (!(bound > 0)) throw InvalidInput("encode_bounded_details: the bound must be positive");
  const Scalar factor = band_factor_of(options, level);
  set_bounded_steps(encoding, details, client_coarse, synthesis.scaling, factor, bound);
  ClosedLoop loop{client_coarse, target, synthesis, options, level, bound, encoding};

  BoundedDetails out;
  DetailLevel d = details;
  const bool exact = options.variant == SynthesisVariant::kExact;
  // delta_tilde only seeds Eq. 15 (exact variant): none, except where the crossing from r is not
  // the right one.
  if (exact && d.has_delta_tilde()) std::fill(d.delta_tilde.begin(), d.delta_tilde.end(), 0.0f);
  fit_on_client_surface(d, loop, factor);
  Replayed r = loop.replay(d);
  std::vector<Index> missed = loop.misses(r);
  if (exact && d.has_delta_tilde() && !missed.empty()) {
    for (const Index i : missed) d.delta_tilde[i] = details.delta_tilde[i];
    out.tilde_kept = missed.size();
    r = loop.replay(d);
    missed = loop.misses(r);
  }
  out.corrections_added = add_corrections(d, r, missed, loop, factor);
  out.payload = std::move(r.payload);
  out.client_level = std::move(r.level);
  for (std::size_t i = 0; i < n; ++i) {
    out.max_error =
        std::max(out.max_error, max_coordinate_error(out.client_level.positions[i], target[i]));
  }
  return out;
}

}  // namespace mps::wire
