// Issue 25: a region follower that accepts deltas (points mode; lossless Draco, RAW_FLOAT64 or
// RAW_FLOAT32) gets each later version's levels as the changed points of the region's part of
// each level, against the version it holds; applied, its levels are a fresh region stream's, bit
// for bit, in fewer bytes. A level whose region part gained or lost points (an edit across the
// border) comes whole, still exact. Quantized Draco and a level of detail send whole levels.
// In process (stream_version with the base the follow loop passes), so every case is made on
// purpose: no timing.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cstring>
#include <memory>
#include <set>
#include <thread>

#include "analysed.h"
#include "fault_points.h"
#include "logic.h"
#include "loopback_server.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/assembler.h"
#include "mps/wire/convert.h"
#include "payload_cache.h"
#include "registry.h"
#include "service.h"
#include "stream.h"
#include "stream_plan.h"

namespace mps::server {
namespace {

bool same_bits(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  return a.size() == b.size() &&
         (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(Vec3)) == 0);
}

// One version's part of a stream, through `assembler` (a follower's keeps what it held).
struct Part {
  v1::StreamHeader header;
  std::vector<wire::ReceivedLevel> levels;
  std::size_t bytes = 0;
  std::size_t delta_levels = 0;
};

Part receive(wire::StreamAssembler& assembler, const Snapshot& snapshot,
             const v1::StreamLevelsRequest& request, const Snapshot* base = nullptr,
             PayloadCache* cache = nullptr) {
  Part out;
  const StreamPlan plan = plan_stream(*snapshot.model, request);
  const bool done = stream_version(
      "h1", snapshot, plan,
      [&](const v1::StreamLevelsResponse& m) {
        if (m.has_header()) out.header = m.header();
        if (m.has_chunk()) out.bytes += m.chunk().data().size();
        if (auto level = assembler.add(m)) {
          if (level->delta_base_version != 0) ++out.delta_levels;
          out.levels.push_back(std::move(*level));
        }
        return true;
      },
      [] { return false; }, cache, base);
  EXPECT_TRUE(done);
  return out;
}

// A fresh stream of `snapshot`: what the follower must hold after its deltas.
Part fresh(const Snapshot& snapshot, const v1::StreamLevelsRequest& request) {
  wire::StreamAssembler assembler;
  return receive(assembler, snapshot, request);
}

v1::StreamLevelsRequest follower(v1::LevelEncoding encoding, bool lossless) {
  v1::StreamLevelsRequest request;
  request.set_follow(true);
  request.set_accept_deltas(true);
  request.mutable_quantization()->set_lossless(lossless);
  request.add_accepted_encodings(encoding);
  v1::BoundingBox* box = request.mutable_region()->mutable_box();
  wire::to_proto(Vec3(-0.55, -0.5, -1), box->mutable_min());
  wire::to_proto(Vec3(0.45, 0.6, 1), box->mutable_max());
  return request;
}

// Level `level` of `model` moved by `shift` inside the ball (center, radius), smoothly.
Snapshot edited(const Model& model, std::uint64_t version, int level, const Vec3& center,
                Scalar radius, const Vec3& shift) {
  PointSet points = model.level(level);
  Affine3x4 m = identity_affine();
  m.col(3) = shift;
  transform_region(points, m, center, radius);
  return Snapshot{std::make_shared<const Model>(model.deformed(level, std::move(points))), version};
}

class RegionDeltas : public ::testing::Test {
 protected:
  static const Snapshot& v1() {
    static const Snapshot snapshot{test::analysed_height_field(60).outcome.model, 1};
    return snapshot;
  }
  // Edits of the finest level (2), which change only the points they move: the coarser levels
  // stay as they were (an edit of level 0 synthesizes the finer ones again, and on a model this
  // small its reach covers most of the box).
  // A lift inside the box, away from its faces: every level's region part keeps its points.
  static const Snapshot& inside_edit() {
    static const Snapshot s = edited(*v1().model, 2, 2, Vec3(0, 0, 0), 0.15, Vec3(0, 0, 0.04));
    return s;
  }
  // A push across the box's +x face: points of the finest level leave the region.
  static const Snapshot& across_edit() {
    static const Snapshot s = edited(*v1().model, 2, 2, Vec3(0.45, 0, 0), 0.2, Vec3(0.1, 0, 0));
    return s;
  }
};

// The follower's levels of the new version against a fresh stream's, bit for bit.
void expect_holds_fresh(const Part& followed, const Part& expected, bool normals) {
  ASSERT_EQ(followed.levels.size(), expected.levels.size());
  for (std::size_t l = 0; l < expected.levels.size(); ++l) {
    EXPECT_TRUE(same_bits(followed.levels[l].points.positions,
                          expected.levels[l].points.positions)) << "level " << l;
    if (normals) {
      EXPECT_TRUE(same_bits(followed.levels[l].points.normals,
                            expected.levels[l].points.normals)) << "level " << l;
    }
  }
}

TEST_F(RegionDeltas, AnEditInsideTheBoxComesAsDeltasThatGiveTheFreshRegion) {
  for (const auto& [encoding, lossless] :
       {std::pair{v1::LEVEL_ENCODING_DRACO, true}, std::pair{v1::LEVEL_ENCODING_RAW_FLOAT64, true},
        std::pair{v1::LEVEL_ENCODING_RAW_FLOAT32, false}}) {
    SCOPED_TRACE(v1::LevelEncoding_Name(encoding));
    const v1::StreamLevelsRequest request = follower(encoding, lossless);
    wire::StreamAssembler assembler;
    const Part first = receive(assembler, v1(), request);
    EXPECT_TRUE(first.header.deltas());
    EXPECT_EQ(first.delta_levels, 0u);
    const Part second = receive(assembler, inside_edit(), request, &v1());
    const Part expected = fresh(inside_edit(), request);
    expect_holds_fresh(second, expected, true);
    // Every level comes as a delta: the coarser ones empty (the edit kept them), the finest
    // with the points it moved, fewer than half of the region's.
    EXPECT_EQ(second.delta_levels, second.levels.size());
    for (const wire::ReceivedLevel& level : second.levels) {
      EXPECT_EQ(level.delta_base_version, 1u) << "level " << level.level;
      if (level.level < 2) EXPECT_EQ(level.delta_points, 0u) << "level " << level.level;
    }
    EXPECT_GT(second.levels.back().delta_points, 0u);
    EXPECT_LE(second.levels.back().delta_points * 2, second.levels.back().points.size());
    EXPECT_LT(second.bytes * 2, expected.bytes);
    // The region's part is smaller than the level: a whole-level delta would not fit it.
    EXPECT_LT(expected.levels.back().points.size(), inside_edit().model->point_count(2));
  }
}

TEST_F(RegionDeltas, AnEditAcrossTheBorderSendsTheLevelsItChangesTheCountOfWhole) {
  const v1::StreamLevelsRequest request = follower(v1::LEVEL_ENCODING_DRACO, true);
  wire::StreamAssembler assembler;
  const Part first = receive(assembler, v1(), request);
  const Part second = receive(assembler, across_edit(), request, &v1());
  const Part expected = fresh(across_edit(), request);
  expect_holds_fresh(second, expected, true);
  // The finest level lost points (the box has margin 0 there): it comes whole.
  ASSERT_LT(expected.levels.back().points.size(), first.levels.back().points.size());
  EXPECT_EQ(second.levels.back().delta_base_version, 0u);
  for (std::size_t l = 0; l < second.levels.size(); ++l) {
    const bool same_count = first.levels[l].points.size() == expected.levels[l].points.size();
    if (!same_count) EXPECT_EQ(second.levels[l].delta_base_version, 0u) << "level " << l;
  }
  // A later edit inside the box is a delta against what the follower then holds (version 2's
  // region, part of it received whole).
  const Snapshot third = edited(*across_edit().model, 3, 2, Vec3(-0.1, 0.1, 0), 0.15,
                                Vec3(0, 0, -0.03));
  const Part after = receive(assembler, third, request, &across_edit());
  expect_holds_fresh(after, fresh(third, request), true);
  EXPECT_EQ(after.levels.back().delta_base_version, 2u);
}

TEST_F(RegionDeltas, ABoxOutsideTheModelGetsEmptyDeltasOfEmptyLevels) {
  v1::StreamLevelsRequest request = follower(v1::LEVEL_ENCODING_DRACO, true);
  v1::BoundingBox* box = request.mutable_region()->mutable_box();
  wire::to_proto(Vec3(5, 5, 5), box->mutable_min());
  wire::to_proto(Vec3(6, 6, 6), box->mutable_max());
  wire::StreamAssembler assembler;
  receive(assembler, v1(), request);
  const Part second = receive(assembler, inside_edit(), request, &v1());
  EXPECT_EQ(second.delta_levels, second.levels.size());
  EXPECT_EQ(second.bytes, 0u);
  for (const wire::ReceivedLevel& level : second.levels) EXPECT_TRUE(level.points.empty());
}

TEST_F(RegionDeltas, RepeatedFollowersGetTheCachedDeltaAsTheSameBytes) {
  PayloadCache cache;
  cache.set_room([] { return std::size_t(1) << 30; });
  cache.set_current("h1", 2);
  const v1::StreamLevelsRequest request = follower(v1::LEVEL_ENCODING_DRACO, true);
  wire::StreamAssembler a;
  wire::StreamAssembler b;
  receive(a, v1(), request);
  receive(b, v1(), request);
  const Part first = receive(a, inside_edit(), request, &v1(), &cache);
  const std::uint64_t encoded = cache.encoded();
  EXPECT_GT(encoded, 0u);
  const Part second = receive(b, inside_edit(), request, &v1(), &cache);
  EXPECT_EQ(cache.encoded(), encoded);  // the second follower encoded nothing
  EXPECT_GE(cache.hits(), std::uint64_t(second.levels.size()));
  EXPECT_EQ(first.bytes, second.bytes);
  EXPECT_EQ(second.delta_levels, second.levels.size());
  expect_holds_fresh(second, fresh(inside_edit(), request), true);
}

TEST_F(RegionDeltas, QuantizedDracoAndALevelOfDetailSendWholeLevels) {
  v1::StreamLevelsRequest quantized = follower(v1::LEVEL_ENCODING_DRACO, false);
  wire::StreamAssembler q;
  receive(q, v1(), quantized);
  const Part q_second = receive(q, inside_edit(), quantized, &v1());
  EXPECT_FALSE(q_second.header.deltas());
  EXPECT_EQ(q_second.delta_levels, 0u);

  v1::StreamLevelsRequest detail = follower(v1::LEVEL_ENCODING_DRACO, true);
  detail.mutable_detail()->set_target_spacing(1e-9);
  wire::StreamAssembler d;
  receive(d, v1(), detail);
  const Part d_second = receive(d, inside_edit(), detail, &v1());
  EXPECT_FALSE(d_second.header.deltas());
  EXPECT_EQ(d_second.delta_levels, 0u);
  expect_holds_fresh(d_second, fresh(inside_edit(), detail), true);
}

// Through the follow loop of an in-process server: a region follower that accepts deltas looks
// at an edit outside its box and skips it (fault point stream.region-skipped, so that the test
// does not depend on when the follower woke), then gets the edit inside the box as deltas against
// version 1, the version it holds, not the skipped one.
class RegionDeltaFollowers : public ::testing::Test {
 protected:
  void SetUp() override {
    registry_ = std::make_unique<Registry>(Limits{});
    service_ = std::make_unique<MpsService>(*registry_);
    server_ = test::serve_on_loopback(*service_, &port_);
    ASSERT_NE(port_, 0);
    const test::AnalysedModel& analysed = test::analysed_height_field(60);
    id_ = registry_->add("field", analysed.input);
    registry_->install(id_, 0, analysed.outcome.model, analysed.outcome.stats);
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
  // Lifts the finest level (2) near (x, y); returns the new version.
  std::uint64_t lift(double x, double y) const {
    v1::EditRequest edit;
    edit.set_id(id_);
    edit.set_wait_for_levels(true);
    v1::RegionEdit* region = edit.mutable_region();
    region->set_level(2);
    Affine3x4 m = identity_affine();
    m(2, 3) = 0.05;
    wire::to_proto(m, region->mutable_transform());
    wire::to_proto(Vec3(x, y, 0), region->mutable_center());
    region->set_radius(0.15);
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

TEST_F(RegionDeltaFollowers, TheEditInsideComesAsDeltasAgainstTheVersionHeld) {
  v1::StreamLevelsRequest request = follower(v1::LEVEL_ENCODING_DRACO, true);
  request.set_id(id_);
  std::set<std::uint64_t> headers;
  std::vector<wire::ReceivedLevel> last;  // the levels of the last version, as held
  std::atomic<std::uint64_t> complete{0};
  std::string error;
  std::thread reader_thread([&] {
    const auto s = stub();
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(120));
    auto reader = s->StreamLevels(&context, request);
    wire::StreamAssembler assembler;
    v1::StreamLevelsResponse message;
    try {
      while (reader->Read(&message)) {
        if (message.has_header()) {
          headers.insert(message.version());
          last.clear();
        }
        auto level = assembler.add(message);
        if (!level) continue;
        last.push_back(std::move(*level));
        if (last.size() == assembler.header().level_count()) complete = assembler.version();
        if (complete >= 3) break;
      }
    } catch (const std::exception& e) {
      error = e.what();
      complete = 3;  // wakes the test
    }
    context.TryCancel();
  });
  const auto wait_for = [&](std::uint64_t at_least) {
    const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(60);
    while (complete.load() < at_least && std::chrono::steady_clock::now() < until) {
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
    }
    return complete.load() >= at_least;
  };
  fault::Armed counted("stream.region-skipped=pause(0)");
  EXPECT_TRUE(wait_for(1));
  EXPECT_EQ(lift(-0.8, 0.8), 2u);  // outside the box (x < -0.55)
  EXPECT_TRUE(fault::wait_for_hits("stream.region-skipped", 1, std::chrono::seconds(60)));
  EXPECT_EQ(lift(0, 0), 3u);  // inside
  EXPECT_TRUE(wait_for(3));
  reader_thread.join();
  ASSERT_EQ(error, "");
  EXPECT_EQ(headers, (std::set<std::uint64_t>{1, 3}));
  const Part expected = fresh(registry_->snapshot(id_, 3), request);
  ASSERT_EQ(last.size(), expected.levels.size());
  for (std::size_t l = 0; l < last.size(); ++l) {
    EXPECT_EQ(last[l].delta_base_version, 1u) << "level " << l;
    EXPECT_TRUE(same_bits(last[l].points.positions, expected.levels[l].points.positions)) << l;
    EXPECT_TRUE(same_bits(last[l].points.normals, expected.levels[l].points.normals)) << l;
  }
  EXPECT_GT(last.back().delta_points, 0u);
}

}  // namespace
}  // namespace mps::server
