// Progressive transfer at single-shot cost (issue 16 §1): the whole points-mode stream of a
// hierarchy, positions only, in any order and quantized relative to each level's spacing, against
// one Draco kd-tree encoding of the finest level at the same bits (draco_encoder -point_cloud
// -qp BITS -cl 7). The bar: at most 1.5x the bytes, and the finest level's max error no larger.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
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

/// The reference: one Draco download of the finest level, positions only, any order, at `bits`.
void measure_single_shot(const PointSet& finest, int bits, Budget& out) {
  wire::PointEncoding single;
  single.position_bits = bits;
  single.with_normals = false;
  single.any_order = true;
  single.speed = 3;  // draco_encoder -cl 7
  const std::string shot = wire::encode_points(finest, single);
  out.single_shot_bytes = shot.size();
  out.single_shot_max_error = max_error_any_order(wire::decode_points(shot), finest);
}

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

  measure_single_shot(finest, bits, out);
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

// Details mode: the base level as points, every finer level as detail tuples, quantized with the
// error budget of the position bits; with any_order, grouped by t0 (MPD3). Prints the bytes per
// field and level.
Budget measure_details(const AnalysisOutcome& analysis, int bits, bool any_order,
                       const std::string& name) {
  const Model& model = *analysis.model;
  const PointSet& finest = model.level(model.level_count() - 1);
  v1::StreamLevelsRequest request;
  request.set_mode(v1::TRANSFER_MODE_DETAILS);
  request.set_any_order(any_order);
  request.mutable_quantization()->set_position_bits(std::uint32_t(bits));
  const StreamPlan plan = plan_stream(model, request);
  Budget out;
  wire::StreamAssembler assembler;
  PointSet received;
  std::string payload;
  std::vector<std::size_t> level_points;
  wire::DetailFieldBytes all;
  PointSet last_received;  // the coarser level of the next details, as the client holds it
  const Emit emit = [&](const v1::StreamLevelsResponse& m) {
    if (m.has_header())
      level_points.assign(m.header().level_points().begin(), m.header().level_points().end());
    if (m.has_chunk()) {
      out.stream_bytes += m.chunk().data().size();
      payload += m.chunk().data();
      if (m.chunk().chunk_index() + 1 == m.chunk().chunk_count()) {
        const int l = int(m.chunk().level());
        if (m.chunk().encoding() == v1::LEVEL_ENCODING_DETAILS) {
          wire::DetailFieldBytes f;
          wire::decode_details(payload, level_points[std::size_t(l - 1)], &f, &last_received);
          const double n = double(m.chunk().point_count()) / 8;
          std::fprintf(
              stderr,
              "  %s %d bits level %d (%zu points), bits per point: t0 %.2f t1 %.2f t2 %.2f "
              "beta1 %.2f beta2 %.2f delta %.2f delta_tilde %.2f corrections %.2f header "
              "%.2f, total %.2f\n",
              name.c_str(), bits, l, std::size_t(m.chunk().point_count()), f.t0 / n, f.t1 / n,
              f.t2 / n, f.beta1 / n, f.beta2 / n, f.delta / n, f.delta_tilde / n, f.corrections / n,
              f.header / n, f.total() / n);
          for (auto [a, b] : {std::pair{&all.t0, f.t0},
                              {&all.t1, f.t1},
                              {&all.t2, f.t2},
                              {&all.beta1, f.beta1},
                              {&all.beta2, f.beta2},
                              {&all.delta, f.delta},
                              {&all.delta_tilde, f.delta_tilde},
                              {&all.corrections, f.corrections},
                              {&all.header, f.header}}) {
            *a += b;
          }
        } else {
          std::fprintf(stderr, "  %s %d bits level %d (%zu points) as points: %zu bytes\n",
                       name.c_str(), bits, l, std::size_t(m.chunk().point_count()), payload.size());
        }
        payload.clear();
      }
    }
    if (auto level = assembler.add(m)) {
      last_received = level->points;
      if (level->level == model.level_count() - 1) received = std::move(level->points);
    }
    return true;
  };
  EXPECT_TRUE(stream_version("h1", Snapshot{analysis.model, 1}, plan, emit, [] { return false; }));
  EXPECT_EQ(received.size(), finest.size());
  out.stream_max_error = max_error_any_order(received, finest);
  measure_single_shot(finest, bits, out);
  const double fine = double(finest.size()) / 8;
  std::fprintf(stderr,
               "%s details mode%s at %d bits: %zu bytes, %.3fx one download (%zu); per finest "
               "point, all detail levels: t0 %.2f t1 %.2f t2 %.2f beta1 %.2f beta2 %.2f delta %.2f "
               "delta_tilde %.2f corrections %.2f header %.2f; finest max error %.3g against "
               "%.3g\n",
               name.c_str(), any_order ? ", any order" : "", bits, out.stream_bytes, out.ratio(),
               out.single_shot_bytes, all.t0 / fine, all.t1 / fine, all.t2 / fine, all.beta1 / fine,
               all.beta2 / fine, all.delta / fine, all.delta_tilde / fine, all.corrections / fine,
               all.header / fine, out.stream_max_error, out.single_shot_max_error);
  return out;
}

