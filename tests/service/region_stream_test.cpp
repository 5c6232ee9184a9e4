// Region streams (issue 25, StreamLevelsRequest.region): the finest level of a region stream is
// exactly the hierarchy's points inside the box (lossless), coarser levels their points inside
// the box grown by the level's margin; boxes that cut through tiles; boxes outside the model give
// empty levels; malformed regions are INVALID_ARGUMENT; region payloads are cached; a region
// follower gets only the versions whose edit reaches its region.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <set>
#include <thread>

#include "analysed.h"
#include "logic.h"
#include "loopback_server.h"
#include "mps/wire/assembler.h"
#include "mps/wire/convert.h"
#include "payload_cache.h"
#include "registry.h"
#include "service.h"
#include "shapes.h"
#include "status_of.h"
#include "stream.h"
#include "stream_plan.h"
#include "stream_region.h"
#include "stream_region_source.h"
#include "fault_points.h"
#include "mps/v1/mps.grpc.pb.h"

namespace mps::server {
namespace {

void set_box(v1::StreamLevelsRequest& request, const Vec3& min, const Vec3& max) {
  v1::BoundingBox* box = request.mutable_region()->mutable_box();
  wire::to_proto(min, box->mutable_min());
  wire::to_proto(max, box->mutable_max());
}

struct Received {
  v1::StreamHeader header;
  std::vector<wire::ReceivedLevel> levels;
};

Received receive(const Snapshot& snapshot, const v1::StreamLevelsRequest& request,
                 PayloadCache* cache = nullptr, std::string* wire_bytes = nullptr) {
  wire::StreamAssembler assembler;
  Received out;
  const StreamPlan plan = plan_stream(*snapshot.model, request);
  const bool done = stream_version(
      "h1", snapshot, plan,
      [&](const v1::StreamLevelsResponse& m) {
        if (m.has_header()) out.header = m.header();
        if (wire_bytes != nullptr && m.has_chunk()) *wire_bytes += m.chunk().data();
        if (auto level = assembler.add(m)) out.levels.push_back(std::move(*level));
        return true;
      },
      [] { return false; }, cache);
  EXPECT_TRUE(done);
  return out;
}

// The points of `level` with min - margin <= p <= max + margin, in order: what the region
// stream must send, computed here without the server's code.
PointSet inside_box(const PointSet& level, const Vec3& min, const Vec3& max, Scalar margin) {
  PointSet out;
  for (std::size_t i = 0; i < level.size(); ++i) {
    const Vec3& p = level.positions[i];
    if ((p.array() >= min.array() - margin).all() && (p.array() <= max.array() + margin).all()) {
      out.positions.push_back(p);
      out.normals.push_back(level.normals[i]);
    }
  }
  return out;
}

// A height field analysed in tiles of at most 1,500 finest points (several tiles).
class RegionStreams : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    static const AnalysisOutcome outcome = [] {
      v1::AnalysisOptions options;
      options.set_levels(3);
      options.set_min_level_points(100);
      options.set_tile_points(1500);
      return run_analysis(test::height_field(80, 0.1), options);
    }();
    outcome_ = &outcome;
  }
  static const AnalysisOutcome* outcome_;
};
const AnalysisOutcome* RegionStreams::outcome_ = nullptr;

TEST_F(RegionStreams, TheModelIsTiled) {
  // The boxes below cut through tiles only if there are several.
  EXPECT_GT(outcome_->stats.tiles.finest_tiles(), 3u);
}

