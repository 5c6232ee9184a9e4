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
  std::string build(Registry& registry, int versions,
                    std::vector<std::shared_ptr<const Model>>* models,
                    std::string_view tenant = kDefaultTenant) {
    const std::string id = registry.add("v", *input_, tenant);
    models->assign(1, nullptr);
    registry.install(id, 0, analysed_->model, analysed_->stats);
    models->push_back(analysed_->model);
    for (int v = 2; v <= versions; ++v) {
      EditOutcome edit = apply_edit(*models->back(), test::translation_of_level0(0.01 * v));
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
  EXPECT_EQ(registry.install(id, 4, apply_edit(*models[2], test::translation_of_level0(0.5)).model),
            5u);
  EXPECT_EQ(registry.install(id, 5, apply_edit(*models[2], test::translation_of_level0(0.6)).model),
            6u);
  Registry restarted(limits_, store_.get());
  EXPECT_TRUE(same_levels(*restarted.snapshot(id, 4).model, *models[2]));
}

// A tenant of this test alone (the PostgreSQL store is shared by the suite's tests).
inline std::string test_tenant() {
  return ::testing::UnitTest::GetInstance()->current_test_info()->name();
}

// What Info and List answer of a view, without the bytes held in memory (which a restart resets).
inline std::string described(const EntryView& view, bool with_analysis) {
  v1::HierarchyInfo info;
  fill_info(view, &info, with_analysis);
  info.clear_held_bytes();
  return info.DebugString();
}

// After a restart on a store, Info has the analysis statistics again, and List answers every
// field it answered before from the stored summaries, without reading a model into memory.
TEST_P(Versions, AfterARestartInfoHasTheStatisticsAndListReadsNoModel) {
  if (!store_) GTEST_SKIP() << "memory only: nothing survives";
  const std::string tenant = test_tenant();
  std::vector<std::shared_ptr<const Model>> models;
  std::string id;
  std::vector<std::string> listed_before;
  std::string info_before;
  {
    Registry registry(limits_, store_.get());
    id = build(registry, 3, &models, tenant);
    registry.add("raw", test::sphere(300), tenant);  // not analysed
    for (const EntryView& v : registry.list(tenant)) listed_before.push_back(described(v, false));
    info_before = described(registry.view(id), true);
    ASSERT_NE(info_before.find("analysis {"), std::string::npos) << info_before;
  }
  Registry restarted(limits_, store_.get());
  const std::vector<EntryView> listed = restarted.list(tenant);
  EXPECT_EQ(restarted.budget().used(), 0u) << "List read models into memory";
  ASSERT_EQ(listed.size(), listed_before.size());
  for (std::size_t i = 0; i < listed.size(); ++i) {
    EXPECT_EQ(listed[i].input, nullptr);
    EXPECT_GT(listed[i].stored_bytes, 0u);
    EXPECT_TRUE(listed[i].damage.empty()) << listed[i].damage;
    EXPECT_EQ(described(listed[i], false), listed_before[i]);
  }
  // Info reads the hierarchy, statistics included, as they were.
  EXPECT_EQ(described(restarted.view(id), true), info_before);
  EXPECT_GT(restarted.budget().used(), 0u);
  // Evicted again, List still answers from the summary.
  EXPECT_EQ(described(restarted.list(tenant)[0], false), listed_before[0]);
}

// The byte quota at the registry: an analysis that would take the tenant over it is refused and
// changes nothing; another tenant is not held by it; with a store, the count survives a restart.
TEST_P(Versions, AByteQuotaRefusesAVersionOverItAndChangesNothing) {
  const std::string tenant = test_tenant();
  std::string id;
  std::uint64_t kept = 0;
  {
    Registry measure(limits_, store_.get());
    id = measure.add("v", *input_, tenant);
    kept = measure.tenant_bytes(tenant);
    ASSERT_GT(kept, 0u);
  }
  if (!store_) id.clear();  // memory only: the measure is gone, add it again below
  Limits limits = limits_;
  limits.max_tenant_bytes = kept + kept / 4;  // room for the input, not for its analysis
  Registry registry(limits, store_.get());
  if (id.empty()) id = registry.add("v", *input_, tenant);
  EXPECT_EQ(registry.tenant_bytes(tenant), kept);
  std::string message;
  try {
    registry.install(id, 0, analysed_->model, analysed_->stats);
    ADD_FAILURE() << "an analysis over the quota was installed";
  } catch (const ServiceError& e) {
    EXPECT_EQ(e.code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
    EXPECT_EQ(e.info().limit(), "max-tenant-mb");
    message = e.what();
  }
  EXPECT_NE(message.find("tenant '" + tenant + "'"), std::string::npos) << message;
  EXPECT_NE(message.find("version 1 of '" + id + "'"), std::string::npos) << message;
  EXPECT_EQ(registry.view(id).snapshot.version, 0u);
  EXPECT_EQ(registry.tenant_bytes(tenant), kept);
  EXPECT_EQ(code_of([&] { registry.add("w", *input_, tenant); }),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_EQ(registry.list(tenant).size(), 1u);
  // Another tenant has its own quota.
  EXPECT_NO_THROW(registry.add("w", *input_, tenant + "-other"));
  if (!store_) return;
  Registry restarted(limits, store_.get());
  EXPECT_EQ(restarted.tenant_bytes(tenant), kept);
  EXPECT_EQ(code_of([&] { restarted.install(id, 0, analysed_->model, analysed_->stats); }),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_EQ(restarted.view(id).snapshot.version, 0u);
}

}  // namespace mps::server
