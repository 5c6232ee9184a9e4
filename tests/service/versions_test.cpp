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
#include "versions_suite.h"

namespace mps::server {
namespace {

INSTANTIATE_TEST_SUITE_P(Backends, Versions, ::testing::Values("memory", "sqlite"),
                         [](const auto& info) { return info.param; });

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
        apply_edit(*analysed.model, test::translation_of_level0(0.1 * (i + 1))).model;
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