TEST_F(RegionStreams, FinestLevelIsExactlyThePointsInsideTheBoxAndCoarserOnesWithinTheMargin) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  // Boxes that cut the model (and its tiles) at odd places, one of them a thin slab.
  const std::vector<std::pair<Vec3, Vec3>> boxes = {
      {Vec3(-0.37, -0.81, -1), Vec3(0.29, 0.13, 1)},
      {Vec3(0.05, -1, -0.02), Vec3(0.11, 1, 0.5)},
      {Vec3(-2, -2, -2), Vec3(2, 2, 2)}};
  for (const v1::LevelEncoding encoding : {v1::LEVEL_ENCODING_DRACO, v1::LEVEL_ENCODING_RAW_FLOAT64}) {
    for (const auto& [min, max] : boxes) {
      v1::StreamLevelsRequest request;
      request.mutable_quantization()->set_lossless(true);
      request.add_accepted_encodings(encoding);
      set_box(request, min, max);
      const Received got = receive(snapshot, request);
      ASSERT_EQ(int(got.levels.size()), model.level_count());
      ASSERT_EQ(got.header.region_margins_size(), model.level_count());
      const int finest = model.level_count() - 1;
      EXPECT_EQ(got.header.region_margins(finest), 0.0);
      for (int l = 0; l < model.level_count(); ++l) {
        const Scalar margin = got.header.region_margins(l);
        if (l < finest) {
          EXPECT_GT(margin, 0.0);
        }
        // Small: under an eighth of the model's side (2) on these levels of hundreds of points.
        EXPECT_LT(margin, 0.25);
        const PointSet expected = inside_box(model.level(l), min, max, margin);
        EXPECT_EQ(got.levels[l].points.positions, expected.positions) << "level " << l;
        EXPECT_EQ(got.levels[l].points.normals, expected.normals) << "level " << l;
      }
      EXPECT_GT(got.levels[finest].points.size(), 0u);
    }
  }
}

TEST_F(RegionStreams, TheWholeBoxGivesTheWholeLevels) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  v1::StreamLevelsRequest request;
  request.mutable_quantization()->set_lossless(true);
  set_box(request, Vec3(-5, -5, -5), Vec3(5, 5, 5));
  const Received got = receive(snapshot, request);
  for (int l = 0; l < model.level_count(); ++l) {
    EXPECT_EQ(got.levels[l].points.positions, model.level(l).positions);
  }
}

TEST_F(RegionStreams, ABoxOutsideTheModelGivesEmptyLevelsNotAnError) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  for (const bool lossless : {false, true}) {
    for (const v1::LevelEncoding encoding :
         {v1::LEVEL_ENCODING_DRACO, v1::LEVEL_ENCODING_RAW_FLOAT64}) {
      v1::StreamLevelsRequest request;
      request.mutable_quantization()->set_lossless(lossless);
      request.add_accepted_encodings(encoding);
      request.set_any_order(true);
      set_box(request, Vec3(10, 10, 10), Vec3(11, 12, 13));
      const Received got = receive(snapshot, request);
      EXPECT_EQ(got.header.level_count(), std::uint32_t(model.level_count()));
      ASSERT_EQ(int(got.levels.size()), model.level_count());
      for (const auto& level : got.levels) {
        EXPECT_EQ(level.points.size(), 0u);
        EXPECT_EQ(level.payload_bytes, 0u);
      }
    }
  }
}

TEST_F(RegionStreams, QuantizedAnyOrderRegionLevelsHoldThePointsInsideTheBox) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  const Vec3 min(-0.5, -0.5, -1), max(0.3, 0.6, 1);
  v1::StreamLevelsRequest request;
  set_box(request, min, max);
  request.set_any_order(true);
  request.mutable_quantization()->set_position_bits(16);
  const Received got = receive(snapshot, request);
  const int finest = model.level_count() - 1;
  const PointSet expected = inside_box(model.level(finest), min, max, 0);
  ASSERT_EQ(got.levels[finest].points.size(), expected.size());
  // Every received point within a quantization step of the region's box of some expected point.
  const Scalar step = (max - min).maxCoeff() / 65535.0 * 2;
  for (const Vec3& p : got.levels[finest].points.positions) {
    EXPECT_TRUE((p.array() >= min.array() - step).all() && (p.array() <= max.array() + step).all());
  }
}

