#pragma once
// The version history of a registry over each store backend (issue 17 §1, issue 18): the newest
// keep_versions versions read back bit for bit, reverts, a revert past a re-analysis, restarts.
// versions_test.cpp instantiates it without a store and on SQLite, cluster_test.cpp on
// PostgreSQL: the backends must agree.
#include <gtest/gtest.h>

#include <cstring>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "analysed.h"
#include "harness.h"
#include "logic.h"
#include "mps/wire/convert.h"
#include "registry.h"
#include "shapes.h"
#include "store.h"

namespace mps::server {

namespace fs = std::filesystem;

inline bool same_levels(const Model& a, const Model& b) {
  if (a.level_count() != b.level_count()) return false;
  for (int l = 0; l < a.level_count(); ++l) {
    const PointSet& p = a.level(l);
    const PointSet& q = b.level(l);
    if (p.size() != q.size() || p.normals.size() != q.normals.size()) return false;
    if (std::memcmp(p.positions.data(), q.positions.data(), p.size() * sizeof(Vec3)) != 0 ||
        std::memcmp(p.normals.data(), q.normals.data(), p.normals.size() * sizeof(Vec3)) != 0) {
      return false;
    }
  }
  return true;
}

inline grpc::StatusCode code_of(const std::function<void()>& f) {
  try {
    f();
  } catch (...) {
    return to_status(std::current_exception()).error_code();
  }
  return grpc::StatusCode::OK;
}

inline v1::EditRequest translation(double t) {
  v1::EditRequest edit;
  edit.mutable_affine()->set_level(0);
  Affine3x4 m = identity_affine();
  m(0, 3) = t;
  wire::to_proto(m, edit.mutable_affine()->mutable_transform());
  return edit;
}

/// The store a Versions test runs on: "memory" (none), "sqlite", or "postgresql" (at the URL
/// postgres_store_url() answers, set by the binary that instantiates it).
inline std::function<std::string()> postgres_store_url;

class Versions : public ::testing::TestWithParam<std::string> {
 protected:
  static void SetUpTestSuite() {
    const test::AnalysedModel& shared = test::analysed_height_field(40);
    input_ = &shared.input;
    analysed_ = &shared.outcome;
  }
  void SetUp() override {
    dir_ = test::scratch_dir("versions-" + GetParam());
    if (GetParam() == "sqlite") store_ = open_store("sqlite:" + (dir_ / "mps.db").string());
    if (GetParam() == "postgresql") {
      if (!postgres_store_url) GTEST_SKIP() << "no PostgreSQL (see cluster_test)";
      store_ = open_store(postgres_store_url());
    }
    limits_.keep_versions = 3;
  }
  void TearDown() override { fs::remove_all(dir_); }

  // Analyses (version 1), then edits up to version `versions`; models[v] is version v.
  std::string build(Registry& registry, int versions, std::vector<std::shared_ptr<const Model>>* models) {
    const std::string id = registry.add("v", *input_);
    models->assign(1, nullptr);
    registry.install(id, 0, analysed_->model, analysed_->stats);
    models->push_back(analysed_->model);
    for (int v = 2; v <= versions; ++v) {
      EditOutcome edit = apply_edit(*models->back(), translation(0.01 * v));
      models->push_back(edit.model);
      EXPECT_EQ(registry.install(id, std::uint64_t(v - 1), edit.model), std::uint64_t(v));
    }
    return id;
  }

  static inline const PointSet* input_ = nullptr;
  static inline const AnalysisOutcome* analysed_ = nullptr;
  fs::path dir_;
  std::unique_ptr<Store> store_;
  Limits limits_;
};

TEST_P(Versions, TheNewestKeepVersionsReadBackBitForBitAndOlderOnesAreNotHeld) {
  Registry registry(limits_, store_.get());
  std::vector<std::shared_ptr<const Model>> models;
  const std::string id = build(registry, 5, &models);
  EXPECT_EQ(registry.view(id).oldest_version, 3u);
  for (std::uint64_t v = 3; v <= 5; ++v) {
    const Snapshot s = registry.snapshot(id, v);
    EXPECT_EQ(s.version, v);
    EXPECT_TRUE(same_levels(*s.model, *models[v])) << "version " << v;
  }
  for (std::uint64_t v : {1u, 2u, 6u}) {
    EXPECT_EQ(code_of([&] { registry.snapshot(id, v); }), grpc::StatusCode::FAILED_PRECONDITION)
        << "version " << v;
  }
  // Info of an older version describes it.
  EXPECT_EQ(registry.view(id, 4).snapshot.version, 4u);
}

TEST_P(Versions, ARevertMakesANewVersionEqualToTheOldOneAndSurvivesARestart) {
  std::vector<std::shared_ptr<const Model>> models;
  std::string id;
  {
    Registry registry(limits_, store_.get());
    id = build(registry, 4, &models);
    const Snapshot old = registry.snapshot(id, 2);
    EXPECT_EQ(registry.install(id, 4, old.model), 5u);
    EXPECT_TRUE(same_levels(*registry.snapshot(id).model, *models[2]));
    // The reverted version's predecessor is still there to undo the undo.
    EXPECT_TRUE(same_levels(*registry.snapshot(id, 4).model, *models[4]));
  }
  if (!store_) return;  // memory only: nothing survives
  Registry restarted(limits_, store_.get());
  EXPECT_EQ(restarted.view(id).oldest_version, 3u);
  EXPECT_TRUE(same_levels(*restarted.snapshot(id).model, *models[2]));
  EXPECT_TRUE(same_levels(*restarted.snapshot(id, 3).model, *models[3]));
  EXPECT_EQ(code_of([&] { restarted.snapshot(id, 2); }), grpc::StatusCode::FAILED_PRECONDITION);
}

TEST_P(Versions, ARevertPastAReanalysisBringsTheOldAnalysisBack) {
  Registry registry(limits_, store_.get());
  std::vector<std::shared_ptr<const Model>> models;
  const std::string id = build(registry, 2, &models);
  v1::AnalysisOptions options;
  options.set_levels(2);
  options.set_min_level_points(100);
  const AnalysisOutcome again = run_analysis(*input_, options);
  EXPECT_EQ(registry.install(id, 2, again.model, again.stats), 3u);
  EXPECT_EQ(registry.snapshot(id).model->level_count(), 2);
  const Snapshot old = registry.snapshot(id, 2);
  EXPECT_EQ(old.model->level_count(), 3);
  EXPECT_EQ(registry.install(id, 3, old.model), 4u);
  EXPECT_TRUE(same_levels(*registry.snapshot(id).model, *models[2]));
  EXPECT_FALSE(registry.view(id).analysis.has_value());  // the statistics were of the other one
  if (!store_) return;
  // With a store, the reverted version carries its analysis, so the first one may go.
  EXPECT_EQ(registry.install(id, 4, apply_edit(*models[2], translation(0.5)).model), 5u);
  EXPECT_EQ(registry.install(id, 5, apply_edit(*models[2], translation(0.6)).model), 6u);
  Registry restarted(limits_, store_.get());
  EXPECT_TRUE(same_levels(*restarted.snapshot(id, 4).model, *models[2]));
}

}  // namespace mps::server
