#include "mps/stats.h"

namespace mps {

DetailOutcomeCounts& DetailOutcomeCounts::operator+=(const DetailOutcomeCounts& o) {
  converged += o.converged;
  damped += o.damped;
  jittered += o.jittered;
  gave_up += o.gave_up;
  outside_triangle += o.outside_triangle;
  boundary_case += o.boundary_case;
  sphere_retry += o.sphere_retry;
  projection_failed += o.projection_failed;
  robust_solve += o.robust_solve;
  alternative_triangle += o.alternative_triangle;
  projection_rescued += o.projection_rescued;
  exhaustive_triangle += o.exhaustive_triangle;
  corrected += o.corrected;
  return *this;
}

void add_stage(std::vector<StageTime>& stages, const std::string& stage, double seconds) {
  for (StageTime& s : stages) {
    if (s.stage == stage) {
      s.seconds += seconds;
      return;
    }
  }
  stages.push_back({stage, seconds});
}

DetailOutcomeCounts AnalysisStats::totals() const {
  DetailOutcomeCounts sum;
  for (const LevelStats& level : levels) sum += level.outcomes;
  return sum;
}

}  // namespace mps