// Quantized details mode with any_order (grouped by t0, closed loop): at most `ratio` times one
// download of the finest level (measured: bench/SERVICE_RESULTS.md; the bar of issue 16 is
// 1.33), and the finest level's max error no larger than that download's, at 11 and 14 bits.
void expect_grouped_details_within(const AnalysisOutcome& analysis, const std::string& name,
                                   double ratio) {
  for (int bits : {11, 14}) {
    const Budget b = measure_details(analysis, bits, true, name);
    EXPECT_LE(b.ratio(), ratio) << name << " at " << bits << " bits";
    EXPECT_LE(b.stream_max_error, b.single_shot_max_error) << name << " at " << bits << " bits";
  }
}

TEST(ByteBudget, AGroupedDetailsStreamOfAGeneratedShapeCostsUnderOneAndAHalfDownloads) {
  const AnalysisOutcome analysis = run_analysis(test::bumpy_sphere(60000), v1::AnalysisOptions{});
  expect_grouped_details_within(analysis, "bumpy sphere, 60k points", 1.45);
  // Against the order-keeping stream of before (MPD2, errors adding up over the levels).
  const Budget ordered = measure_details(analysis, 14, false, "bumpy sphere, 60k points");
  const Budget grouped = measure_details(analysis, 14, true, "bumpy sphere, 60k points");
  EXPECT_LE(grouped.stream_bytes, 0.6 * double(ordered.stream_bytes));
  EXPECT_LT(grouped.stream_max_error, ordered.stream_max_error);
}

TEST(ByteBudget, AGroupedDetailsStreamOfTheIgeaStandInStaysWithinItsMeasuredBytes) {
  MPS_SHARED_DATA_FILE_OR_SKIP(path, "happy-1m.ply");
  const PointSet full = read_point_set(path);
  PointSet every8th;
  for (std::size_t i = 0; i < full.size(); i += 8) every8th.positions.push_back(full.positions[i]);
  expect_grouped_details_within(run_analysis(every8th, v1::AnalysisOptions{}),
                                "happy-1m every 8th point", 2.22);
}

TEST(ByteBudget, AGroupedDetailsStreamOfTheBunnyStaysWithinItsMeasuredBytes) {
  MPS_SHARED_DATA_FILE_OR_SKIP(path, "bunny.ply");
  expect_grouped_details_within(run_analysis(read_point_set(path), v1::AnalysisOptions{}), "bunny",
                                1.72);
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
  // Details mode with any_order keeps the points levels' order and groups the detail levels.
  request.set_mode(v1::TRANSFER_MODE_DETAILS);
  request.set_any_order(true);
  const StreamPlan details = plan_stream(*analysis.model, request);
  EXPECT_FALSE(details.points.any_order);
  EXPECT_TRUE(details.grouped_details);
}

}  // namespace
}  // namespace mps::server
