// Details mode over a region (issue 25, StreamRegion in mps.proto): the client's synthesis of a
// lossless details region stream gives, at the target level, exactly the hierarchy's points inside
// the box (positions and normals, bit for bit), for boxes that cut through the tiles of a tiled
// hierarchy; a box outside the model gives empty levels; a quantized one gives the whole quantized
// details stream's points inside the box (its closure taken over the levels that client makes);
// what is not supported yet is INVALID_ARGUMENT.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include "analysed.h"
#include "logic.h"
#include "mps/wire/assembler.h"
#include "mps/wire/convert.h"
#include "payload_cache.h"
#include "registry.h"
#include "shapes.h"
#include "status_of.h"
#include "stream.h"
#include "stream_plan.h"
#include "stream_region_details.h"
#include "stream_region_source.h"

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
  std::size_t bytes = 0;
};

Received receive(const Snapshot& snapshot, const v1::StreamLevelsRequest& request,
                 PayloadCache* cache = nullptr) {
  wire::StreamAssembler assembler;
  Received out;
  const StreamPlan plan = plan_stream(*snapshot.model, request);
  const bool done = stream_version(
      "h1", snapshot, plan,
      [&](const v1::StreamLevelsResponse& m) {
        if (m.has_header()) out.header = m.header();
        if (m.has_chunk()) out.bytes += m.chunk().data().size();
        if (auto level = assembler.add(m)) out.levels.push_back(std::move(*level));
        return true;
      },
      [] { return false; }, cache);
  EXPECT_TRUE(done);
  return out;
}

// The points of `level` inside the closed box, in order, computed without the server's code.
PointSet inside_box(const PointSet& level, const Vec3& min, const Vec3& max) {
  PointSet out;
  for (std::size_t i = 0; i < level.size(); ++i) {
    const Vec3& p = level.positions[i];
    if ((p.array() >= min.array()).all() && (p.array() <= max.array()).all()) {
      out.positions.push_back(p);
      out.normals.push_back(level.normals[i]);
    }
  }
  return out;
}

v1::StreamLevelsRequest details_request(bool lossless) {
  v1::StreamLevelsRequest request;
  request.set_mode(v1::TRANSFER_MODE_DETAILS);
  request.mutable_quantization()->set_lossless(lossless);
  request.add_accepted_encodings(v1::LEVEL_ENCODING_DRACO);
  request.add_accepted_encodings(v1::LEVEL_ENCODING_DETAILS);
  return request;
}

// A height field analysed in tiles of at most 1,500 finest points (several tiles), four levels.
class RegionDetails : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    static const AnalysisOutcome outcome = [] {
      v1::AnalysisOptions options;
      options.set_levels(4);
      options.set_min_level_points(100);
      options.set_tile_points(1500);
      return run_analysis(test::height_field(90, 0.1), options);
    }();
    outcome_ = &outcome;
  }
  static const AnalysisOutcome* outcome_;
};
const AnalysisOutcome* RegionDetails::outcome_ = nullptr;

// Boxes that cut the model (and its tiles) at odd places, one of them a thin slab.
const std::vector<std::pair<Vec3, Vec3>>& cutting_boxes() {
  static const std::vector<std::pair<Vec3, Vec3>> boxes = {
      {Vec3(-0.37, -0.81, -1), Vec3(0.29, 0.13, 1)},
      {Vec3(0.05, -1, -0.02), Vec3(0.11, 1, 0.5)},
      {Vec3(0.6, 0.6, -1), Vec3(2, 2, 1)}};
  return boxes;
}

TEST_F(RegionDetails, TheModelIsTiledAndSynthesizesFromTheBase) {
  EXPECT_GT(outcome_->stats.tiles.finest_tiles(), 3u);
  EXPECT_EQ(outcome_->model->anchor_level(), 0);
  EXPECT_EQ(outcome_->model->level_count(), 4);
}

