#include "stream_level_encoding.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>

#include "mps/wire/detail_order.h"

namespace mps::server {
namespace {

Scalar half_step(Scalar side, int bits) {
  return 0.5 * side / Scalar((std::uint64_t(1) << bits) - 1);
}

// Grouped details (details mode with any_order) are encoded in closed loop against the levels as
// the client holds them (wire::encode_bounded_details), so a level's error does not ride on into
// the next: each level gets a bound of its own. The target level's is what one Draco download at
// position_bits has (half a quantization step of its box, per coordinate); a coarser level gets
// the bits of points mode's spacing_relative (the same error relative to its point spacing).
// Position bits of the base level beyond its spacing bits.
constexpr int kGroupedBaseExtraBits = 1;

int spacing_bits(const Model& model, const StreamPlan& plan, int level) {
  const double ratio =
      double(model.point_count(plan.target_level)) / double(model.point_count(level));
  return std::max(
      1, plan.points.position_bits - int(std::lround(0.5 * std::log2(std::max(ratio, 1.0)))));
}

}  // namespace

DetailsBudget details_budget(const Model& model, const StreamPlan& plan) {
  DetailsBudget out;
  out.level_rms.assign(std::size_t(model.level_count()), 0);
  if (plan.mode != v1::TRANSFER_MODE_DETAILS || plan.details.lossless || plan.detail_bits != 0 ||
      plan.target_level <= plan.last_points_level) {
    return out;
  }
  const Scalar target =
      half_step(bounding_box(*model.positions_ptr(plan.target_level)).largest_side(),
                plan.points.position_bits);
  const Scalar variance = target * target;
  Scalar total = 0;
  for (int l = plan.last_points_level; l <= plan.target_level; ++l) {
    total += Scalar(model.point_count(l));
  }
  const PointSet& base = model.level(plan.last_points_level);
  const Scalar base_side = bounding_box(base.positions).largest_side();
  const Scalar base_rms = std::sqrt(variance * Scalar(base.size()) / total);
  int bits = plan.points.position_bits;
  while (bits < kMaxQuantizationBits && half_step(base_side, bits) > base_rms) ++bits;
  out.base_bits = bits;
  // The MLS surfaces of synthesis weigh the base's normals: an angular error theta moves the
  // surface by about theta times the neighbourhood's size, so normals get about the position
  // precision too (measured: 10-bit normals tripled the error of the first detail level).
  out.normal_bits = std::min(bits - 2, kMaxQuantizationBits);
  const Scalar base_error = half_step(base_side, bits);
  const Scalar left = std::max(variance - base_error * base_error, 0.01 * variance);
  const Scalar detail_points = total - Scalar(base.size());
  for (int l = plan.last_points_level + 1; l <= plan.target_level; ++l) {
    out.level_rms[std::size_t(l)] = std::sqrt(left * Scalar(model.point_count(l)) / detail_points);
  }
  return out;
}

wire::PointEncoding points_level_encoding(const Model& model, const StreamPlan& plan,
                                          const DetailsBudget& budget, int level,
                                          std::size_t points) {
  wire::PointEncoding encoding = plan.points;
  if (plan.spacing_relative && level < plan.target_level) {
    // Spacing grows as 1/sqrt(points) on a surface: half a bit less per doubling of it.
    const double ratio = double(model.point_count(plan.target_level)) / double(points);
    const int fewer = int(std::lround(0.5 * std::log2(std::max(ratio, 1.0))));
    encoding.position_bits = std::max(1, encoding.position_bits - fewer);
  }
  if (level == plan.last_points_level && budget.base_bits > 0 && !plan.grouped_details) {
    encoding.position_bits = budget.base_bits;
    encoding.normal_bits = std::max(encoding.normal_bits, budget.normal_bits);
  }
  if (level == plan.last_points_level && plan.grouped_details &&
      plan.target_level > plan.last_points_level) {
    // The closed loop corrects what the base's error does to the next level, but a finer base
    // leaves fewer points to correct; its normals weigh in every MLS surface built on it.
    encoding.position_bits =
        std::min(kMaxQuantizationBits, spacing_bits(model, plan, level) + kGroupedBaseExtraBits);
    encoding.normal_bits = std::max(encoding.normal_bits, std::min(encoding.position_bits - 2, 20));
  }
  return encoding;
}

wire::DetailEncoding ordered_details_encoding(const Model& model, const StreamPlan& plan,
                                              const DetailsBudget& budget,
                                              const DetailLevel& details, int level) {
  wire::DetailEncoding encoding = plan.details;
  if (!encoding.lossless) {
    const wire::DetailEncoding steps =
        plan.detail_bits != 0
            ? wire::detail_encoding_for_bits(details, plan.detail_bits)
            : wire::matched_detail_encoding(details, model.level(level - 1),
                                            model.hierarchy().scaling, budget.level_rms[level]);
    encoding.beta_step = steps.beta_step;
    encoding.delta_step = steps.delta_step;
    encoding.tilde_step = steps.tilde_step;
  }
  // The exact variant starts Eq. 15 from delta_tilde when it is stored: send it too, or the
  // client's intersection starts elsewhere (and may end on another sheet).
  encoding.with_delta_tilde = plan.details.with_delta_tilde || details.has_delta_tilde();
  return encoding;
}

Scalar grouped_bound(const Model& model, const StreamPlan& plan, int level) {
  const int bits = spacing_bits(model, plan, level);
  return half_step(bounding_box(*model.positions_ptr(level)).largest_side(), bits);
}

std::string points_key(const wire::PointEncoding& e) {
  char buf[96];
  std::snprintf(buf, sizeof buf, "points p%d b%d n%d s%d %s %s", int(e.precision), e.position_bits,
                e.normal_bits, e.speed, e.with_normals ? "+normals" : "-normals",
                e.any_order ? "any-order" : "ordered");
  std::string key = buf;
  if (!e.attributes.empty()) {
    key += " a" + std::to_string(e.attribute_bits);
    for (const std::string& name : e.attributes) key += " " + name;
  }
  return key;
}

std::string details_key(const wire::DetailEncoding& e) {
  char buf[160];
  std::snprintf(buf, sizeof buf, "details %s b%a d%a t%a %s", e.lossless ? "lossless" : "quantized",
                e.beta_step, e.delta_step, e.tilde_step, e.with_delta_tilde ? "+tilde" : "-tilde");
  return buf;
}

}  // namespace mps::server