TEST_F(RegionStreams, PlanesCutTheRegionFurther) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  v1::StreamLevelsRequest request;
  request.mutable_quantization()->set_lossless(true);
  set_box(request, Vec3(-2, -2, -2), Vec3(2, 2, 2));
  // x + y <= 0.25: dot((-1, -1, 0), p) + 0.25 >= 0.
  v1::RegionPlane* plane = request.mutable_region()->add_planes();
  wire::to_proto(Vec3(-1, -1, 0), plane->mutable_normal());
  plane->set_offset(0.25);
  const Received got = receive(snapshot, request);
  const int finest = model.level_count() - 1;
  std::vector<Vec3> expected;
  for (const Vec3& p : model.level(finest).positions) {
    if (p.x() + p.y() <= 0.25) expected.push_back(p);
  }
  EXPECT_EQ(got.levels[finest].points.positions, expected);
}

TEST_F(RegionStreams, MalformedRegionsAreInvalidArgument) {
  const Model& model = *outcome_->model;
  const auto code = [&](const v1::StreamLevelsRequest& request) {
    return status_of([&] { plan_stream(model, request); }).error_code();
  };
  v1::StreamLevelsRequest nan;
  set_box(nan, Vec3(0, std::nan(""), 0), Vec3(1, 1, 1));
  EXPECT_EQ(code(nan), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest inf;
  set_box(inf, Vec3(0, 0, 0), Vec3(1, INFINITY, 1));
  EXPECT_EQ(code(inf), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest inverted;
  set_box(inverted, Vec3(0, 0, 0.5), Vec3(1, 1, 0.25));
  EXPECT_EQ(code(inverted), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest no_box;
  no_box.mutable_region();
  EXPECT_EQ(code(no_box), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest details;
  set_box(details, Vec3(0, 0, 0), Vec3(1, 1, 1));
  details.set_mode(v1::TRANSFER_MODE_DETAILS);
  details.set_any_order(true);  // grouped details: not over a region (plain details are)
  EXPECT_EQ(code(details), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest zero_plane;
  set_box(zero_plane, Vec3(0, 0, 0), Vec3(1, 1, 1));
  zero_plane.mutable_region()->add_planes()->set_offset(1);
  EXPECT_EQ(code(zero_plane), grpc::StatusCode::INVALID_ARGUMENT);
  // A degenerate box (min == max) is a region, not an error.
  v1::StreamLevelsRequest point;
  set_box(point, Vec3(0, 0, 0), Vec3(0, 0, 0));
  EXPECT_NO_THROW(plan_stream(model, point));
}

TEST_F(RegionStreams, RegionPayloadsAreCachedAndTheSameBytes) {
  const Snapshot snapshot{outcome_->model, 1};
  PayloadCache cache;
  cache.set_room([] { return std::size_t(1) << 30; });
  cache.set_current("h1", 1);
  v1::StreamLevelsRequest request;
  set_box(request, Vec3(-0.4, -0.4, -1), Vec3(0.4, 0.4, 1));
  std::string uncached, first, second;
  receive(snapshot, request, nullptr, &uncached);
  receive(snapshot, request, &cache, &first);
  const std::uint64_t encoded = cache.encoded();
  receive(snapshot, request, &cache, &second);
  EXPECT_EQ(cache.encoded(), encoded);  // the second stream encoded nothing
  EXPECT_GE(cache.hits(), std::uint64_t(outcome_->model->level_count()));
  EXPECT_EQ(first, uncached);
  EXPECT_EQ(second, uncached);
  // Another box is another entry.
  set_box(request, Vec3(-0.4, -0.4, -1), Vec3(0.41, 0.4, 1));
  receive(snapshot, request, &cache);
  EXPECT_GT(cache.encoded(), encoded);
}

// A follower of a region and one of the whole model, on an in-process server: an edit outside the
// region, then one inside it. The whole follower sees versions 1, 2, 3; the region follower 1 and
// 3 only, having seen version 2 and skipped it (fault point stream.region-skipped), so that the
// test does not depend on when the follower woke.
class RegionFollowers : public RegionStreams {
 protected:
  void SetUp() override {
    registry_ = std::make_unique<Registry>(Limits{});
    service_ = std::make_unique<MpsService>(*registry_);
    server_ = test::serve_on_loopback(*service_, &port_);
    ASSERT_NE(port_, 0);
    id_ = registry_->add("field", test::height_field(80, 0.1));
    registry_->install(id_, 0, outcome_->model, outcome_->stats);
  }
  void TearDown() override {
    registry_->shutdown();
    server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(1));
    server_->Wait();
  }
  std::unique_ptr<v1::Mps::Stub> stub() const {
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    return v1::Mps::NewStub(grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port_),
                                                      grpc::InsecureChannelCredentials(), args));
  }
  // Edits level 0 near `center` (x, y), moving it up; waits for every level.
  std::uint64_t lift(double x, double y) const {
    v1::EditRequest edit;
    edit.set_id(id_);
    edit.set_wait_for_levels(true);
    v1::RegionEdit* region = edit.mutable_region();
    region->set_level(0);
    Affine3x4 m = identity_affine();
    m(2, 3) = 0.05;
    wire::to_proto(m, region->mutable_transform());
    wire::to_proto(Vec3(x, y, 0), region->mutable_center());
    region->set_radius(0.25);
    grpc::ClientContext context;
    v1::EditResponse response;
    const grpc::Status status = stub()->Edit(&context, edit, &response);
    EXPECT_TRUE(status.ok()) << status.error_message();
    return response.version();
  }

  std::unique_ptr<Registry> registry_;
  std::unique_ptr<MpsService> service_;
  std::unique_ptr<grpc::Server> server_;
  int port_ = 0;
  std::string id_;
};

struct Follower {
  std::set<std::uint64_t> headers;         // versions whose header came
  std::atomic<std::uint64_t> complete{0};  // the last version received whole
  std::vector<PointSet> finest;            // the finest level of each complete version
  std::string error;
};

TEST_F(RegionFollowers, AFollowerOfARegionGetsTheEditInsideItAndNotTheOneOutside) {
  const Vec3 min(0.4, 0.4, -1), max(1.2, 1.2, 1);
  Follower region, whole;
  std::atomic<bool> stop{false};
  const auto follow = [&](Follower& log, bool with_region) {
    const auto s = stub();
    v1::StreamLevelsRequest request;
    request.set_id(id_);
    request.set_follow(true);
    request.mutable_quantization()->set_lossless(true);
    if (with_region) set_box(request, min, max);
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(120));
    auto reader = s->StreamLevels(&context, request);
    wire::StreamAssembler assembler;
    v1::StreamLevelsResponse message;
    try {
      while (!stop && reader->Read(&message)) {
        if (message.has_header()) log.headers.insert(message.version());
        auto level = assembler.add(message);
        if (!level || level->level != int(assembler.header().target_level())) continue;
        log.finest.push_back(level->points);
        log.complete = level->version;
        if (level->version >= 3) break;
      }
    } catch (const std::exception& e) {
      log.error = e.what();
    }
    context.TryCancel();
  };
  fault::Armed counted("stream.region-skipped=pause(0)");
  std::thread region_thread(follow, std::ref(region), true);
  std::thread whole_thread(follow, std::ref(whole), false);
  const auto wait_for = [](const std::atomic<std::uint64_t>& v, std::uint64_t at_least) {
    const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(60);
    while (v.load() < at_least && std::chrono::steady_clock::now() < until) {
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
    }
    return v.load() >= at_least;
  };
  EXPECT_TRUE(wait_for(region.complete, 1));
  EXPECT_TRUE(wait_for(whole.complete, 1));
  EXPECT_EQ(lift(-0.7, -0.7), 2u);  // outside the region, and outside its margins
  EXPECT_TRUE(wait_for(whole.complete, 2));
  // The region follower looked at version 2 and skipped it.
  EXPECT_TRUE(fault::wait_for_hits("stream.region-skipped", 1, std::chrono::seconds(60)));
  EXPECT_EQ(lift(0.8, 0.8), 3u);  // inside
  EXPECT_TRUE(wait_for(region.complete, 3));
  EXPECT_TRUE(wait_for(whole.complete, 3));
  stop = true;
  region_thread.join();
  whole_thread.join();
  EXPECT_EQ(region.error, "");
  EXPECT_EQ(whole.error, "");
  EXPECT_EQ(whole.headers, (std::set<std::uint64_t>{1, 2, 3}));
  EXPECT_EQ(region.headers, (std::set<std::uint64_t>{1, 3}));
  // What the region follower holds of version 3 is version 3's points inside the box.
  const Snapshot v3 = registry_->snapshot(id_, 3);
  const int finest = v3.model->level_count() - 1;
  ASSERT_EQ(region.finest.size(), 2u);
  EXPECT_EQ(region.finest[1].positions, inside_box(v3.model->level(finest), min, max, 0).positions);
  EXPECT_NE(region.finest[1].positions, region.finest[0].positions);
}

TEST_F(RegionStreams, ReachesRegionLooksOnlyAtChangesInsideTheRegionAndItsMargins) {
  const Model& model = *outcome_->model;
  v1::StreamLevelsRequest request;
  set_box(request, Vec3(0.4, 0.4, -1), Vec3(1.2, 1.2, 1));
  const StreamPlan plan = plan_stream(model, request);
  const auto lifted = [&](const Vec3& center) {
    PointSet level = model.level(0);
    Affine3x4 m = identity_affine();
    m(2, 3) = 0.05;
    transform_region(level, m, center, 0.25);
    return model.deformed(0, std::move(level));
  };
  EXPECT_FALSE(reaches_region(model, model, plan));
  EXPECT_FALSE(reaches_region(model, lifted(Vec3(-0.7, -0.7, 0)), plan));
  EXPECT_TRUE(reaches_region(model, lifted(Vec3(0.8, 0.8, 0)), plan));
  // Just outside the box, within level 0's margin: it reaches the region.
  EXPECT_TRUE(reaches_region(model, lifted(Vec3(0.4 - 0.5 * plan.region_margins[0] - 0.25, 0.8, 0)), plan));
  // Without a region every version reaches the stream.
  EXPECT_TRUE(reaches_region(model, model, plan_stream(model, v1::StreamLevelsRequest())));
}

// Level of detail (StreamLevelsRequest.detail).
TEST_F(RegionStreams, ATargetSpacingSendsWholeLevelsUpToTheFirstFineEnough) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  v1::StreamLevelsRequest probe;
  probe.mutable_detail()->set_target_spacing(1e9);
  const Received coarse = receive(snapshot, probe);
  ASSERT_EQ(coarse.header.level_spacings_size(), 3);
  const double s0 = coarse.header.level_spacings(0), s1 = coarse.header.level_spacings(1);
  EXPECT_GT(s0, s1);
  EXPECT_GT(s1, coarse.header.level_spacings(2));
  // Level 0 already meets a huge spacing: the finer levels come empty.
  EXPECT_EQ(coarse.levels[0].points.size(), model.point_count(0));
  EXPECT_EQ(coarse.levels[1].points.size(), 0u);
  EXPECT_EQ(coarse.levels[2].points.size(), 0u);
  v1::StreamLevelsRequest request;
  request.mutable_quantization()->set_lossless(true);
  request.mutable_detail()->set_target_spacing(0.5 * (s0 + s1));
  const Received got = receive(snapshot, request);
  EXPECT_EQ(got.levels[0].points.positions, model.level(0).positions);
  EXPECT_EQ(got.levels[1].points.positions, model.level(1).positions);
  EXPECT_EQ(got.levels[2].points.size(), 0u);
  // A point budget short of levels 0 and 1: level 1 (and 2) come empty.
  request.mutable_detail()->set_point_budget(model.point_count(0) + model.point_count(1) - 1);
  const Received budget = receive(snapshot, request);
  EXPECT_EQ(budget.levels[0].points.size(), model.point_count(0));
  EXPECT_EQ(budget.levels[1].points.size(), 0u);
  EXPECT_EQ(budget.levels[2].points.size(), 0u);
}