TEST_F(RegionDetails, LosslessTargetLevelIsExactlyTheHierarchysPointsInsideTheBox) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  const Received whole = receive(snapshot, details_request(true));
  for (const int target : {model.level_count() - 1, 2}) {
    for (const auto& [min, max] : cutting_boxes()) {
      v1::StreamLevelsRequest request = details_request(true);
      request.set_target_level(std::uint32_t(target));
      set_box(request, min, max);
      const Received got = receive(snapshot, request);
      ASSERT_EQ(int(got.levels.size()), target + 1);
      EXPECT_TRUE(got.header.has_details_region());
      for (int l = 1; l <= target; ++l) {
        EXPECT_EQ(got.levels[l].encoding, v1::LEVEL_ENCODING_DETAILS) << "level " << l;
      }
      const PointSet expected = inside_box(model.level(target), min, max);
      ASSERT_GT(expected.size(), 0u);
      const PointSet& synthesized = got.levels[target].points;
      EXPECT_EQ(synthesized.positions, expected.positions) << "target " << target;
      EXPECT_EQ(synthesized.normals, expected.normals) << "target " << target;
      // A part of the model costs a part of the whole details stream's bytes.
      EXPECT_LT(got.bytes, whole.bytes);
    }
  }
}

// After an edit of level 1 the details start from there (the anchor): levels 0 and 1 go as
// points (level 0 with its margin, level 1 cut to the closure), the finer ones as details.
TEST_F(RegionDetails, AnEditedModelSynthesizesFromItsAnchor) {
  PointSet level = outcome_->model->level(1);
  Affine3x4 m = identity_affine();
  m(2, 3) = 0.05;
  transform_region(level, m, Vec3(0.1, -0.2, 0), 0.4);
  const auto edited = std::make_shared<const Model>(outcome_->model->deformed(1, std::move(level)));
  ASSERT_EQ(edited->anchor_level(), 1);
  const Snapshot snapshot{edited, 2};
  const int finest = edited->level_count() - 1;
  for (const auto& [min, max] : cutting_boxes()) {
    v1::StreamLevelsRequest request = details_request(true);
    set_box(request, min, max);
    const Received got = receive(snapshot, request);
    ASSERT_EQ(int(got.levels.size()), finest + 1);
    EXPECT_EQ(got.header.last_points_level(), 1u);
    EXPECT_NE(got.levels[1].encoding, v1::LEVEL_ENCODING_DETAILS);
    const PointSet expected = inside_box(edited->level(finest), min, max);
    EXPECT_EQ(got.levels[finest].points.positions, expected.positions);
    EXPECT_EQ(got.levels[finest].points.normals, expected.normals);
  }
}

TEST_F(RegionDetails, PlanesCutTheTargetLevelToo) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  v1::StreamLevelsRequest request = details_request(true);
  set_box(request, Vec3(-1, -1, -1), Vec3(1, 1, 1));
  // x + y >= 0.3: a diagonal cut through the tiles.
  v1::RegionPlane* plane = request.mutable_region()->add_planes();
  wire::to_proto(Vec3(1, 1, 0), plane->mutable_normal());
  plane->set_offset(-0.3);
  const Received got = receive(snapshot, request);
  const int finest = model.level_count() - 1;
  const PointSet in_box = inside_box(model.level(finest), Vec3(-1, -1, -1), Vec3(1, 1, 1));
  PointSet expected;
  for (std::size_t i = 0; i < in_box.size(); ++i) {
    if (in_box.positions[i].x() + in_box.positions[i].y() - 0.3 < 0) continue;
    expected.positions.push_back(in_box.positions[i]);
    expected.normals.push_back(in_box.normals[i]);
  }
  ASSERT_GT(expected.size(), 0u);
  ASSERT_LT(expected.size(), in_box.size());
  EXPECT_EQ(got.levels[finest].points.positions, expected.positions);
  EXPECT_EQ(got.levels[finest].points.normals, expected.normals);
}

TEST_F(RegionDetails, TheWholeBoxGivesTheWholeTargetLevel) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  v1::StreamLevelsRequest request = details_request(true);
  set_box(request, Vec3(-5, -5, -5), Vec3(5, 5, 5));
  const Received got = receive(snapshot, request);
  const int finest = model.level_count() - 1;
  EXPECT_EQ(got.levels[finest].points.positions, model.level(finest).positions);
  EXPECT_EQ(got.levels[finest].points.normals, model.level(finest).normals);
}

