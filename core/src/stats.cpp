#include "mps/stats.h"

namespace mps {

DetailOutcomeCounts& DetailOutcomeCounts::operator+=(const DetailOutcomeCounts& o) {
#define MPS_OUTCOME_ADD(name) name += o.name;
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_ADD)
#undef MPS_OUTCOME_ADD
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
