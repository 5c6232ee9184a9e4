#pragma once
// Issue 27: AddPoints and ErasePoints through an in-process server, on each store backend
// (points_change_test.cpp: none and SQLite; cluster_test.cpp: PostgreSQL): the finest level is exactly what was added minus what was erased (as sorted point sets),
// adds commute as sets, followers see every change, Revert undoes one, a restart keeps it, the
// refusals change nothing, and the byte quota counts added points. The levels of a new version
// are checked as every analysis is: synthesis rebuilds them, and the depth rules hold.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <functional>
#include <limits>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <unistd.h>
#include <vector>

#include "logic.h"
#include "tile_outputs.h"
#include "mps/hierarchy.h"
#include "mps/io.h"
#include "mps/wire/codec.h"
#include "registry.h"
#include "shapes.h"
#include "store.h"
#include "upload_server.h"

namespace mps::server {

// points_change.h's (not included: its struct PointsChange would clash with the fixture's name).
v1::AnalysisOptions reanalysis_options(const Model& model,
                                       const std::optional<AnalysisStats>& stats,
                                       std::uint64_t default_tile_points);

/// The PostgreSQL store's URL for a PointsChange test on "postgresql" (set by cluster_test).
inline std::function<std::string()> points_change_postgres_url;

namespace points_change_test {

namespace fs = std::filesystem;

inline fs::path scratch(const std::string& name) {
  const fs::path dir = fs::temp_directory_path() /
                       ("mps-" + name + "-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  return dir;
}

using Sorted = std::vector<std::array<double, 3>>;

// The positions of `points` as a sorted set, bit for bit.
inline Sorted sorted(const std::vector<Vec3>& positions) {
  Sorted out;
  out.reserve(positions.size());
  for (const Vec3& p : positions) out.push_back({p.x(), p.y(), p.z()});
  std::sort(out.begin(), out.end());
  return out;
}

inline Sorted sorted_union(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  std::vector<Vec3> all = a;
  all.insert(all.end(), b.begin(), b.end());
  return sorted(all);
}

// A patch of `n` x `n` points on the plane z = `z` over [x0, x0 + 0.4] x [-0.2, 0.2]: a scan
// beside or above the height field (whose z stays within +-0.1).
inline PointSet patch(std::size_t n, double x0, double z) {
  PointSet out;
  for (std::size_t i = 0; i < n; ++i) {
    for (std::size_t j = 0; j < n; ++j) {
      out.positions.emplace_back(x0 + 0.4 * double(i) / double(n - 1),
                                 -0.2 + 0.4 * double(j) / double(n - 1), z);
      out.normals.emplace_back(0, 0, 1);
    }
  }
  return out;
}

class PointsChange : public ::testing::TestWithParam<std::string> {
 protected:
  void SetUp() override {
    dir_ = scratch("points-change-" + GetParam());
    limits_.keep_versions = 8;
    // Two tiles at once: a change's result must still be bit for bit a fresh analysis's, which
    // AnAddComputesOnlyTheTilesItTouches makes one tile after another.
    limits_.tile_threads = 2;
    if (GetParam() == "postgresql" && !points_change_postgres_url) {
      GTEST_SKIP() << "no PostgreSQL (see cluster_test)";
    }
    open();
  }
  void TearDown() override {
    // The shared PostgreSQL store outlives the test: leave none of its hierarchies there for the
    // suites that follow (they count the tenant's).
    if (server_ && GetParam() == "postgresql") {
      for (const EntryView& view : registry().list("alice")) registry().remove(view.id);
    }
    server_.reset();
    store_.reset();
    fs::remove_all(dir_);
  }
  void open() {
    server_.reset();
    store_.reset();
    if (GetParam() == "sqlite") store_ = open_store("sqlite:" + (dir_ / "mps.db").string());
    if (GetParam() == "postgresql") store_ = open_store(points_change_postgres_url());
    server_ = std::make_unique<Uploads>(limits_, store_.get());
  }
  Registry& registry() { return server_->registry(); }
  v1::Mps::Stub& stub() { return server_->stub(); }

  // An analysed height field of n x n points (version 1), tiled with `tile_points` (0: whole).
  std::string analysed(std::size_t n = 40, std::uint64_t tile_points = 0,
                       PointSet input = {}) {
    if (input.empty()) input = test::height_field(n);
    std::string id;
    EXPECT_TRUE(server_->upload(input, kAlice, &id).ok());
    v1::AnalysisOptions options;
    options.set_tile_points(tile_points);
    AnalysisOutcome outcome = run_analysis(registry().view(id).input ? *registry().view(id).input
                                                                     : input,
                                           options);
    registry().install(id, 0, outcome.model, outcome.stats);
    return id;
  }

  const PointSet& finest(const std::string& id, std::uint64_t version = 0) {
    keep_ = registry().snapshot(id, version);
    return keep_.model->level(keep_.model->level_count() - 1);
  }

  grpc::Status add(const std::string& id, const PointSet& scan, v1::PointsChangeResponse* out,
                   std::uint64_t expected = 0, const std::string& token = kAlice) {
    return send_add(id, wire::encode_points(scan, {.precision = wire::Precision::kFloat64}),
                    v1::PAYLOAD_FORMAT_DRACO, out, expected, token);
  }
  grpc::Status send_add(const std::string& id, const std::string& payload,
                        v1::PayloadFormat format, v1::PointsChangeResponse* out,
                        std::uint64_t expected = 0, const std::string& token = kAlice) {
    grpc::ClientContext context;
    Uploads::prepare(context, token);
    auto writer = stub().AddPoints(&context, out);
    v1::UploadRequest header;
    header.mutable_header()->set_add_to(id);
    header.mutable_header()->set_format(format);
    header.mutable_header()->set_expected_version(expected);
    header.mutable_header()->set_total_bytes(payload.size());
    writer->Write(header);
    const std::size_t chunk = std::size_t(1) << 18;  // several chunks for larger scans
    for (std::size_t at = 0; at < payload.size(); at += chunk) {
      v1::UploadRequest message;
      message.set_chunk(payload.substr(at, chunk));
      if (!writer->Write(message)) break;
    }
    writer->WritesDone();
    return writer->Finish();
  }
  grpc::Status erase(const v1::ErasePointsRequest& request, v1::PointsChangeResponse* out) {
    grpc::ClientContext context;
    Uploads::prepare(context, kAlice);
    return stub().ErasePoints(&context, request, out);
  }
  static v1::ErasePointsRequest erase_box(const std::string& id, const Vec3& lo, const Vec3& hi) {
    v1::ErasePointsRequest request;
    request.set_id(id);
    auto* box = request.mutable_box();
    box->mutable_min()->set_x(lo.x());
    box->mutable_min()->set_y(lo.y());
    box->mutable_min()->set_z(lo.z());
    box->mutable_max()->set_x(hi.x());
    box->mutable_max()->set_y(hi.y());
    box->mutable_max()->set_z(hi.z());
    return request;
  }
  static v1::ErasePointsRequest erase_sphere(const std::string& id, const Vec3& c, double r) {
    v1::ErasePointsRequest request;
    request.set_id(id);
    request.mutable_sphere()->mutable_center()->set_x(c.x());
    request.mutable_sphere()->mutable_center()->set_y(c.y());
    request.mutable_sphere()->mutable_center()->set_z(c.z());
    request.mutable_sphere()->set_radius(r);
    return request;
  }

  // The checks every analysis meets, on the current version of `id`: synthesis from the stored
  // structure rebuilds every inner level bit for bit and the finest within 1e-6 of the model's
  // size; levels shrink coarse-ward by the analysis's reduction and none is under
  // min_level_points (the depth rules of AnalysisOptions).
  void expect_exact_and_deep(const std::string& id) {
    const Snapshot s = registry().snapshot(id);
    const Model& model = *s.model;
    const std::vector<PointSet> made = synthesize(model.hierarchy(), model.synthesis_options());
    ASSERT_EQ(int(made.size()), model.level_count());
    const int finest_level = model.level_count() - 1;
    for (int l = 0; l < finest_level; ++l) {
      const PointSet& level = model.level(l);
      ASSERT_EQ(made[std::size_t(l)].size(), level.size()) << "level " << l;
      EXPECT_EQ(0, std::memcmp(made[std::size_t(l)].positions.data(), level.positions.data(),
                               level.size() * sizeof(Vec3)))
          << "level " << l;
    }
    const PointSet& fine = model.level(finest_level);
    const Scalar unit = bounding_box(fine.positions).largest_side();
    EXPECT_LT(point_error(made.back().positions, fine.positions, unit).max, 1e-6);
    const AnalysisOptions defaults;
    for (int l = 0; l < model.level_count(); ++l) {
      EXPECT_GE(model.point_count(l), defaults.min_level_points) << "level " << l;
      if (l > 0) {
        EXPECT_LT(Scalar(model.point_count(l - 1)) * defaults.min_level_reduction,
                  Scalar(model.point_count(l)) + 1)
            << "level " << l;
      }
    }
    EXPECT_GE(model.level_count(), 2);
  }

  Limits limits_;
  fs::path dir_;
  std::unique_ptr<Store> store_;
  std::unique_ptr<Uploads> server_;
  Snapshot keep_;
};

TEST_P(PointsChange, AddThenEraseGivesBackTheOriginalFinestLevelExactly) {
  const std::string id = analysed();
  const std::vector<Vec3> original = finest(id).positions;
  const PointSet scan = patch(20, 1.5, 0.0);  // beside the model, x in [1.5, 1.9]
  v1::PointsChangeResponse added;
  ASSERT_TRUE(add(id, scan, &added).ok());
  EXPECT_EQ(added.version(), 2u);
  EXPECT_EQ(added.points_added(), scan.size());
  EXPECT_EQ(added.points_outside_model(), scan.size());  // far outside: allowed, and said
  EXPECT_EQ(added.finest_points(), original.size() + scan.size());
  EXPECT_EQ(added.analysis().points_added(), scan.size());
  EXPECT_EQ(sorted(finest(id).positions), sorted_union(original, scan.positions));
  expect_exact_and_deep(id);

  v1::PointsChangeResponse erased;
  ASSERT_TRUE(erase(erase_box(id, Vec3(1.4, -0.3, -0.1), Vec3(2, 0.3, 0.1)), &erased).ok());
  EXPECT_EQ(erased.version(), 3u);
  EXPECT_EQ(erased.points_removed(), scan.size());
  EXPECT_EQ(sorted(finest(id).positions), sorted(original));
  expect_exact_and_deep(id);

  // Info says what each version changed (its analysis summary), the older ones too.
  v1::HierarchyInfo info;
  fill_info(registry().view(id), &info);
  EXPECT_EQ(info.analysis().points_removed(), scan.size());
  EXPECT_EQ(info.analysis().points_added(), 0u);

  // Revert undoes the erase: version 4 is version 2's finest level.
  grpc::ClientContext context;
  Uploads::prepare(context, kAlice);
  v1::RevertRequest revert;
  revert.set_id(id);
  revert.set_to_version(2);
  v1::RevertResponse reverted;
  ASSERT_TRUE(stub().Revert(&context, revert, &reverted).ok());
  EXPECT_EQ(sorted(finest(id).positions), sorted_union(original, scan.positions));

  // A restart (with a store) reads every version back, exactly.
  if (store_) {
    open();
    EXPECT_EQ(sorted(finest(id, 3).positions), sorted(original));
    EXPECT_EQ(sorted(finest(id).positions), sorted_union(original, scan.positions));
  }
}

TEST_P(PointsChange, AddsInEitherOrderGiveTheSameFinestPoints) {
  const PointSet a = patch(12, -0.6, 0.5);  // above the model
  const PointSet b = patch(12, 0.2, -0.5);  // below it
  const std::string first = analysed();
  const std::string second = analysed();
  v1::PointsChangeResponse out;
  ASSERT_TRUE(add(first, a, &out).ok());
  EXPECT_EQ(out.points_outside_model(), a.size());
  ASSERT_TRUE(add(first, b, &out).ok());
  ASSERT_TRUE(add(second, b, &out).ok());
  ASSERT_TRUE(add(second, a, &out).ok());
  EXPECT_EQ(out.version(), 3u);
  EXPECT_EQ(sorted(finest(first).positions), sorted(finest(second).positions));
  // A sphere takes both patches' centres out again, from one of them.
  const std::size_t before = finest(first).size();
  ASSERT_TRUE(erase(erase_sphere(first, Vec3(-0.4, 0, 0.5), 0.1), &out).ok());
  EXPECT_GT(out.points_removed(), 0u);
  EXPECT_EQ(finest(first).size(), before - out.points_removed());
  expect_exact_and_deep(first);
}

TEST_P(PointsChange, AFollowerSeesEveryAddAndErase) {
  const std::string id = analysed();
  grpc::ClientContext context;
  Uploads::prepare(context, kAlice, std::chrono::seconds(120));
  v1::StreamLevelsRequest request;
  request.set_id(id);
  request.set_follow(true);
  auto reader = stub().StreamLevels(&context, request);
  std::mutex mutex;
  std::vector<std::uint64_t> seen;
  std::thread follower([&] {
    v1::StreamLevelsResponse message;
    while (reader->Read(&message)) {
      if (!message.has_header()) continue;
      std::lock_guard lock(mutex);
      // The finest level's size tells the versions apart (each change adds or removes points).
      seen.push_back(message.header().level_points(message.header().level_count() - 1));
    }
  });
  // Each change waits until the follower has its version's header: none is skipped.
  const auto wait_for = [&](std::size_t headers) {
    for (int i = 0; i < 6000; ++i) {
      {
        std::lock_guard lock(mutex);
        if (seen.size() >= headers) return true;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    return false;
  };
  const std::uint64_t points = finest(id).size();
  ASSERT_TRUE(wait_for(1));
  v1::PointsChangeResponse out;
  ASSERT_TRUE(add(id, patch(10, 1.5, 0), &out).ok());
  ASSERT_TRUE(wait_for(2));
  ASSERT_TRUE(erase(erase_box(id, Vec3(1.4, -1, -1), Vec3(2, 1, 1)), &out).ok());
  ASSERT_TRUE(wait_for(3));
  ASSERT_TRUE(erase(erase_sphere(id, Vec3(0, 0, 0), 0.3), &out).ok());
  ASSERT_TRUE(wait_for(4));
  context.TryCancel();
  follower.join();
  EXPECT_EQ(seen, (std::vector<std::uint64_t>{points, points + 100, points,
                                              points - out.points_removed()}));
}

TEST_P(PointsChange, RefusalsLeaveTheHierarchyUnchanged) {
  const std::string id = analysed();
  const Sorted before = sorted(finest(id).positions);
  v1::PointsChangeResponse out;
  // Every point: FAILED_PRECONDITION (the request is well formed; the hierarchy cannot be empty).
  grpc::Status s = erase(erase_box(id, Vec3(-9, -9, -9), Vec3(9, 9, 9)), &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << s.error_message();
  // Malformed regions: INVALID_ARGUMENT.
  s = erase(erase_box(id, Vec3(1, 0, 0), Vec3(0, 1, 1)), &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  s = erase(erase_sphere(id, Vec3(0, 0, 0), 0), &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  s = erase(erase_sphere(id, Vec3(std::nan(""), 0, 0), 1), &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  v1::ErasePointsRequest none;
  none.set_id(id);
  s = erase(none, &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  // A scan with attributes the hierarchy lacks: INVALID_ARGUMENT.
  PointSet coloured = patch(10, 0, 0.3);
  test::add_test_attributes(coloured);
  s = send_add(id, encode_ply(coloured), v1::PAYLOAD_FORMAT_PLY, &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  // A stale expected version: ABORTED.
  s = add(id, patch(10, 0, 0.3), &out, /*expected=*/7);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::ABORTED) << s.error_message();
  // An erase that removes nothing makes no version.
  ASSERT_TRUE(erase(erase_sphere(id, Vec3(50, 50, 50), 1), &out).ok());
  EXPECT_EQ(out.version(), 1u);
  EXPECT_EQ(out.points_removed(), 0u);
  // Another tenant's hierarchy is not found.
  s = add(id, patch(10, 0, 0.3), &out, 0, kBob);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND) << s.error_message();
  EXPECT_EQ(registry().view(id).snapshot.version, 1u);
  EXPECT_EQ(sorted(finest(id).positions), before);

  // Unanalysed: FAILED_PRECONDITION, for both.
  std::string raw;
  ASSERT_TRUE(server_->upload(test::height_field(20), kAlice, &raw).ok());
  s = erase(erase_sphere(raw, Vec3(0, 0, 0), 0.5), &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << s.error_message();
  s = add(raw, patch(10, 0, 0.3), &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << s.error_message();
  EXPECT_EQ(registry().view(raw).snapshot.version, 0u);
  // An Upload naming add_to is refused (it is AddPoints' field).
  grpc::ClientContext context;
  Uploads::prepare(context, kAlice);
  v1::UploadResponse response;
  auto writer = stub().Upload(&context, &response);
  v1::UploadRequest header;
  header.mutable_header()->set_add_to(id);
  writer->Write(header);
  writer->WritesDone();
  EXPECT_EQ(writer->Finish().error_code(), grpc::StatusCode::INVALID_ARGUMENT);
}

TEST_P(PointsChange, TheByteQuotaCountsAddedPoints) {
  const std::string measured = analysed();
  const std::uint64_t stored = registry().view(measured).stored_bytes;
  registry().remove(measured);
  // What the tenant keeps besides (a shared PostgreSQL store holds the other suites' hierarchies;
  // memory and SQLite start empty here).
  const std::uint64_t others = store_ ? registry().tenant_bytes("alice") : 0;
  // Room for the version of a small scan, not for the version of a large one.
  // (Without a store the count is what the versions hold in memory, their levels included.)
  limits_.max_tenant_bytes = others + stored * (store_ ? 3 : 6);
  open();
  const std::string id = analysed();
  v1::PointsChangeResponse out;
  ASSERT_TRUE(add(id, patch(8, 1.5, 0), &out).ok()) << "a small scan fits";
  const std::uint64_t version = out.version();
  const grpc::Status s = add(id, patch(120, 1.5, 0), &out);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
  EXPECT_EQ(registry().view(id).snapshot.version, version);
}

TEST_P(PointsChange, AColouredScanJoinsAColouredHierarchyWithItsAttributes) {
  PointSet input = test::height_field(40);
  test::add_test_attributes(input);
  std::string id;
  ASSERT_TRUE(server_->send(encode_ply(input, {.binary = true}), v1::PAYLOAD_FORMAT_PLY, kAlice,
                            &id)
                  .ok());
  AnalysisOutcome outcome = run_analysis(*registry().view(id).input, {});
  registry().install(id, 0, outcome.model, outcome.stats);
  const PointSet before = finest(id);
  ASSERT_TRUE(before.has_attributes());
  PointSet scan = patch(10, 1.5, 0);
  test::add_test_attributes(scan, 9);
  v1::PointsChangeResponse out;
  ASSERT_TRUE(send_add(id, encode_ply(scan, {.binary = true}), v1::PAYLOAD_FORMAT_PLY, &out).ok());
  const PointSet& after = finest(id);
  ASSERT_EQ(after.attributes.size(), before.attributes.size());
  for (std::size_t c = 0; c < after.attributes.size(); ++c) {
    std::vector<double> expected = before.attributes[c].values;
    expected.insert(expected.end(), scan.attributes[c].values.begin(),
                    scan.attributes[c].values.end());
    EXPECT_EQ(after.attributes[c].values, expected) << after.attributes[c].name;
  }
  // Without attributes, a scan cannot join it.
  EXPECT_EQ(add(id, patch(10, 0, 0.3), &out).error_code(), grpc::StatusCode::INVALID_ARGUMENT);
}

TEST_P(PointsChange, ATiledHierarchyIsAnalysedAgainWithItsTileSize) {
  const std::string id = analysed(60, 1000);  // 3,600 points in tiles of about 1,000
  v1::PointsChangeResponse out;
  ASSERT_TRUE(add(id, patch(30, 1.5, 0), &out).ok());
  EXPECT_EQ(out.analysis().tile_points(), 1000u);
  EXPECT_GT(out.analysis().tiles_size(), 1);
  expect_exact_and_deep(id);
}

/// Issue 27's locality: a change re-analyses the whole model, but the tiles it does not touch give
/// the jobs of the change before it byte for byte, and the server takes their outputs instead of
/// computing them. The version is still bit for bit what a fresh analysis of the same finest
/// points gives. (The first change after an Analyze computes every job: that version's finest
/// level is the one synthesis rebuilds, within 1e-9 of the input, not the input's bits.)
TEST_P(PointsChange, AnAddComputesOnlyTheTilesItTouches) {
  const std::string id = analysed(120, 1000);  // 14,400 points in tiles of about 1,000
  // 100-point scans over two corners of the field, in its box.
  const auto scan = [](double x0, double y0) {
    PointSet out;
    for (int i = 0; i < 10; ++i) {
      for (int j = 0; j < 10; ++j) {
        out.positions.emplace_back(x0 + 0.01 * i, y0 + 0.01 * j, 0.05);
        out.normals.emplace_back(0, 0, 1);
      }
    }
    return out;
  };
  v1::PointsChangeResponse out;
  ASSERT_TRUE(add(id, scan(-0.95, -0.95), &out).ok());
  ASSERT_GT(out.analysis().tile_jobs(), 20u);
  EXPECT_EQ(out.analysis().tile_jobs_reused(), 0u);
  ASSERT_TRUE(add(id, scan(0.85, 0.85), &out).ok());
  const v1::AnalysisSummary& summary = out.analysis();
  EXPECT_GT(summary.tile_jobs(), 20u);
  // On this small model the coarser levels' halos span most of it, so the change reaches every
  // tile there; the finest level's untouched tiles are reused (28 of 78 jobs when this was
  // written; bench/add_erase.sh measures a 1M-point model).
  EXPECT_GT(summary.tile_jobs_reused(), summary.tile_jobs() / 3)
      << summary.tile_jobs_reused() << " of " << summary.tile_jobs() << " reused";
  std::printf("tile jobs %llu, reused %llu\n", (unsigned long long)summary.tile_jobs(),
              (unsigned long long)summary.tile_jobs_reused());

  // A fresh analysis of the new finest points, in their order, computing every job.
  const Snapshot changed = registry().snapshot(id);
  const Model& model = *changed.model;
  const PointSet& points = model.level(model.level_count() - 1);
  const AnalysisOutcome fresh = run_analysis(
      points, reanalysis_options(model, registry().view(id).analysis, limits_.tile_points));
  const Hierarchy& a = model.hierarchy();
  const Hierarchy& b = fresh.model->hierarchy();
  ASSERT_EQ(a.level_count(), b.level_count());
  ASSERT_EQ(a.base.size(), b.base.size());
  EXPECT_EQ(0, std::memcmp(a.base.positions.data(), b.base.positions.data(),
                           a.base.size() * sizeof(Vec3)));
  for (int l = 1; l < a.level_count(); ++l) {
    const DetailLevel& x = a.details[std::size_t(l)];
    const DetailLevel& y = b.details[std::size_t(l)];
    ASSERT_EQ(x.size(), y.size()) << "level " << l;
    EXPECT_EQ(0, std::memcmp(x.triangles.data(), y.triangles.data(), x.size() * sizeof(x.triangles[0])))
        << "level " << l;
    EXPECT_EQ(0, std::memcmp(x.delta.data(), y.delta.data(), x.size() * sizeof(x.delta[0])))
        << "level " << l;
    EXPECT_EQ(x.corrected, y.corrected) << "level " << l;
  }
  expect_exact_and_deep(id);
}

}  // namespace points_change_test
}  // namespace mps::server