TEST_F(RegionDetails, ABoxOutsideTheModelStreamsEmptyLevels) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  for (const bool lossless : {true, false}) {
    v1::StreamLevelsRequest request = details_request(lossless);
    set_box(request, Vec3(10, 10, 10), Vec3(11, 11, 11));
    const Received got = receive(snapshot, request);
    ASSERT_EQ(int(got.levels.size()), model.level_count());
    for (const wire::ReceivedLevel& level : got.levels) EXPECT_EQ(level.points.size(), 0u);
  }
}

TEST_F(RegionDetails, QuantizedIsTheWholeQuantizedStreamInsideTheBox) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  const int finest = model.level_count() - 1;
  for (const int bits : {0, 12, -1}) {
    v1::StreamLevelsRequest base = details_request(false);
    base.mutable_quantization()->set_detail_bits(std::uint32_t(std::max(bits, 0)));
    if (bits < 0) {  // raw float32 points level
      base.clear_accepted_encodings();
      base.add_accepted_encodings(v1::LEVEL_ENCODING_RAW_FLOAT32);
      base.add_accepted_encodings(v1::LEVEL_ENCODING_DETAILS);
    }
    const Received whole = receive(snapshot, base);
    for (const auto& [min, max] : cutting_boxes()) {
      v1::StreamLevelsRequest request = base;
      set_box(request, min, max);
      const Received got = receive(snapshot, request);
      const PointSet expected = inside_box(whole.levels[finest].points, min, max);
      ASSERT_GT(expected.size(), 0u);
      EXPECT_EQ(got.levels[finest].points.positions, expected.positions) << "bits " << bits;
      EXPECT_EQ(got.levels[finest].points.normals, expected.normals) << "bits " << bits;
    }
  }
}

TEST_F(RegionDetails, RepeatedRegionsComeFromTheCacheAsTheSameBytes) {
  const Snapshot snapshot{outcome_->model, 1};
  PayloadCache cache;
  cache.set_room([] { return std::size_t(1) << 30; });
  cache.set_current("h1", 1);
  v1::StreamLevelsRequest request = details_request(true);
  set_box(request, cutting_boxes()[0].first, cutting_boxes()[0].second);
  const Received uncached = receive(snapshot, request);
  const Received first = receive(snapshot, request, &cache);
  const std::uint64_t encoded = cache.encoded();
  const Received second = receive(snapshot, request, &cache);
  EXPECT_EQ(cache.encoded(), encoded);  // the second stream encoded nothing
  EXPECT_GE(cache.hits(), std::uint64_t(outcome_->model->level_count()));
  EXPECT_EQ(first.bytes, uncached.bytes);
  EXPECT_EQ(second.levels.back().points.positions, uncached.levels.back().points.positions);
  // Quantized: the points level's payload is made from the whole level's (a second cache entry,
  // made while the first is), and a repeat encodes nothing either.
  v1::StreamLevelsRequest quantized = details_request(false);
  set_box(quantized, cutting_boxes()[0].first, cutting_boxes()[0].second);
  const Received q_first = receive(snapshot, quantized, &cache);
  const std::uint64_t q_encoded = cache.encoded();
  const Received q_second = receive(snapshot, quantized, &cache);
  EXPECT_EQ(cache.encoded(), q_encoded);
  EXPECT_EQ(q_first.bytes, q_second.bytes);
  EXPECT_EQ(q_first.levels.back().points.positions, q_second.levels.back().points.positions);
  // Another target level is another closure, so other entries.
  const std::uint64_t before_target = cache.encoded();
  request.set_target_level(2);
  receive(snapshot, request, &cache);
  EXPECT_GT(cache.encoded(), before_target);
}

