#pragma once
// One analysed model for the service tests: the analysis is the slow part, so each size is
// analysed once per test binary and shared by every suite that asks for it.

#include <cstddef>
#include <map>
#include <memory>
#include <mutex>

#include "logic.h"
#include "mps/point_set.h"
#include "mps/wire/convert.h"
#include "shapes.h"

namespace mps::test {

struct AnalysedModel {
  PointSet input;
  server::AnalysisOutcome outcome;
};

/// height_field(n, 0.1) (n x n points) analysed into 3 levels of at least 100 points each, as
/// server::run_analysis does it; computed on first use, then shared (never freed).
inline const AnalysedModel& analysed_height_field(std::size_t n) {
  static std::mutex mutex;
  static std::map<std::size_t, std::unique_ptr<const AnalysedModel>> models;
  std::lock_guard lock(mutex);
  auto& model = models[n];
  if (!model) {
    PointSet input = height_field(n, 0.1);
    v1::AnalysisOptions options;
    options.set_levels(3);
    options.set_min_level_points(100);
    server::AnalysisOutcome outcome = server::run_analysis(input, options);
    model =
        std::make_unique<const AnalysedModel>(AnalysedModel{std::move(input), std::move(outcome)});
  }
  return *model;
}

/// An Edit (id and expected version left to the caller) translating level 0 by `t` along x.
inline v1::EditRequest translation_of_level0(double t) {
  v1::EditRequest edit;
  edit.mutable_affine()->set_level(0);
  Affine3x4 m = identity_affine();
  m(0, 3) = t;
  wire::to_proto(m, edit.mutable_affine()->mutable_transform());
  return edit;
}

}  // namespace mps::test