TEST_F(RegionStreams, ACameraGetsFinerLevelsOnlyNearIt) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  const Vec3 camera(-1.1, -1.1, 0.3);
  v1::StreamLevelsRequest request;
  request.mutable_quantization()->set_lossless(true);
  v1::StreamLevelOfDetail* d = request.mutable_detail();
  wire::to_proto(camera, d->mutable_camera_position());
  d->set_vertical_fov_degrees(60);
  d->set_viewport_height_px(1000);
  d->set_max_screen_error_px(60);
  const Received got = receive(snapshot, request);
  ASSERT_EQ(got.header.lod_radii_size(), 3);
  EXPECT_TRUE(std::isinf(got.header.lod_radii(0)));
  const double per_length = 1000 / (2 * std::tan(M_PI / 6) * 60);
  EXPECT_EQ(got.levels[0].points.positions, model.level(0).positions);
  for (int l = 1; l < 3; ++l) {
    const double radius = got.header.lod_radii(l);
    EXPECT_DOUBLE_EQ(radius, got.header.level_spacings(l - 1) * per_length);
    std::vector<Vec3> near;
    for (const Vec3& p : model.level(l).positions) {
      if ((p - camera).norm() <= radius) near.push_back(p);
    }
    EXPECT_EQ(got.levels[l].points.positions, near) << "level " << l;
    // Finer levels go only where asked: some, not all, and fewer for the finer level.
    EXPECT_GT(near.size(), 0u) << "level " << l;
    EXPECT_LT(near.size(), model.point_count(l) / 2) << "level " << l;
  }
  EXPECT_LT(got.header.lod_radii(2), got.header.lod_radii(1));
  // With a box too, both apply.
  set_box(request, Vec3(-1, -1, -1), Vec3(-0.5, 1, 1));
  const Received boxed = receive(snapshot, request);
  for (const Vec3& p : boxed.levels[2].points.positions) {
    EXPECT_LE(p.x(), -0.5);
    EXPECT_LE((p - camera).norm(), got.header.lod_radii(2));
  }
}

