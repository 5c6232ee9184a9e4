#include "multiscale.h"

#include <chrono>
#include <stdexcept>
#include <string>

#include "parallel.h"  // core/src: mps::detail::ScopedThreads

namespace mps::bench {
namespace {

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

/// Level l from level l-1: q_i = Psi(p_i^{l-1}) on S_{P^{l-1}}, p_i^l = q_i + d_i n(q_i). With
/// `target` (analysis) d_i = n(q_i)^T (target_i - q_i) is computed, rounded to float as stored,
/// and written to `encoded`; otherwise (synthesis) d_i is read from `stored`. Both paths apply
/// the float d_i, so synthesis reproduces analysis bit for bit.
PointSet step_up(int level, const PointSet& coarse, const MlsOptions& mls, const std::vector<Vec3>* target,
                 const std::vector<float>* stored, std::vector<float>* encoded,
                 std::vector<StageTime>& stages) {
  const std::size_t n = coarse.size();
  auto start = Clock::now();
  const MlsSurface surface(coarse, mls);
  add_stage(stages, "kd-tree", seconds_since(start));

  start = Clock::now();
  PointSet fine;
  fine.positions.resize(n);
  fine.normals.resize(n);
  if (encoded != nullptr) encoded->resize(n);
#pragma omp parallel for schedule(dynamic, 256)
  for (std::size_t i = 0; i < n; ++i) {
    const ProjectionResult q = surface.project(coarse.positions[i], ProjectionKind::kAlmostOrthogonal);
    float d;
    if (target != nullptr) {
      d = static_cast<float>(q.normal.dot((*target)[i] - q.point));
      (*encoded)[i] = d;
    } else {
      d = (*stored)[i];
    }
    fine.positions[i] = q.point + static_cast<Scalar>(d) * q.normal;
    fine.normals[i] = q.normal;
  }
  add_stage(stages, (target != nullptr ? "details level " : "project level ") + std::to_string(level),
            seconds_since(start));
  return fine;
}

}  // namespace

std::size_t MultiscaleRepresentation::bytes() const {
  std::size_t total = base.size() * 6 * sizeof(float);
  for (const auto& d : displacements) total += d.size() * sizeof(float);
  return total;
}

std::size_t MultiscaleRepresentation::elements() const {
  std::size_t total = base.size();
  for (const auto& d : displacements) total += d.size();
  return total;
}

MultiscaleAnalysis analyze_multiscale(const PointSet& input, const MultiscaleOptions& options) {
  if (!input.has_normals()) throw std::invalid_argument("analyze_multiscale: input needs normals");
  if (options.levels < 2) throw std::invalid_argument("analyze_multiscale: levels must be >= 2");
  const mps::detail::ScopedThreads threads(options.threads);
  const auto total_start = Clock::now();
  MultiscaleAnalysis result;
  const int finest = options.levels - 1;
  const std::size_t n = input.size();

  // Smoothing chain, fine to coarse: P^{l-1} = Psi(P^l) onto S_{Lambda^j(P^l)}, j = L - l + 1,
  // with the projection kind and options of our coarsen() (core/src/levels.cpp).
  std::vector<PointSet> levels(options.levels);
  levels[finest] = input;
  result.smoothing_set_points.assign(options.levels, 0);
  for (int l = finest; l >= 1; --l) {
    auto start = Clock::now();
    PointSet downsampled = levels[l];
    for (int j = 0; j < finest - l + 1; ++j) {
      downsampled = cluster_downsample(downsampled, options.clustering).centroids;
    }
    add_stage(result.stages, "downsample", seconds_since(start));
    result.smoothing_set_points[l - 1] = downsampled.size();

    start = Clock::now();
    const MlsSurface surface(downsampled, options.smoothing);
    PointSet& smoothed = levels[l - 1];
    smoothed.positions.resize(n);
    smoothed.normals.resize(n);
    const PointSet& fine = levels[l];
#pragma omp parallel for schedule(dynamic, 256)
    for (std::size_t i = 0; i < n; ++i) {
      const ProjectionResult q = surface.project(fine.positions[i], ProjectionKind::kAlmostOrthogonal);
      smoothed.positions[i] = q.point;
      smoothed.normals[i] = q.normal;
    }
    add_stage(result.stages, "smooth", seconds_since(start));
  }

  // Details, coarse to fine, against the reconstructed coarser level (closed loop).
  MultiscaleRepresentation& rep = result.representation;
  rep.base = levels[0];
  rep.displacements.assign(options.levels, {});
  PointSet current = rep.base;
  for (int l = 1; l <= finest; ++l) {
    current = step_up(l, current, options.mls, &levels[l].positions, nullptr, &rep.displacements[l],
                      result.stages);
    if (l < finest) levels[l] = PointSet{};  // release what is no longer needed
  }
  result.reconstructed = std::move(current);
  result.total_seconds = seconds_since(total_start);
  return result;
}

PointSet synthesize_multiscale(const MultiscaleRepresentation& representation,
                               const MultiscaleOptions& options, std::vector<StageTime>* stages) {
  const mps::detail::ScopedThreads threads(options.threads);
  std::vector<StageTime> local;
  PointSet current = representation.base;
  for (int l = 1; l < representation.level_count(); ++l) {
    current = step_up(l, current, options.mls, nullptr, &representation.displacements[l], nullptr,
                      local);
  }
  if (stages != nullptr) *stages = std::move(local);
  return current;
}

}  // namespace mps::bench