TEST_F(RegionDetails, ClosureCoversTheReadsAndKeepsTheLevelsOrder) {
  const Model& model = *outcome_->model;
  StreamRegion region;
  region.min = cutting_boxes()[0].first;
  region.max = cutting_boxes()[0].second;
  const int finest = model.level_count() - 1;
  const RegionClosure closure = region_closure(model, region, 0, finest);
  for (int l = 0; l <= finest; ++l) {
    const std::vector<Index>& kept = closure.level(l);
    EXPECT_TRUE(std::is_sorted(kept.begin(), kept.end()));
    EXPECT_LT(kept.size(), model.point_count(l)) << "level " << l;
    EXPECT_GT(kept.size(), 0u) << "level " << l;
  }
  // Every triangle vertex of a kept point is kept (details_subset would throw otherwise).
  for (int l = 1; l <= finest; ++l) {
    EXPECT_NO_THROW(details_subset(model.hierarchy().details[std::size_t(l)], closure.level(l),
                                   closure.level(l - 1)));
  }
}

// A follower of a details region (StreamRegion in mps.proto): a lossless one gets the versions
// that change what its closure makes, a quantized one every version.
TEST_F(RegionDetails, AFollowerGetsTheEditsThatReachTheClosureAndNotTheOthers) {
  const Model& model = *outcome_->model;
  v1::StreamLevelsRequest request = details_request(true);
  request.set_follow(true);
  set_box(request, Vec3(0.4, 0.4, -1), Vec3(1.2, 1.2, 1));
  const StreamPlan plan = plan_stream(model, request);
  const auto lifted = [&](const Vec3& center) {
    PointSet level = model.level(0);
    Affine3x4 m = identity_affine();
    m(2, 3) = 0.05;
    transform_region(level, m, center, 0.25);
    return model.deformed(0, std::move(level));
  };
  const Model far = lifted(Vec3(-0.7, -0.7, 0));
  const Model near = lifted(Vec3(0.8, 0.8, 0));
  EXPECT_FALSE(reaches_region(model, model, plan));
  EXPECT_FALSE(reaches_region(model, far, plan));
  EXPECT_TRUE(reaches_region(model, near, plan));
  // What the follower skipped is what it holds: the far edit's stream is the same bytes.
  const Received before = receive(Snapshot{outcome_->model, 1}, request);
  const Received after = receive(Snapshot{std::make_shared<const Model>(far), 2}, request);
  ASSERT_EQ(before.levels.size(), after.levels.size());
  for (std::size_t l = 0; l < before.levels.size(); ++l) {
    EXPECT_EQ(before.levels[l].points.positions, after.levels[l].points.positions) << l;
    EXPECT_EQ(before.levels[l].points.normals, after.levels[l].points.normals) << l;
  }
  const Received moved = receive(Snapshot{std::make_shared<const Model>(near), 3}, request);
  EXPECT_NE(moved.levels.back().points.positions, before.levels.back().points.positions);
  v1::StreamLevelsRequest quantized = request;
  quantized.mutable_quantization()->set_lossless(false);
  EXPECT_TRUE(reaches_region(model, far, plan_stream(model, quantized)));
}

TEST_F(RegionDetails, WhatIsNotSupportedOverARegionIsInvalidArgument) {
  const Model& model = *outcome_->model;
  const auto code = [&](const v1::StreamLevelsRequest& request) {
    return status_of([&] { plan_stream(model, request); }).error_code();
  };
  v1::StreamLevelsRequest base = details_request(false);
  set_box(base, Vec3(0, 0, 0), Vec3(1, 1, 1));
  EXPECT_NO_THROW(plan_stream(model, base));
  v1::StreamLevelsRequest grouped = base;
  grouped.set_any_order(true);
  EXPECT_EQ(code(grouped), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest live = base;
  live.add_band_factors(0.5);
  EXPECT_EQ(code(live), grpc::StatusCode::INVALID_ARGUMENT);
  v1::StreamLevelsRequest lod = base;
  lod.mutable_detail()->set_target_spacing(0.1);
  EXPECT_EQ(code(lod), grpc::StatusCode::INVALID_ARGUMENT);
}

}  // namespace
}  // namespace mps::server
