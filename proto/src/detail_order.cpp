#include "mps/wire/detail_order.h"

#include <algorithm>
#include <numeric>
#include <string>

#include "mps/error.h"

namespace mps::wire {

GroupedDetails group_by_t0(const DetailLevel& details,
                           const std::vector<Index>& coarse_new_index) {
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

std::size_t drop_unneeded_delta_tilde(DetailLevel& details, const PointSet& coarse,
                                      const std::vector<Vec3>& expected,
                                      const Hierarchy& synthesis, Scalar tolerance) {
  if (!details.has_delta_tilde()) return 0;
  if (expected.size() != details.size()) {
    throw InvalidInput("drop_unneeded_delta_tilde: expected positions of another level size");
  }
  Hierarchy step;
  step.scaling = synthesis.scaling;
  step.mls = synthesis.mls;
  step.normal_k = synthesis.normal_k;
  step.base = coarse;
  step.details.resize(2);
  step.details[1] = details;
  std::fill(step.details[1].delta_tilde.begin(), step.details[1].delta_tilde.end(), 0.0f);
  const std::vector<PointSet> from_r = synthesize_levels(step, 0, step.base, {}, 1);
  std::size_t kept = 0;
  for (std::size_t i = 0; i < details.size(); ++i) {
    if ((from_r.front().positions[i] - expected[i]).norm() <= tolerance) {
      details.delta_tilde[i] = 0;
    } else {
      ++kept;
    }
  }
  return kept;
}

}  // namespace mps::wire
