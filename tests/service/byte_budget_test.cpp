// Progressive transfer at single-shot cost (issue 16 §1): the whole points-mode stream of a
// hierarchy, positions only, in any order and quantized relative to each level's spacing, against
// one Draco kd-tree encoding of the finest level at the same bits (draco_encoder -point_cloud
// -qp BITS -cl 7). The bar: at most 1.5x the bytes, and the finest level's max error no larger.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <string>

#include "logic.h"
#include "mps/error.h"
#include "mps/io.h"
#include "mps/wire/assembler.h"
#include "mps/wire/codec.h"
#include "shapes.h"
#include "shared_data.h"

namespace mps::server {
namespace {

double max_error(const PointSet& got, const PointSet& reference) {
  double worst = 0;
  for (std::size_t i = 0; i < got.size(); ++i) {
    worst = std::max(worst, (got.positions[i] - reference.positions[i]).cwiseAbs().maxCoeff());
  }
  return worst;
}

// Max coordinate error of `got` against `reference` when the order may differ: each decoded
// point against its nearest reference point is a lower bound, so compare sorted coordinates
// instead, which a quantization that moves each point by at most e moves by at most e too.
double max_error_any_order(const PointSet& got, const PointSet& reference) {
  double worst = 0;
  for (int c = 0; c < 3; ++c) {
    std::vector<double> a, b;
    for (const Vec3& p : got.positions) a.push_back(p[c]);
    for (const Vec3& p : reference.positions) b.push_back(p[c]);
    std::sort(a.begin(), a.end());
    std::sort(b.begin(), b.end());
    for (std::size_t i = 0; i < a.size(); ++i) worst = std::max(worst, std::abs(a[i] - b[i]));
  }
  return worst;
}

struct Budget {
  std::size_t stream_bytes = 0;
  std::size_t single_shot_bytes = 0;
  double stream_max_error = 0;
  double single_shot_max_error = 0;
  double ratio() const { return double(stream_bytes) / double(single_shot_bytes); }
};

Budget measure(const AnalysisOutcome& analysis, int bits) {
  const Model& model = *analysis.model;
  const PointSet& finest = model.level(model.level_count() - 1);
  v1::StreamLevelsRequest request;
  request.set_positions_only(true);
  request.set_any_order(true);
  request.mutable_quantization()->set_position_bits(std::uint32_t(bits));
  request.mutable_quantization()->set_spacing_relative(true);
  const StreamPlan plan = plan_stream(model, request);
  Budget out;
  wire::StreamAssembler assembler;
  PointSet received;
  const Emit emit = [&](const v1::StreamLevelsResponse& m) {
    if (m.has_chunk()) out.stream_bytes += m.chunk().data().size();
    if (auto level = assembler.add(m)) {
      if (level->level == model.level_count() - 1) received = std::move(level->points);
    }
    return true;
  };
  EXPECT_TRUE(stream_version("h1", Snapshot{analysis.model, 1}, plan, emit, [] { return false; }));
  EXPECT_EQ(received.size(), finest.size());
  out.stream_max_error = max_error_any_order(received, finest);

  wire::PointEncoding single;
  single.position_bits = bits;
  single.with_normals = false;
  single.any_order = true;
  single.speed = 3;  // draco_encoder -cl 7
  const std::string shot = wire::encode_points(finest, single);
  out.single_shot_bytes = shot.size();
  out.single_shot_max_error = max_error_any_order(wire::decode_points(shot), finest);
  return out;
}

void expect_within_budget(const PointSet& input, const std::string& name) {
  const AnalysisOutcome analysis = run_analysis(input, v1::AnalysisOptions{});
  for (int bits : {11, 14}) {
    const Budget b = measure(analysis, bits);
    std::cerr << name << " at " << bits << " bits: the stream takes " << b.stream_bytes
              << " bytes, " << b.ratio() << "x one download of the finest level ("
              << b.single_shot_bytes << "); finest max error " << b.stream_max_error
              << " against " << b.single_shot_max_error << "\n";
    EXPECT_LE(b.ratio(), 1.5) << name << " at " << bits << " bits";
    EXPECT_LE(b.stream_max_error, b.single_shot_max_error * (1 + 1e-9)) << name;
  }
}

TEST(ByteBudget, APointsStreamCostsAtMostOneAndAHalfDownloadsOfAGeneratedShape) {
  expect_within_budget(test::bumpy_sphere(60000), "bumpy sphere, 60k points");
}

TEST(ByteBudget, APointsStreamCostsAtMostOneAndAHalfDownloadsOfTheIgeaStandIn) {
  MPS_SHARED_DATA_FILE_OR_SKIP(path, "happy-1m.ply");
  const PointSet full = read_point_set(path);
  PointSet every8th;  // the Igea stand-in of bench/: 137k points of a merged scan
  for (std::size_t i = 0; i < full.size(); i += 8) every8th.positions.push_back(full.positions[i]);
  expect_within_budget(every8th, "happy-1m every 8th point");
}

TEST(ByteBudget, APointsStreamCostsAtMostOneAndAHalfDownloadsOfTheBunny) {
  MPS_SHARED_DATA_FILE_OR_SKIP(path, "bunny.ply");
  expect_within_budget(read_point_set(path), "bunny");
}

// Without the two options the order and the bits are kept: the bytes are those of before, and
// the levels decode to the points in order (what edits by index and details mode rely on).
TEST(ByteBudget, ByDefaultEveryLevelKeepsItsOrderAndItsBits) {
  const PointSet input = test::bumpy_sphere(20000);
  const AnalysisOutcome analysis = run_analysis(input, v1::AnalysisOptions{});
  v1::StreamLevelsRequest request;
  request.mutable_quantization()->set_position_bits(14);
  const StreamPlan plan = plan_stream(*analysis.model, request);
  EXPECT_FALSE(plan.points.any_order);
  EXPECT_FALSE(plan.spacing_relative);
  wire::StreamAssembler assembler;
  int levels = 0;
  const Emit emit = [&](const v1::StreamLevelsResponse& m) {
    if (auto level = assembler.add(m)) {
      const PointSet& expected = analysis.model->level(level->level);
      const double side = bounding_box(expected.positions).largest_side();
      EXPECT_LE(max_error(level->points, expected), side / (1 << 14)) << "level " << level->level;
      ++levels;
    }
    return true;
  };
  EXPECT_TRUE(stream_version("h1", Snapshot{analysis.model, 1}, plan, emit, [] { return false; }));
  EXPECT_EQ(levels, analysis.model->level_count());
  // Details mode reads the order of the levels: any_order is refused there.
  request.set_mode(v1::TRANSFER_MODE_DETAILS);
  request.set_any_order(true);
  EXPECT_THROW(plan_stream(*analysis.model, request), InvalidInput);
}

}  // namespace
}  // namespace mps::server
