#include "stream_region_details.h"

#include <algorithm>
#include <cmath>
#include <iterator>
#include <stdexcept>
#include <string>
#include <utility>

#include "mps/knn.h"
#include "mps/wire/codec.h"
#include "mps/wire/raw.h"
#include "stream_points.h"

namespace mps::server {
namespace {

// The points of `level` within radius[c] of centres[c] (ascending indices). One pass
// over the level keeps the candidates in the centres' box grown by the largest radius; a kd-tree
// over those alone answers the balls. An infinite radius (a distance that was not finite) keeps
// the whole level.
std::vector<Index> within_balls(const std::vector<Vec3>& level, const std::vector<Vec3>& centres,
                                const std::vector<Scalar>& radius) {
  if (centres.empty()) return {};
  Vec3 lo = centres.front(), hi = centres.front();
  Scalar largest = 0;
  for (std::size_t c = 0; c < centres.size(); ++c) {
    lo = lo.cwiseMin(centres[c]);
    hi = hi.cwiseMax(centres[c]);
    largest = std::max(largest, radius[c]);
  }
  if (!std::isfinite(largest)) {
    std::vector<Index> all(level.size());
    for (std::size_t i = 0; i < level.size(); ++i) all[i] = Index(i);
    return all;
  }
  std::vector<Index> candidates;
  std::vector<Vec3> positions;
  for (std::size_t i = 0; i < level.size(); ++i) {
    const Vec3& p = level[i];
    if (((p.array() >= lo.array() - largest) && (p.array() <= hi.array() + largest)).all()) {
      candidates.push_back(Index(i));
      positions.push_back(p);
    }
  }
  if (candidates.empty()) return {};
  const KnnIndex index(positions);
  std::vector<std::uint8_t> keep(candidates.size(), 0);
  std::vector<Index> found;
  std::vector<Scalar> d2;
  for (std::size_t c = 0; c < centres.size(); ++c) {
    index.radius_unordered(centres[c], radius[c], found, d2);
    for (const Index j : found) keep[j] = 1;
  }
  std::vector<Index> out;
  for (std::size_t j = 0; j < candidates.size(); ++j) {
    if (keep[j] != 0) out.push_back(candidates[j]);
  }
  return out;
}

// The positions of `which` in `positions`, and their radii.
void balls_of(const std::vector<Vec3>& positions, const std::vector<float>& reach,
              const std::vector<Index>& which, std::vector<Vec3>& centres,
              std::vector<Scalar>& radius) {
  centres.clear();
  radius.clear();
  for (const Index i : which) {
    centres.push_back(positions[i]);
    radius.push_back(Scalar(reach[i]));
  }
}

std::vector<Index> sorted_union(const std::vector<Index>& a, const std::vector<Index>& b) {
  std::vector<Index> out;
  std::set_union(a.begin(), a.end(), b.begin(), b.end(), std::back_inserter(out));
  return out;
}

// The position of global index `i` in the ascending list `kept`.
Index local_index(const std::vector<Index>& kept, Index i) {
  const auto it = std::lower_bound(kept.begin(), kept.end(), i);
  if (it == kept.end() || *it != i) {
    throw std::logic_error("region closure: point " + std::to_string(i) + " read but not kept");
  }
  return Index(it - kept.begin());
}

// Point set `points` at `kept` (ascending), with normals.
PointSet points_at(const PointSet& points, const std::vector<Index>& kept) {
  PointSet out;
  for (const Index i : kept) {
    out.positions.push_back(points.positions[i]);
    if (points.has_normals()) out.normals.push_back(points.normals[i]);
  }
  return out;
}

// What a cached payload of the closure depends on beside the encoding: the region, the levels it
// spans (the target's region sets every coarser level's closure) and whose levels it is of.
std::string closure_key(const StreamPlan& plan) {
  return region_key(LevelFilter{&*plan.region}) + " closure " +
         std::to_string(plan.last_points_level) + ".." + std::to_string(plan.target_level) +
         (plan.quantization.lossless() ? " stored" : " quantized");
}

}  // namespace

RegionClosure region_closure(const Model& model, const StreamRegion& region, int first,
                             int target) {
  RegionClosure out;
  out.first = first;
  out.kept.resize(std::size_t(target - first + 1));
  {
    const auto positions = model.positions_ptr(target);
    std::vector<Index>& inside = out.kept.back();
    for (std::size_t i = 0; i < positions->size(); ++i) {
      if (in_region((*positions)[i], region, 0)) inside.push_back(Index(i));
    }
  }
  std::vector<Vec3> centres;
  std::vector<Scalar> radius;
  for (int l = target; l > first; --l) {
    std::vector<Index>& kept = out.kept[std::size_t(l - first)];
    // kept holds A_l (the points whose normals must come out right): add their normals'
    // neighbourhoods, C_l.
    const auto positions = model.positions_ptr(l);
    balls_of(*positions, *model.normal_reach(l), kept, centres, radius);
    kept = sorted_union(kept, within_balls(*positions, centres, radius));
    // A_(l-1): what the synthesis of C_l reads.
    balls_of(*positions, *model.synthesis_reach(l), kept, centres, radius);
    out.kept[std::size_t(l - 1 - first)] =
        within_balls(*model.positions_ptr(l - 1), centres, radius);
  }
  return out;
}

DetailLevel details_subset(const DetailLevel& details, const std::vector<Index>& kept,
                           const std::vector<Index>& coarse_kept) {
  DetailLevel out;
  const bool tilde = details.has_delta_tilde();
  const bool fast = !details.fast_correction.empty();
  for (std::size_t j = 0; j < kept.size(); ++j) {
    const Index i = kept[j];
    const std::array<Index, 3>& t = details.triangles[i];
    out.triangles.push_back({local_index(coarse_kept, t[0]), local_index(coarse_kept, t[1]),
                             local_index(coarse_kept, t[2])});
    out.beta1.push_back(details.beta1[i]);
    out.beta2.push_back(details.beta2[i]);
    out.delta.push_back(details.delta[i]);
    if (tilde) out.delta_tilde.push_back(details.delta_tilde[i]);
    const auto c = std::lower_bound(details.corrected.begin(), details.corrected.end(), i);
    if (c != details.corrected.end() && *c == i) {
      const std::size_t k = std::size_t(c - details.corrected.begin());
      out.corrected.push_back(Index(j));
      out.correction.push_back(details.correction[k]);
      if (fast) out.fast_correction.push_back(details.fast_correction[k]);
    }
  }
  return out;
}

bool reaches_region_details(const Model& last, const Model& next, const StreamPlan& plan) {
  if (!plan.quantization.lossless() || last.anchor_level() != next.anchor_level()) return true;
  const int first = plan.last_points_level;
  const RegionClosure a = region_closure(last, *plan.region, first, plan.target_level);
  const RegionClosure b = region_closure(next, *plan.region, first, plan.target_level);
  if (a.kept != b.kept) return true;
  for (int l = first; l <= plan.target_level; ++l) {
    const auto pa = last.level_ptr(l);
    const auto pb = next.level_ptr(l);
    if (pa == pb) continue;
    for (const Index i : a.level(l)) {
      if (pa->positions[i] != pb->positions[i] || pa->normals[i] != pb->normals[i]) return true;
    }
  }
  return false;
}

Model quantized_client_model(const Model& model, const StreamPlan& plan,
                             const DetailsBudget& budget, PointSet first_level) {
  const Hierarchy& stored = model.hierarchy();
  auto h = std::make_shared<Hierarchy>();
  h->base = std::move(first_level);
  h->scaling = stored.scaling;
  h->mls = stored.mls;
  h->normal_k = stored.normal_k;
  h->details.resize(1);
  for (int l = plan.last_points_level + 1; l <= plan.target_level; ++l) {
    const DetailLevel& d = stored.details[std::size_t(l)];
    const wire::DetailEncoding e = ordered_details_encoding(model, plan, budget, d, l);
    h->details.push_back(
        wire::decode_details(wire::encode_details(d, e), model.point_count(l - 1)));
  }
  // Band b of the model is band b - first of this one (as StreamAssembler renumbers each level).
  SynthesisOptions options = plan.synthesis;
  std::vector<Scalar>& f = options.band_factors;
  f.erase(f.begin(), f.begin() + std::ptrdiff_t(std::min(
                                     std::size_t(plan.last_points_level), f.size())));
  return Model(std::move(h), std::move(options));
}

const PointSet& RegionDetailsSource::quantized_first_level(const PointsLevel& prepared) {
  if (!quantized_first_) {
    const StreamPlan& plan = context_.plan;
    const LevelPayload whole = points_.encode(prepared);
    quantized_first_ =
        plan.points_encoding == v1::LEVEL_ENCODING_DRACO
            ? wire::decode_points(whole.data)
            : wire::decode_raw_points(whole.data, whole.points, whole.has_normals,
                                      raw_precision(plan.points_encoding));
  }
  return *quantized_first_;
}

const RegionClosure& RegionDetailsSource::closure(const PointsLevel& prepared) {
  if (closure_) return *closure_;
  const StreamPlan& plan = context_.plan;
  const int first = plan.last_points_level;
  if (plan.quantization.lossless()) {
    closure_ = region_closure(context_.model, *plan.region, first, plan.target_level);
    return *closure_;
  }
  // The client's synthesis reads its quantized levels: the closure of those, made as it makes
  // them (a synthesis of levels first..target, held in the budget meanwhile).
  PointSet first_level = quantized_first_level(prepared);
  // The levels, their kd-trees and MLS caches, as an analysis holds them, beside the points
  // level's encoding that waits for the closure; the next payload's hold releases it.
  std::size_t points = 0;
  for (int l = first; l <= plan.target_level; ++l) points += context_.model.point_count(l);
  context_.payloads.hold(points * 400 +
                         level_encoding_bytes(plan, context_.model.point_count(first), false));
  const Model client =
      quantized_client_model(context_.model, plan, context_.budget, std::move(first_level));
  closure_ = region_closure(client, *plan.region, 0, plan.target_level - first);
  closure_->first = first;
  return *closure_;
}

std::optional<LevelPayload> RegionDetailsSource::payload(int level) {
  if (level == context_.plan.last_points_level) return points_payload(level);
  return details_payload(level);
}

std::optional<LevelPayload> RegionDetailsSource::points_payload(int level) {
  const std::optional<PointsLevel> prepared = points_.prepare(level);
  if (!prepared) return std::nullopt;
  prepared_ = *prepared;
  const StreamPlan& plan = context_.plan;
  const auto encode = [&] {
    const std::vector<Index>& kept = closure(*prepared).level(level);
    if (kept.empty()) return with_point_count(0, std::string());
    if (plan.quantization.lossless()) {
      const PointSet part = points_at(*prepared->points, kept);
      return with_point_count(kept.size(), encode_level_points(plan, *prepared, part));
    }
    // The values the whole stream's quantization gives the level, exactly: decoded from its
    // payload, sent as float64 Draco (or raw, as decoded).
    const PointSet part = points_at(quantized_first_level(*prepared), kept);
    if (plan.points_encoding != v1::LEVEL_ENCODING_DRACO) {
      return with_point_count(kept.size(), encode_level_points(plan, *prepared, part));
    }
    wire::PointEncoding exact;
    exact.precision = wire::Precision::kFloat64;
    return with_point_count(kept.size(), wire::encode_points(part, exact));
  };
  const std::string key = "details-region " + points_key(prepared->encoding) + " e" +
                          std::to_string(int(plan.points_encoding)) + " " +
                          closure_key(plan);
  const std::size_t work = level_encoding_bytes(plan, prepared->points->size(), false);
  LevelPayload out;
  out.level = level;
  out.encoding = plan.points_encoding;
  out.has_normals = prepared->with_normals;
  out.owner = context_.payloads.cached(level, key, work, encode);
  out.points = point_count_of(*out.owner);
  out.data = std::string_view(*out.owner).substr(kPointCountBytes);
  out.ready_ms = prepared->ready_ms;
  return out;
}

LevelPayload RegionDetailsSource::details_payload(int level) {
  const StreamPlan& plan = context_.plan;
  const DetailLevel& details = context_.model.hierarchy().details[std::size_t(level)];
  // The whole level's steps: each detail quantizes as in the whole stream.
  const wire::DetailEncoding encoding =
      ordered_details_encoding(context_.model, plan, context_.budget, details, level);
  const auto encode = [&] {
    const RegionClosure& c = closure(*prepared_);
    const DetailLevel part = details_subset(details, c.level(level), c.level(level - 1));
    if (part.size() == 0) return with_point_count(0, std::string());
    return with_point_count(part.size(), wire::encode_details(part, encoding));
  };
  const std::string key = "details-region " + details_key(encoding) + " " +
                          closure_key(plan);
  LevelPayload out;
  out.level = level;
  out.encoding = v1::LEVEL_ENCODING_DETAILS;
  out.owner = context_.payloads.cached(level, key, level_encoding_bytes(plan, details.size(), true),
                                       encode);
  out.points = point_count_of(*out.owner);
  out.data = std::string_view(*out.owner).substr(kPointCountBytes);
  out.ready_ms = context_.ms_since_start();
  return out;
}

}  // namespace mps::server