TEST_F(RegionStreams, MalformedLevelsOfDetailAreInvalidArgument) {
  const Model& model = *outcome_->model;
  const auto code = [&](const v1::StreamLevelsRequest& request) {
    return status_of([&] { plan_stream(model, request); }).error_code();
  };
  v1::StreamLevelsRequest neither;
  neither.mutable_detail()->set_point_budget(10);
  EXPECT_EQ(code(neither), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest camera;
  v1::StreamLevelOfDetail* d = camera.mutable_detail();
  wire::to_proto(Vec3(0, 0, 1), d->mutable_camera_position());
  d->set_vertical_fov_degrees(60);
  d->set_viewport_height_px(800);
  d->set_max_screen_error_px(2);
  EXPECT_NO_THROW(plan_stream(model, camera));
  v1::StreamLevelsRequest both = camera;
  both.mutable_detail()->set_target_spacing(0.1);
  EXPECT_EQ(code(both), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest wide = camera;
  wide.mutable_detail()->set_vertical_fov_degrees(180);
  EXPECT_EQ(code(wide), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest no_viewport = camera;
  no_viewport.mutable_detail()->set_viewport_height_px(0);
  EXPECT_EQ(code(no_viewport), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest negative;
  negative.mutable_detail()->set_target_spacing(-1);
  EXPECT_EQ(code(negative), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest details = camera;
  details.set_mode(v1::TRANSFER_MODE_DETAILS);
  EXPECT_EQ(code(details), grpc::StatusCode::INVALID_ARGUMENT);
}

}  // namespace
}  // namespace mps::server
