// Version history, revert and eviction (issue 17 §1): the newest --keep-versions versions of each
// hierarchy can be read and reverted to, with a store or without; with a store, hierarchies the
// memory budget has no room for leave memory and come back from the store, bit for bit.
#include <gtest/gtest.h>

#include <csignal>
#include <cstring>
#include <string>
#include <vector>

#include "harness.h"
#include "logic.h"
#include "mps/io.h"
#include "mps/wire/convert.h"
#include "registry.h"
#include "shapes.h"
#include "store.h"

namespace mps::server {
namespace {

namespace fs = std::filesystem;

bool same_levels(const Model& a, const Model& b) {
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

grpc::StatusCode code_of(const std::function<void()>& f) {
  try {
    f();
  } catch (...) {
    return to_status(std::current_exception()).error_code();
  }
  return grpc::StatusCode::OK;
}

v1::EditRequest translation(double t) {
  v1::EditRequest edit;
  edit.mutable_affine()->set_level(0);
  Affine3x4 m = identity_affine();
  m(0, 3) = t;
  wire::to_proto(m, edit.mutable_affine()->mutable_transform());
  return edit;
}

class Versions : public ::testing::TestWithParam<bool> {  // parameter: with a store
 protected:
  static void SetUpTestSuite() {
    input_ = new PointSet(test::height_field(40, 0.1));
    v1::AnalysisOptions options;
    options.set_levels(3);
    options.set_min_level_points(100);
    analysed_ = new AnalysisOutcome(run_analysis(*input_, options));
  }
  static void TearDownTestSuite() {
    delete analysed_;
    delete input_;
  }
  void SetUp() override {
    dir_ = test::scratch_dir(GetParam() ? "versions-store" : "versions-memory");
    if (GetParam()) store_ = open_store("sqlite:" + (dir_ / "mps.db").string());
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

  static PointSet* input_;
  static AnalysisOutcome* analysed_;
  fs::path dir_;
  std::unique_ptr<Store> store_;
  Limits limits_;
};
PointSet* Versions::input_ = nullptr;
AnalysisOutcome* Versions::analysed_ = nullptr;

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
  if (!GetParam()) return;  // memory only: nothing survives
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
  if (!GetParam()) return;
  // With a store, the reverted version carries its analysis, so the first one may go.
  EXPECT_EQ(registry.install(id, 4, apply_edit(*models[2], translation(0.5)).model), 5u);
  EXPECT_EQ(registry.install(id, 5, apply_edit(*models[2], translation(0.6)).model), 6u);
  Registry restarted(limits_, store_.get());
  EXPECT_TRUE(same_levels(*restarted.snapshot(id, 4).model, *models[2]));
}

INSTANTIATE_TEST_SUITE_P(MemoryAndStore, Versions, ::testing::Bool(),
                         [](const auto& info) { return info.param ? "Store" : "Memory"; });

// With a store, a memory budget too small for every hierarchy at once evicts the least recently
// used ones; each reads back bit for bit on its next use, and the budget holds.
TEST(Eviction, HierarchiesTheBudgetHasNoRoomForReloadFromTheStore) {
  const fs::path dir = test::scratch_dir("eviction");
  auto store = open_store("sqlite:" + (dir / "mps.db").string());
  const PointSet input = test::height_field(40, 0.1);
  v1::AnalysisOptions options;
  options.set_levels(3);
  options.set_min_level_points(100);
  const AnalysisOutcome analysed = run_analysis(input, options);
  const std::size_t one = model_bytes(*analysed.model) + 2 * input.size() * sizeof(Vec3);
  Limits limits;
  limits.memory_budget_bytes = 3 * one;  // room for about 3 of the 6
  Registry registry(limits, store.get());
  std::vector<std::string> ids;
  std::vector<std::shared_ptr<const Model>> models;
  for (int i = 0; i < 6; ++i) {
    std::string name = "m";  // appended: GCC 12 warns about "m" + to_string (bug 105329)
    name += std::to_string(i);
    ids.push_back(registry.add(name, input));
    const std::shared_ptr<const Model> model =
        apply_edit(*analysed.model, translation(0.1 * (i + 1))).model;
    models.push_back(model);
    registry.install(ids.back(), 0, model,
                     std::nullopt, registry.budget().reserve(model_bytes(*model), "a model"));
    EXPECT_LE(registry.budget().used(), limits.memory_budget_bytes) << "after " << i;
  }
  std::size_t evicted = 0;
  for (const EntryView& v : registry.list()) evicted += v.held_bytes == 0;
  EXPECT_GT(evicted, 0u);
  for (int i = 0; i < 6; ++i) {
    EXPECT_TRUE(same_levels(*registry.snapshot(ids[std::size_t(i)]).model, *models[std::size_t(i)]))
        << ids[std::size_t(i)];
    EXPECT_LE(registry.budget().used(), limits.memory_budget_bytes);
  }
  std::cerr << "a budget of " << limits.memory_budget_bytes << " bytes for 6 models of about "
            << one << " each\n";
  // Without a store there is nothing to evict to: the fourth or so is refused.
  Registry memory_only(limits);
  grpc::StatusCode refused = grpc::StatusCode::OK;
  for (int i = 0; i < 6 && refused == grpc::StatusCode::OK; ++i) {
    refused = code_of([&] {
      const std::string id = memory_only.add("m", input);
      memory_only.install(id, 0, models[std::size_t(i)], std::nullopt,
                          memory_only.budget().reserve(model_bytes(*models[std::size_t(i)]),
                                                       "a model"));
    });
  }
  EXPECT_EQ(refused, grpc::StatusCode::RESOURCE_EXHAUSTED);
  fs::remove_all(dir);
}

// The CLI end to end: fetch/info/export --version, revert, and the versions after kill -9.
TEST(ServerProcess, VersionsAndRevertThroughTheClientSurviveKill9) {
  const auto dir = test::scratch_dir("versions-e2e");
  const std::vector<std::string> flags = {"--store", "sqlite:" + (dir / "mps.db").string(),
                                          "--keep-versions", "3"};
  const std::string model = (dir / "m.ply").string();
  write_point_set(model, test::height_field(50, 0.1));
  const auto file = [&](const std::string& name) { return (dir / name).string(); };
  std::string id;
  {
    test::Server server(dir, flags, "first");
    test::Client client(server, dir);
    id = client.ok({"upload", model})["id"].str();
    client.ok({"analyze", id, "--levels", "3", "--min-points", "50"});
    client.ok({"fetch", id, "--out", file("v1.drc"), "--lossless"});
    client.ok({"deform", id, "--level", "0", "--transform", "1,0,0,0.1,0,1,0,0,0,0,1,0"});
    client.ok({"fetch", id, "--out", file("v2.drc"), "--lossless"});
    client.ok({"scale", id, "--factors", "1,2"});
    client.ok({"fetch", id, "--out", file("v3.drc"), "--lossless"});
    // Older versions read back as they were, in both modes.
    client.ok({"fetch", id, "--version", "1", "--out", file("v1again.drc"), "--lossless"});
    EXPECT_TRUE(test::slurp(file("v1.drc")) == test::slurp(file("v1again.drc")));
    client.ok({"fetch", id, "--version", "2", "--mode", "details", "--out",
               file("v2details.drc"), "--lossless"});
    EXPECT_TRUE(test::slurp(file("v2.drc")) == test::slurp(file("v2details.drc")));
    EXPECT_EQ(client.ok({"info", id, "--version", "2"})["version"].integer(), 2);
    EXPECT_EQ(client.ok({"info", id})["oldest_version"].integer(), 1);
    // Undo the scale: version 4 equals version 2.
    const test::JsonValue revert = client.ok({"revert", id, "--to-version", "2"});
    EXPECT_EQ(revert["version"].integer(), 4);
    client.ok({"fetch", id, "--out", file("v4.drc"), "--lossless"});
    EXPECT_TRUE(test::slurp(file("v2.drc")) == test::slurp(file("v4.drc")));
    EXPECT_EQ(client.ok({"info", id})["oldest_version"].integer(), 2);
    // Errors: a version no longer held, a stale expectation, a revert to nothing.
    const test::Result gone = client.run({"fetch", id, "--version", "1", "--out", file("x.drc")});
    EXPECT_NE(gone.code, 0);
    EXPECT_NE(gone.err.find("FAILED_PRECONDITION"), std::string::npos) << gone.err;
    const test::Result stale =
        client.run({"revert", id, "--to-version", "3", "--expect-version", "3"});
    EXPECT_NE(stale.err.find("ABORTED"), std::string::npos) << stale.err;
    const test::Result zero = client.run({"revert", id, "--to-version", "0"});
    EXPECT_NE(zero.err.find("INVALID_ARGUMENT"), std::string::npos) << zero.err;
    // Reverting to the current version creates none.
    EXPECT_EQ(client.ok({"revert", id, "--to-version", "4"})["version"].integer(), 4);
    server.process().signal(SIGKILL);
    EXPECT_EQ(server.process().wait(), 128 + SIGKILL);
  }
  test::Server server(dir, flags, "second");
  test::Client client(server, dir);
  EXPECT_EQ(client.ok({"info", id})["oldest_version"].integer(), 2);
  client.ok({"fetch", id, "--version", "3", "--out", file("v3after.drc"), "--lossless"});
  EXPECT_TRUE(test::slurp(file("v3.drc")) == test::slurp(file("v3after.drc")));
  client.ok({"export", id, "--version", "2", "--out", file("v2.ply")});
  EXPECT_EQ(read_point_set(file("v2.ply")).size(), read_point_set(file("v2.drc")).size());
  fs::remove_all(dir);
}

}  // namespace
}  // namespace mps::server
