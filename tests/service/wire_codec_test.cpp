// The wire codec: Draco round trips of point sets and detail tuples, point order, error paths.

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <random>
#include <set>
#include <string>

#include "mps/error.h"
#include "mps/knn.h"
#include "mps/synthesis.h"
#include "mps/wire/assembler.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "mps/wire/delta.h"
#include "mps/wire/detail_attributes.h"
#include "mps/wire/detail_order.h"
#include "mps/wire/raw.h"
#include "shapes.h"

namespace mps::wire {
namespace {

DetailLevel random_details(std::size_t n, std::size_t coarse, bool tilde, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_int_distribution<Index> index(0, Index(coarse - 1));
  std::uniform_real_distribution<float> beta(-0.2f, 1.2f);
  std::normal_distribution<float> delta(0, 0.01f);
  DetailLevel d;
  for (std::size_t i = 0; i < n; ++i) {
    d.triangles.push_back({index(rng), index(rng), index(rng)});
    d.beta1.push_back(beta(rng));
    d.beta2.push_back(beta(rng));
    d.delta.push_back(delta(rng));
    if (tilde) d.delta_tilde.push_back(delta(rng));
  }
  return d;
}

// One table of outcomes (MPS_DETAIL_OUTCOMES): every counter reaches the wire and comes back, and
// the wire has no field the table lacks (the wire once dropped exhaustive_triangle).
TEST(OutcomeTable, EveryOutcomeReachesTheWireAndBack) {
  DetailOutcomeCounts counts;
  std::size_t next = 1;
#define MPS_OUTCOME_DISTINCT(name) counts.name = next++;
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_DISTINCT)
#undef MPS_OUTCOME_DISTINCT
  v1::OutcomeCounts proto;
  wire::to_proto(counts, &proto);
  const DetailOutcomeCounts back = wire::outcome_counts(proto);
#define MPS_OUTCOME_SAME(name) EXPECT_EQ(back.name, counts.name) << #name;
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_SAME)
#undef MPS_OUTCOME_SAME
  EXPECT_TRUE(back == counts);

  const google::protobuf::Descriptor* wire_fields = v1::OutcomeCounts::descriptor();
  EXPECT_EQ(wire_fields->field_count(), kDetailOutcomeCount);
  std::set<std::string> names;
#define MPS_OUTCOME_NAME(name) names.insert(#name);
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_NAME)
#undef MPS_OUTCOME_NAME
  for (int f = 0; f < wire_fields->field_count(); ++f) {
    EXPECT_EQ(names.count(wire_fields->field(f)->name()), 1u)
        << wire_fields->field(f)->name() << " is on the wire but not in MPS_DETAIL_OUTCOMES";
  }

  // The sum adds every counter.
  DetailOutcomeCounts twice = counts;
  twice += counts;
#define MPS_OUTCOME_DOUBLED(name) EXPECT_EQ(twice.name, 2 * counts.name) << #name;
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_DOUBLED)
#undef MPS_OUTCOME_DOUBLED
}

TEST(WireCodec, Float64PointsAreBitExactAndKeepOrder) {
  const PointSet in = test::sphere(2000, 1.5, Vec3(0.1, -2, 3), 0.01);
  const PointSet out = decode_points(encode_points(in, {.precision = Precision::kFloat64}));
  ASSERT_EQ(out.size(), in.size());
  ASSERT_TRUE(out.has_normals());
  for (std::size_t i = 0; i < in.size(); ++i) {
    EXPECT_EQ(out.positions[i], in.positions[i]) << i;
    EXPECT_EQ(out.normals[i], in.normals[i]) << i;
  }
}

TEST(WireCodec, Float32PointsWithinFloatRounding) {
  const PointSet in = test::torus(40, 20);
  const PointSet out = decode_points(encode_points(in, {.precision = Precision::kFloat32}));
  ASSERT_EQ(out.size(), in.size());
  for (std::size_t i = 0; i < in.size(); ++i) {
    EXPECT_LE((out.positions[i] - in.positions[i]).norm(), 2e-7 * in.positions[i].norm() + 1e-30);
  }
}

TEST(WireCodec, QuantizedPointsWithinTheStatedBound) {
  const PointSet in = test::height_field(60, 0.2);
  const Scalar side = bounding_box(in.positions).largest_side();
  for (int bits : {8, 11, 14}) {
    const PointSet out = decode_points(
        encode_points(in, {.precision = Precision::kQuantized, .position_bits = bits}));
    ASSERT_EQ(out.size(), in.size());
    // Each coordinate within half a step of the largest side's 2^bits - 1 steps (float slack).
    const Scalar bound = 0.5 * side / Scalar((1 << bits) - 1) * (1 + 1e-3) + 1e-6 * side;
    for (std::size_t i = 0; i < in.size(); ++i) {
      for (int c = 0; c < 3; ++c) {
        ASSERT_LE(std::abs(out.positions[i][c] - in.positions[i][c]), bound)
            << "bits " << bits << " point " << i;
      }
      EXPECT_NEAR(out.normals[i].dot(in.normals[i]), 1, 1e-3);
    }
  }
}

// Issue 26: attribute channels travel after POSITION and NORMAL, colour as COLOR (8-bit exact
// in every precision), a float channel as GENERIC (exact, or within half a step of its range at
// attribute_bits); the decoder names and types them from the stream header's layout.
TEST(WireCodec, AttributeChannelsTravelExactOrWithinTheirStep) {
  PointSet in = test::sphere(1500, 1.5, Vec3(0.1, -2, 3), 0.01);
  test::add_test_attributes(in);
  const PointAttributes layout = attribute_layout(in.attributes);
  const std::vector<double>& colour = in.attributes[0].values;
  const std::vector<double>& intensity = in.attributes[1].values;
  for (Precision p : {Precision::kFloat64, Precision::kFloat32, Precision::kQuantized}) {
    const PointSet out = decode_points(
        encode_points(in, {.precision = p, .attributes = {"color", "intensity"}}), layout);
    ASSERT_EQ(out.attributes.size(), 2u);
    EXPECT_EQ(out.attributes[0].name, "color");
    EXPECT_EQ(out.attributes[0].values, colour) << int(p);
    EXPECT_EQ(out.attributes[1].values, intensity) << int(p);  // float32 exact
  }
  const auto [lo, hi] = std::minmax_element(intensity.begin(), intensity.end());
  for (bool any_order : {false, true}) {
    const std::string bytes = encode_points(
        in, {.any_order = any_order, .attributes = {"color", "intensity"}, .attribute_bits = 10});
    const PointSet out = decode_points(bytes, layout);
    ASSERT_EQ(out.size(), in.size());
    // Sequential order is kept; the kd-tree reorders, so match each point by its position.
    for (std::size_t i = 0; i < in.size(); ++i) {
      std::size_t j = i;
      if (any_order) {
        j = std::size_t(std::min_element(in.positions.begin(), in.positions.end(),
                                         [&](const Vec3& a, const Vec3& b) {
                                           return (a - out.positions[i]).norm() <
                                                  (b - out.positions[i]).norm();
                                         }) -
                        in.positions.begin());
      }
      for (int c = 0; c < 3; ++c) {
        ASSERT_EQ(out.attributes[0].values[3 * i + c], colour[3 * j + c]) << i;
      }
      ASSERT_LE(std::abs(out.attributes[1].values[i] - intensity[j]),
                0.5 * (*hi - *lo) / 1023 * 1.01)
          << i;
    }
  }
  // The colour alone, and no channel at all: the payload of before, byte for byte.
  EXPECT_EQ(decode_points(encode_points(in, {.attributes = {"color"}}), {layout[0]})
                .attributes[0]
                .values,
            colour);
  PointSet bare = in;
  bare.attributes.clear();
  EXPECT_EQ(encode_points(in), encode_points(bare));
  // A layout the payload does not carry, and a channel the set lacks, are refused.
  const std::string both = encode_points(in, {.attributes = {"color", "intensity"}});
  EXPECT_THROW(decode_points(both, {layout[0]}), InvalidInput);
  EXPECT_THROW(decode_points(both, {layout[1], layout[0]}), InvalidInput);
  EXPECT_THROW(encode_points(in, {.attributes = {"albedo"}}), InvalidInput);
  for (std::size_t cut = 0; cut < both.size(); cut += 97) {
    EXPECT_THROW(decode_points(std::string_view(both).substr(0, cut), layout), InvalidInput);
  }
}

// Issue 26, details mode: a level's attribute residuals ("MPA1") round trip exactly, integer
// ones as symbols or (large) varints, float pairs with their +inf fallback; hostile blocks are
// refused.
TEST(WireCodec, AttributeResidualsRoundTripAndHostileBlocksAreRefused) {
  const PointAttributes layout = {{"color", AttributeType::kUint8, 3, {}},
                                  {"count", AttributeType::kUint32, 1, {}},
                                  {"intensity", AttributeType::kFloat32, 1, {}}};
  const std::size_t n = 400;
  std::vector<std::vector<double>> residuals(3);
  for (std::size_t i = 0; i < n; ++i) {
    for (int c = 0; c < 3; ++c) residuals[0].push_back(double(int(i % 7) - 3 + c));
    residuals[1].push_back(i % 2 ? 4e9 : -3e9);  // beyond the symbols' range: varints
    residuals[2].push_back(1e-3 * double(i));
    residuals[2].push_back(i % 5 ? 1e-12 : std::numeric_limits<double>::infinity());
  }
  const std::string block = encode_attribute_residuals(residuals, layout, n);
  EXPECT_EQ(decode_attribute_residuals(block, layout, n), residuals);
  EXPECT_THROW(decode_attribute_residuals(block, layout, n + 1), InvalidInput);
  EXPECT_THROW(decode_attribute_residuals(block, {layout[0], layout[1]}, n), InvalidInput);
  EXPECT_THROW(decode_attribute_residuals(block, {layout[2], layout[1], layout[0]}, n),
               InvalidInput);
  for (std::size_t cut = 0; cut < block.size(); cut += 13) {
    EXPECT_THROW(decode_attribute_residuals(std::string_view(block).substr(0, cut), layout, n),
                 InvalidInput)
        << cut;
  }
  EXPECT_THROW(decode_attribute_residuals(block + "x", layout, n), InvalidInput);
  std::vector<std::vector<double>> nan = residuals;
  nan[2][0] = std::numeric_limits<double>::quiet_NaN();
  EXPECT_THROW(decode_attribute_residuals(encode_attribute_residuals(nan, layout, n), layout, n),
               InvalidInput);
  EXPECT_THROW(encode_attribute_residuals({residuals[0]}, layout, n), InvalidInput);
}

TEST(WireCodec, DuplicatesAreNeverMerged) {
  PointSet in;
  for (int i = 0; i < 50; ++i) {
    in.positions.emplace_back(1, 2, 3);  // all identical
    in.positions.emplace_back(i, 0, 0);
  }
  for (Precision p : {Precision::kFloat64, Precision::kFloat32, Precision::kQuantized}) {
    const PointSet out = decode_points(encode_points(in, {.precision = p}));
    ASSERT_EQ(out.size(), in.size());
    EXPECT_FALSE(out.has_normals());
    for (std::size_t i = 0; i < in.size(); ++i) {
      EXPECT_NEAR((out.positions[i] - in.positions[i]).norm(), 0, 1e-2) << i;
    }
  }
}

TEST(WireCodec, LosslessDetailsAreBitExact) {
  for (bool tilde : {false, true}) {
    const DetailLevel in = random_details(3000, 800, tilde, 11);
    const DetailLevel out =
        decode_details(encode_details(in, {.lossless = true, .with_delta_tilde = tilde}), 800);
    ASSERT_EQ(out.size(), in.size());
    EXPECT_EQ(out.has_delta_tilde(), tilde);
    EXPECT_EQ(out.triangles, in.triangles);
    EXPECT_EQ(out.beta1, in.beta1);
    EXPECT_EQ(out.beta2, in.beta2);
    EXPECT_EQ(out.delta, in.delta);
    EXPECT_EQ(out.delta_tilde, in.delta_tilde);
  }
}

TEST(WireCodec, CorrectionsTravelBitExactAndBadOnesAreRefused) {
  for (bool tilde : {false, true}) {
    DetailLevel in = random_details(3000, 800, tilde, 12);
    for (Index i : {Index(0), Index(7), Index(8), Index(1999), Index(2999)}) {
      in.corrected.push_back(i);
      in.correction.push_back({DetailScalar(0.25) * DetailScalar(i), -1e-3f, 3.5f});
      if (tilde) in.fast_correction.push_back({1e-7f, DetailScalar(i), -2.0f});
    }
    const DetailLevel out =
        decode_details(encode_details(in, {.lossless = true, .with_delta_tilde = tilde}), 800);
    EXPECT_EQ(out.corrected, in.corrected);
    EXPECT_EQ(out.correction, in.correction);
    EXPECT_EQ(out.fast_correction, in.fast_correction);
    // Quantized: the corrections share beta's step.
    const DetailEncoding coarse = detail_encoding_for_bits(in, 12);
    const DetailLevel q = decode_details(encode_details(in, coarse), 800);
    ASSERT_EQ(q.corrected, in.corrected);
    for (std::size_t j = 0; j < in.corrected.size(); ++j) {
      for (int c = 0; c < 3; ++c) {
        EXPECT_LE(std::abs(q.correction[j][std::size_t(c)] - in.correction[j][std::size_t(c)]),
                  0.5 * coarse.beta_step * (1 + 1e-6) + 1e-6);
      }
    }
  }
  // Indices that do not ascend are refused at encoding and never reach a decoder.
  DetailLevel bad = random_details(100, 50, false, 13);
  bad.corrected = {5, 5};
  bad.correction = {{0, 0, 0}, {0, 0, 0}};
  EXPECT_THROW(encode_details(bad, {.lossless = true}), InvalidInput);
}

TEST(WireCodec, QuantizedDetailsWithinHalfTheirStep) {
  for (bool tilde : {false, true}) {
    const DetailLevel in = random_details(3000, 800, tilde, 12);
    DetailEncoding encoding = detail_encoding_for_bits(in, 12);
    encoding.with_delta_tilde = tilde;
    const DetailLevel out = decode_details(encode_details(in, encoding), 800);
    EXPECT_EQ(out.triangles, in.triangles);  // indices are always exact, in order
    EXPECT_EQ(out.has_delta_tilde(), tilde);
    const auto bound = [](Scalar step) { return 0.5 * step * (1 + 1e-6) + 1e-7; };
    for (std::size_t i = 0; i < in.size(); ++i) {
      ASSERT_LE(std::abs(out.beta1[i] - in.beta1[i]), bound(encoding.beta_step)) << i;
      ASSERT_LE(std::abs(out.beta2[i] - in.beta2[i]), bound(encoding.beta_step)) << i;
      ASSERT_LE(std::abs(out.delta[i] - in.delta[i]), bound(encoding.delta_step)) << i;
      if (tilde) {
        ASSERT_LE(std::abs(out.delta_tilde[i] - in.delta_tilde[i]), bound(encoding.tilde_step))
            << i;
      }
    }
  }
}

TEST(WireCodec, CoherentTrianglesCostFewBitsAndStayExact) {
  // Fine points walking along a strip of coarse points, as in a scan: most triangles reuse the
  // previous one's vertices, and the index context must make them cheap (well under 16 bits).
  DetailLevel in;
  const std::size_t n = 20000;
  for (std::size_t i = 0; i < n; ++i) {
    const Index a = Index(i / 3);
    in.triangles.push_back({a + Index(i % 2), a + 2, a + 3 + Index(i % 3 == 0)});
    in.beta1.push_back(0.25f);
    in.beta2.push_back(0.25f);
    in.delta.push_back(0.f);
  }
  const std::string bytes = encode_details(in, {.lossless = true});
  const DetailLevel out = decode_details(bytes, n / 3 + 5);
  EXPECT_EQ(out.triangles, in.triangles);
  EXPECT_LT(8.0 * double(bytes.size()) / double(n), 16.0);
}

TEST(WireCodec, MatchedStepsGiveTheRequestedError) {
  // Tangential and normal errors of the matched steps on a flat coarse grid: r moves by
  // beta errors times the edges, p by the delta error; together about `rms`.
  PointSet coarse;
  for (int y = 0; y < 30; ++y)
    for (int x = 0; x < 30; ++x) coarse.positions.emplace_back(x * 0.1, y * 0.1, 0);
  std::mt19937_64 rng(5);
  std::uniform_int_distribution<int> cell(0, 28);
  std::uniform_real_distribution<float> beta(0, 0.5f), delta(-0.05f, 0.05f);
  DetailLevel in;
  for (int i = 0; i < 20000; ++i) {
    const Index a = Index(cell(rng) * 30 + cell(rng));
    in.triangles.push_back({a, a + 1, a + 30});
    in.beta1.push_back(beta(rng));
    in.beta2.push_back(beta(rng));
    in.delta.push_back(delta(rng));
  }
  const Scalar rms = 1e-4;
  const DetailEncoding encoding = matched_detail_encoding(in, coarse, DetailScaling::kNone, rms);
  const DetailLevel out = decode_details(encode_details(in, encoding), coarse.size());
  Scalar sum = 0;
  for (std::size_t i = 0; i < in.size(); ++i) {
    const auto& t = in.triangles[i];
    const auto point = [&](const DetailLevel& d) {
      const Vec3& p0 = coarse.positions[t[0]];
      return Vec3(p0 + Scalar(d.beta1[i]) * (coarse.positions[t[1]] - p0) +
                  Scalar(d.beta2[i]) * (coarse.positions[t[2]] - p0) +
                  Vec3(0, 0, Scalar(d.delta[i])));
    };
    sum += (point(out) - point(in)).squaredNorm();
  }
  EXPECT_NEAR(std::sqrt(sum / Scalar(in.size())), rms, 0.1 * rms);
}

TEST(WireCodec, TruncatedAndCorruptedDetailPayloadsRaiseInvalidInput) {
  const DetailLevel in = random_details(500, 200, true, 14);
  for (bool lossless : {true, false}) {
    DetailEncoding encoding =
        lossless ? DetailEncoding{.lossless = true} : detail_encoding_for_bits(in, 10);
    encoding.with_delta_tilde = true;
    const std::string good = encode_details(in, encoding);
    for (std::size_t cut = 0; cut < good.size(); cut += 5) {
      EXPECT_THROW(decode_details(std::string_view(good).substr(0, cut), 200), InvalidInput) << cut;
    }
    // Flipped bytes either decode to in-range tuples or raise InvalidInput, never crash.
    for (std::size_t i = 4; i < good.size(); i += 37) {
      std::string bad = good;
      bad[i] = char(bad[i] ^ 0x5a);
      try {
        const DetailLevel out = decode_details(bad, 200);
        for (const auto& t : out.triangles) ASSERT_LT(std::max({t[0], t[1], t[2]}), 200u);
      } catch (const InvalidInput&) {
      }
    }
  }
}

// MPD3: tuples grouped by t0 (t0 as counts), t1 and t2 as ranks among the coarser level's nearest
// points, r on a square grid of the triangle's plane, corrections with a step of their own.
struct GroupedCase {
  PointSet coarse;
  DetailLevel details;
};

GroupedCase grouped_case(std::size_t n, std::uint64_t seed) {
  GroupedCase c;
  c.coarse = test::sphere(400, 1.0, Vec3(0.2, 0.1, -0.3));
  std::mt19937_64 rng(seed);
  std::uniform_int_distribution<Index> index(0, Index(c.coarse.size() - 1));
  std::uniform_real_distribution<float> beta(-0.3f, 1.1f);
  std::normal_distribution<float> delta(0, 0.01f);
  for (std::size_t i = 0; i < n; ++i) {
    // t1 and t2 mostly near t0 (ranks), now and then anywhere (escapes).
    const Index t0 = index(rng);
    std::vector<Index> near;
    std::vector<Scalar> d2;
    KnnIndex(c.coarse.positions).knn(c.coarse.positions[t0], 6, near, d2);
    const Index t1 = i % 7 == 3 ? index(rng) : near[1 + i % 3];
    const Index t2 = i % 11 == 5 ? index(rng) : near[2 + i % 4];
    c.details.triangles.push_back({t0, t1, t2});
    c.details.beta1.push_back(beta(rng));
    c.details.beta2.push_back(beta(rng));
    c.details.delta.push_back(delta(rng));
    c.details.delta_tilde.push_back(i % 4 == 0 ? delta(rng) : 0.0f);
  }
  std::vector<std::size_t> order(n);
  for (std::size_t i = 0; i < n; ++i) order[i] = i;
  std::stable_sort(order.begin(), order.end(), [&](std::size_t a, std::size_t b) {
    return c.details.triangles[a][0] < c.details.triangles[b][0];
  });
  DetailLevel sorted;
  for (std::size_t i : order) {
    sorted.triangles.push_back(c.details.triangles[i]);
    sorted.beta1.push_back(c.details.beta1[i]);
    sorted.beta2.push_back(c.details.beta2[i]);
    sorted.delta.push_back(c.details.delta[i]);
    sorted.delta_tilde.push_back(c.details.delta_tilde[i]);
  }
  for (Index i = 3; i < n; i += 97) {
    sorted.corrected.push_back(i);
    sorted.correction.push_back({0.01f * float(i % 5), -0.02f, 0.003f});
    sorted.fast_correction.push_back({0.0f, 0.01f, -0.01f});
  }
  c.details = std::move(sorted);
  return c;
}

// The detail payloads' bytes, pinned: FNV-1a digests of every variant of encode_details, made
// before its stages were split out (2026-12-25), so that a change of layout cannot pass as a
// refactoring. Inputs are built from fixed seeds without exp or other functions whose last bits
// may differ between CPUs. A deliberate change of the format updates the digests and says why.
std::uint64_t fnv1a(std::string_view bytes) {
  std::uint64_t h = 1469598103934665603ull;
  for (const char c : bytes) {
    h ^= std::uint8_t(c);
    h *= 1099511628211ull;
  }
  return h;
}

TEST(WireCodec, DetailPayloadsAreByteForByteThePinnedOnes) {
  DetailLevel scan = random_details(2000, 700, true, 31);
  for (Index i = 5; i < 2000; i += 61) {
    scan.corrected.push_back(i);
    scan.correction.push_back({0.001f * float(i % 7), -0.002f, 0.0005f});
    scan.fast_correction.push_back({0.0f, 0.001f, -0.001f});
  }
  const GroupedCase grouped = grouped_case(2500, 32);
  DetailEncoding quantized;
  quantized.beta_step = 1.0 / 2048;
  quantized.delta_step = 2e-4;
  quantized.tilde_step = 3e-4;
  DetailEncoding quantized_tilde = quantized;
  quantized_tilde.with_delta_tilde = true;
  DetailEncoding relative = quantized_tilde;
  relative.relative_beta = true;
  relative.beta_step = 1e-3;
  relative.correction_step = 5e-4;
  struct Case {
    const char* name;
    std::string bytes;
    std::uint64_t digest;
  };
  DetailFieldBytes sizes;
  const std::vector<Case> cases = {
      {"MPD2 lossless", encode_details(scan, {.lossless = true}), 0x757aecd1f4541f50ull},
      {"MPD2 lossless tilde", encode_details(scan, {.lossless = true, .with_delta_tilde = true}),
       0xb6afb9be585cd73eull},
      {"MPD2 quantized", encode_details(scan, quantized), 0xa62741125984edf9ull},
      {"MPD2 quantized tilde", encode_details(scan, quantized_tilde, &sizes),
       0xc6f6922b20552f58ull},
      {"MPD3 lossless",
       encode_details(grouped.details, {.lossless = true, .with_delta_tilde = true}),
       0x45621ebeb6a675ddull},
      {"MPD3 nearest", encode_details(grouped.details, quantized_tilde, nullptr, &grouped.coarse),
       0xd2d6641c62726eb0ull},
      {"MPD3 relative", encode_details(grouped.details, relative, nullptr, &grouped.coarse),
       0xd9ce3024496c2cfcull},
  };
  for (const Case& c : cases) {
    std::printf("%s: %zu bytes, digest 0x%016llxull\n", c.name, c.bytes.size(),
                static_cast<unsigned long long>(fnv1a(c.bytes)));
    EXPECT_EQ(fnv1a(c.bytes), c.digest) << c.name;
  }
  // The decoder reads each back into what encodes to the same bytes again.
  const auto again = [](const std::string& bytes, const DetailEncoding& e, const PointSet* coarse,
                        std::size_t coarse_points) {
    return encode_details(decode_details(bytes, coarse_points, nullptr, coarse), e, nullptr,
                          coarse);
  };
  EXPECT_EQ(again(cases[1].bytes, {.lossless = true, .with_delta_tilde = true}, nullptr, 700),
            cases[1].bytes);
  EXPECT_EQ(again(cases[3].bytes, quantized_tilde, nullptr, 700), cases[3].bytes);
  EXPECT_EQ(again(cases[5].bytes, quantized_tilde, &grouped.coarse, grouped.coarse.size()),
            cases[5].bytes);
  EXPECT_EQ(again(cases[6].bytes, relative, &grouped.coarse, grouped.coarse.size()),
            cases[6].bytes);
  EXPECT_EQ(sizes.header + sizes.t0 + sizes.t1 + sizes.t2 + sizes.beta1 + sizes.beta2 +
                sizes.delta + sizes.delta_tilde + sizes.corrections,
            cases[3].bytes.size());
}

// encode_bounded_details' payloads (MPD3 closed loop), pinned before the function was split into
// steps (2026-12-25). The inputs use only arithmetic and sqrt (correctly rounded): a jittered grid
// on z = 0.3 (x^2 - y^2) with its exact normals, tuples on grid triangles, targets off r along the
// surface's normal. The MLS inside the loop weighs by exp, whose last bits may differ between
// libms: where a probe of exp differs from this machine's, the payload digests cannot hold and
// the test is skipped.
struct BoundedCase {
  PointSet coarse;
  DetailLevel details;
  std::vector<Vec3> target;
};

Vec3 saddle_normal(const Vec3& p) { return Vec3(-0.6 * p.x(), 0.6 * p.y(), 1.0).normalized(); }

BoundedCase bounded_case() {
  constexpr int kSide = 24;
  BoundedCase c;
  std::mt19937_64 rng(41);
  std::uniform_real_distribution<Scalar> jitter(-0.02, 0.02);
  for (int y = 0; y < kSide; ++y) {
    for (int x = 0; x < kSide; ++x) {
      const Scalar px = Scalar(x) / kSide - 0.5 + jitter(rng);
      const Scalar py = Scalar(y) / kSide - 0.5 + jitter(rng);
      const Vec3 p(px, py, 0.3 * (px * px - py * py));
      c.coarse.positions.push_back(p);
      c.coarse.normals.push_back(saddle_normal(p));
    }
  }
  std::uniform_real_distribution<float> beta(0.05f, 0.45f);
  std::uniform_real_distribution<Scalar> offset(-0.004, 0.004);
  DetailLevel d;
  std::vector<Vec3> target;
  for (int y = 1; y + 1 < kSide; ++y) {
    for (int x = 1; x + 1 < kSide; ++x) {
      const Index t0 = Index(y * kSide + x);
      for (int k = 0; k < 3; ++k) {
        const Index t1 = k == 1 ? t0 - 1 : t0 + 1;
        const Index t2 = k == 2 ? t0 - kSide : t0 + kSide;
        const float b1 = beta(rng), b2 = beta(rng);
        const auto& p = c.coarse.positions;
        const Vec3 r = (1 - Scalar(b1) - Scalar(b2)) * p[t0] + Scalar(b1) * p[t1] +
                       Scalar(b2) * p[t2];
        const Scalar along = offset(rng);
        d.triangles.push_back({t0, t1, t2});
        d.beta1.push_back(b1);
        d.beta2.push_back(b2);
        d.delta.push_back(float(along));
        d.delta_tilde.push_back(float(along));
        target.push_back(r + along * saddle_normal(r));
      }
    }
  }
  const GroupedDetails grouped = group_by_t0(d, {});
  c.details = grouped.details;
  c.target.resize(target.size());
  for (std::size_t i = 0; i < target.size(); ++i) c.target[grouped.new_index[i]] = target[i];
  return c;
}

template <typename T>
void append_bits(std::string& out, const std::vector<T>& values) {
  out.append(reinterpret_cast<const char*>(values.data()), values.size() * sizeof(T));
}

std::uint64_t inputs_digest(const BoundedCase& c) {
  std::string bits;
  append_bits(bits, c.coarse.positions);
  append_bits(bits, c.coarse.normals);
  append_bits(bits, c.details.triangles);
  append_bits(bits, c.details.beta1);
  append_bits(bits, c.details.beta2);
  append_bits(bits, c.details.delta);
  append_bits(bits, c.details.delta_tilde);
  append_bits(bits, c.target);
  return fnv1a(bits);
}

std::uint64_t exp_probe() {
  std::string bits;
  for (int i = 0; i < 4000; ++i) {
    const double v = std::exp(-Scalar(i) * 0.00337);
    bits.append(reinterpret_cast<const char*>(&v), sizeof v);
  }
  return fnv1a(bits);
}

TEST(WireCodec, BoundedDetailPayloadsAreByteForByteThePinnedOnes) {
  const BoundedCase c = bounded_case();
  Hierarchy synthesis;
  synthesis.base = c.coarse;
  struct Case {
    const char* name;
    SynthesisVariant variant;
    Scalar bound;
    std::uint64_t digest;
  };
  const std::vector<Case> cases = {
      {"exact 2e-3", SynthesisVariant::kExact, 2e-3, 0x90281b7c3c49a47bull},
      {"exact 2e-4", SynthesisVariant::kExact, 2e-4, 0xe8a518e4974970aaull},
      {"fast 5e-4", SynthesisVariant::kFast, 5e-4, 0x56d0a73fb75cef05ull},
  };
  const std::uint64_t probe = exp_probe(), inputs = inputs_digest(c);
  std::printf("exp probe 0x%016llxull, inputs 0x%016llxull\n",
              static_cast<unsigned long long>(probe), static_cast<unsigned long long>(inputs));
  const bool pinned = probe == 0x3b88f077f4ca4d7full && inputs == 0x8d312cca93579ae8ull;
  for (const Case& k : cases) {
    SynthesisOptions options;
    options.variant = k.variant;
    options.threads = 1;
    const BoundedDetails made =
        encode_bounded_details(c.details, c.coarse, c.target, synthesis, options, 1,
                               {.with_delta_tilde = true}, k.bound);
    std::printf("%s: %zu bytes, %zu tilde kept, %zu corrections added, max error %g, digest "
                "0x%016llxull\n",
                k.name, made.payload.size(), made.tilde_kept, made.corrections_added,
                made.max_error, static_cast<unsigned long long>(fnv1a(made.payload)));
    EXPECT_LE(made.max_error, k.bound) << k.name;
    // Every branch of the loop taken: delta_tilde kept, corrections added.
    EXPECT_GT(made.corrections_added, 0u) << k.name;
    if (pinned) {
      EXPECT_EQ(fnv1a(made.payload), k.digest) << k.name;
    }
  }
  if (!pinned) {
    GTEST_SKIP() << "the inputs or this libm's exp differ from those the digests were made with";
  }
}

TEST(WireCodec, GroupedDetailsRoundTripAsMpd3) {
  const GroupedCase c = grouped_case(3000, 21);
  // Lossless and without the coarser level: grouped t0, everything else as MPD2, bit for bit.
  const std::string lossless =
      encode_details(c.details, {.lossless = true, .with_delta_tilde = true});
  ASSERT_EQ(lossless.substr(0, 4), "MPD3");
  const DetailLevel exact = decode_details(lossless, c.coarse.size());
  EXPECT_EQ(exact.triangles, c.details.triangles);
  EXPECT_EQ(exact.beta1, c.details.beta1);
  EXPECT_EQ(exact.delta_tilde, c.details.delta_tilde);
  EXPECT_EQ(exact.correction, c.details.correction);
  // Quantized, nearest ranks and the tangent grid: indices exact, r within g / sqrt(2), delta
  // within its step / 2, corrections within correction_step / 2 in lengths.
  DetailEncoding e;
  e.beta_step = 1e-3;
  e.delta_step = 1e-4;
  e.tilde_step = 1e-4;
  e.correction_step = 1e-5;
  e.relative_beta = true;
  e.with_delta_tilde = true;
  DetailFieldBytes sizes;
  const std::string bytes = encode_details(c.details, e, &sizes, &c.coarse);
  ASSERT_EQ(bytes.substr(0, 4), "MPD3");
  EXPECT_EQ(sizes.total(), bytes.size());
  DetailFieldBytes read;
  const DetailLevel out = decode_details(bytes, c.coarse.size(), &read, &c.coarse);
  EXPECT_EQ(read.total(), bytes.size());
  EXPECT_EQ(read.t0, sizes.t0);
  EXPECT_EQ(read.beta2, sizes.beta2);
  EXPECT_EQ(out.triangles, c.details.triangles);
  EXPECT_EQ(out.corrected, c.details.corrected);
  const auto& p = c.coarse.positions;
  for (std::size_t i = 0; i < c.details.size(); ++i) {
    const auto& t = c.details.triangles[i];
    const auto r = [&](const DetailLevel& d) {
      return Vec3(p[t[0]] + Scalar(d.beta1[i]) * (p[t[1]] - p[t[0]]) +
                  Scalar(d.beta2[i]) * (p[t[2]] - p[t[0]]));
    };
    if (t[1] != t[0] && t[2] != t[0] && t[1] != t[2]) {
      ASSERT_LE((r(out) - r(c.details)).norm(), e.beta_step / std::sqrt(2.0) + 1e-6) << i;
    }
    ASSERT_LE(std::abs(out.delta[i] - c.details.delta[i]), e.delta_step / 2 + 1e-7) << i;
    if (c.details.delta_tilde[i] == 0) {
      ASSERT_EQ(out.delta_tilde[i], 0) << i;  // r: none sent
    }
  }
  for (std::size_t j = 0; j < c.details.corrected.size(); ++j) {
    const auto& t = c.details.triangles[c.details.corrected[j]];
    const Scalar edge = correction_frame(p[t[0]], p[t[1]], p[t[2]]).col(0).norm();
    for (int k = 0; k < 3; ++k) {
      ASSERT_LE(std::abs(out.correction[j][k] - c.details.correction[j][k]) * edge,
                e.correction_step / 2 * (1 + 1e-5) + 1e-9);
    }
  }
  // Tuples not grouped by t0 stay MPD2.
  const std::string mpd2 = encode_details(random_details(10, 400, true, 1), e);
  EXPECT_EQ(mpd2.substr(0, 4), "MPD2");
}

TEST(WireCodec, HostileMpd3PayloadsRaiseInvalidInput) {
  const GroupedCase c = grouped_case(800, 22);
  DetailEncoding e = detail_encoding_for_bits(c.details, 12);
  e.relative_beta = true;
  e.correction_step = 1e-4;
  e.with_delta_tilde = true;
  const std::string good = encode_details(c.details, e, nullptr, &c.coarse);
  ASSERT_NO_THROW(decode_details(good, c.coarse.size(), nullptr, &c.coarse));
  // Nearest ranks need the coarser level, of the size the payload is decoded against.
  EXPECT_THROW(decode_details(good, c.coarse.size()), InvalidInput);
  PointSet smaller = c.coarse;
  smaller.positions.resize(100);
  EXPECT_THROW(decode_details(good, smaller.size(), nullptr, &smaller), InvalidInput);
  // Groups beyond the coarser level.
  EXPECT_THROW(decode_details(good, 10, nullptr, nullptr), InvalidInput);
  for (std::size_t cut = 0; cut < good.size(); cut += 3) {
    EXPECT_THROW(
        decode_details(std::string_view(good).substr(0, cut), c.coarse.size(), nullptr, &c.coarse),
        InvalidInput)
        << cut;
  }
  for (std::size_t i = 4; i < good.size(); i += 13) {
    for (const char flip : {char(0x5a), char(0x01), char(0x80)}) {
      std::string bad = good;
      bad[i] = char(bad[i] ^ flip);
      try {
        const DetailLevel out = decode_details(bad, c.coarse.size(), nullptr, &c.coarse);
        for (const auto& t : out.triangles) ASSERT_LT(std::max({t[0], t[1], t[2]}), 400u);
        for (float b : out.beta1) ASSERT_TRUE(std::isfinite(b));
      } catch (const InvalidInput&) {
      }
    }
  }
  // MPD3's flags in an MPD2 payload are unknown there.
  std::string relabelled = good;
  relabelled[3] = '2';
  EXPECT_THROW(decode_details(relabelled, c.coarse.size(), nullptr, &c.coarse), InvalidInput);
}

TEST(WireCodec, DetailIndicesOutsideTheCoarseLevelAreRefused) {
  const DetailLevel in = random_details(100, 800, false, 13);
  const std::string bytes = encode_details(in, {.lossless = true});
  EXPECT_THROW(decode_details(bytes, 10), InvalidInput);
}

TEST(WireCodec, PointsPayloadIsNotADetailPayload) {
  const std::string bytes = encode_points(test::sphere(100));
  EXPECT_THROW(decode_details(bytes, 100), InvalidInput);
}

TEST(WireCodec, TruncatedAndCorruptedPayloadsRaiseInvalidInput) {
  const std::string good = encode_points(test::sphere(500), {.precision = Precision::kQuantized});
  EXPECT_THROW(decode_points(""), InvalidInput);
  // Every truncation fails cleanly (no crash), at any cut.
  for (std::size_t cut = 0; cut < good.size(); cut += 7) {
    EXPECT_THROW(decode_points(std::string_view(good).substr(0, cut)), InvalidInput) << cut;
  }
  std::string bad = good;
  for (std::size_t i = 0; i < 12 && i < bad.size(); ++i) bad[i] = char(0xA5 ^ i);
  EXPECT_THROW(decode_points(bad), InvalidInput);
  EXPECT_THROW(decode_points("definitely not draco"), InvalidInput);
}

TEST(WireCodec, SplitChunksCoversThePayloadInOrder) {
  const std::string payload(2500, 'x');
  const auto chunks = split_chunks(payload, 1000);
  ASSERT_EQ(chunks.size(), 3u);
  EXPECT_EQ(chunks[0].size(), 1000u);
  EXPECT_EQ(chunks[2].size(), 500u);
  EXPECT_EQ(split_chunks("", 1000).size(), 1u);
}

// --- deltas of followed streams (StreamLevelsRequest.accept_deltas) --------------------------

bool same_bits(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  return a.size() == b.size() &&
         (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(Vec3)) == 0);
}

/// `level` with every seventh point moved and every eleventh normal turned (bit changes only).
PointSet edited(const PointSet& level) {
  PointSet out = level;
  for (std::size_t i = 0; i < out.size(); i += 7) out.positions[i] += Vec3(1e-3, -2e-3, 0);
  for (std::size_t i = 3; i < out.size(); i += 11) {
    out.normals[i] = (out.normals[i] + Vec3(0, 0, 1e-9)).normalized();
  }
  return out;
}

TEST(WireDelta, ChangedPointsOnlyAndApplyingGivesTheNewLevelBitForBit) {
  const PointSet before = test::sphere(3000, 1, Vec3(0.5, 0, -1), 0.01);
  const PointSet after = edited(before);
  const PointDelta delta = point_delta(before, after, true);
  std::size_t expected = 0;
  for (std::size_t i = 0; i < before.size(); ++i) {
    expected += (i % 7 == 0 || i % 11 == 3) ? 1 : 0;
  }
  ASSERT_EQ(delta.size(), expected);
  EXPECT_TRUE(std::is_sorted(delta.indices.begin(), delta.indices.end()));
  // Through every payload a delta travels in.
  const auto check = [&](const PointDelta& got, const char* what) {
    PointSet level = before;
    apply_point_delta(level, got);
    EXPECT_TRUE(same_bits(level.positions, after.positions)) << what;
    EXPECT_TRUE(same_bits(level.normals, after.normals)) << what;
  };
  check(delta, "in memory");
  check(decode_delta(encode_delta(delta, {.precision = Precision::kFloat64}), delta.size()),
        "Draco, float64");
  check(decode_raw_delta(encode_raw_delta(delta, RawPrecision::kFloat64), delta.size(), true,
                         RawPrecision::kFloat64),
        "raw float64");
  // float32: the level as a fresh RAW_FLOAT32 stream gives it, with the delta applied, is the new
  // level as a fresh RAW_FLOAT32 stream gives it.
  const auto raw32 = [](const PointSet& p) {
    return decode_raw_points(encode_raw_points(p, RawPrecision::kFloat32), p.size(), true,
                             RawPrecision::kFloat32);
  };
  PointSet held = raw32(before);
  apply_point_delta(held, decode_raw_delta(encode_raw_delta(delta, RawPrecision::kFloat32),
                                           delta.size(), true, RawPrecision::kFloat32));
  const PointSet fresh = raw32(after);
  EXPECT_TRUE(same_bits(held.positions, fresh.positions));
  EXPECT_TRUE(same_bits(held.normals, fresh.normals));
  // The indices cost little: Draco's integer coding of ascending indices beats 4 bytes each.
  const std::string draco = encode_delta(delta, {.precision = Precision::kFloat64});
  EXPECT_LT(draco.size(), delta.size() * (48 + 4));
  // Positions only.
  const PointDelta positions = point_delta(before, after, false);
  EXPECT_EQ(positions.size(), (before.size() + 6) / 7);
  EXPECT_FALSE(positions.points.has_normals());
  // Nothing changed: an empty delta, an empty payload.
  const PointDelta none = point_delta(after, after, true);
  EXPECT_EQ(none.size(), 0u);
  EXPECT_TRUE(encode_delta(none, {.precision = Precision::kFloat64}).empty());
  EXPECT_EQ(decode_delta("", 0).size(), 0u);
  EXPECT_EQ(decode_raw_delta("", 0, true, RawPrecision::kFloat64).size(), 0u);
}

TEST(WireDelta, DeltasThatDoNotFitTheLevelAreRefused) {
  const PointSet level = test::sphere(100);
  PointDelta delta = point_delta(level, edited(level), true);
  PointSet target = level;
  PointDelta out_of_range = delta;
  out_of_range.indices.back() = 100;
  EXPECT_THROW(apply_point_delta(target, out_of_range), InvalidInput);
  PointDelta unsorted = delta;
  std::swap(unsorted.indices[0], unsorted.indices[1]);
  EXPECT_THROW(apply_point_delta(target, unsorted), InvalidInput);
  PointSet bare;
  bare.positions = level.positions;
  EXPECT_THROW(apply_point_delta(bare, delta), InvalidInput);
  EXPECT_THROW(point_delta(level, test::sphere(99), true), InvalidInput);
  // Payloads that do not say what the chunk says.
  const std::string raw = encode_raw_delta(delta, RawPrecision::kFloat64);
  EXPECT_THROW(decode_raw_delta(raw, delta.size() + 1, true, RawPrecision::kFloat64), InvalidInput);
  EXPECT_THROW(decode_raw_delta(raw.substr(1), delta.size(), true, RawPrecision::kFloat64),
               InvalidInput);
  const std::string draco = encode_delta(delta, {.precision = Precision::kFloat64});
  EXPECT_THROW(decode_delta(draco, delta.size() - 1), InvalidInput);
  EXPECT_THROW(decode_delta(encode_points(level, {.precision = Precision::kFloat64}), 100),
               InvalidInput);  // no index attribute
  EXPECT_THROW(decode_delta(draco.substr(0, draco.size() / 2), delta.size()), InvalidInput);
}

// The assembler keeps the levels of a stream whose headers say deltas, applies each delta to the
// level it holds, and refuses a delta against a version it does not hold.
TEST(WireDelta, AssemblerAppliesDeltasToTheLevelsItHolds) {
  const PointSet v1 = test::sphere(500, 2);
  const PointSet v2 = edited(v1);
  const PointSet v3 = edited(v2);
  const auto header = [](std::uint64_t version) {
    v1::StreamLevelsResponse m;
    m.set_version(version);
    m.mutable_header()->set_level_count(1);
    m.mutable_header()->set_target_level(0);
    m.mutable_header()->set_deltas(true);
    to_proto(Hierarchy{}, SynthesisOptions{}, m.mutable_header()->mutable_synthesis());
    return m;
  };
  const auto level = [](std::uint64_t version, const std::string& payload, std::uint64_t base,
                        std::size_t delta_points) {
    v1::StreamLevelsResponse m;
    m.set_version(version);
    v1::LevelChunk* c = m.mutable_chunk();
    c->set_level(0);
    c->set_encoding(v1::LEVEL_ENCODING_RAW_FLOAT64);
    c->set_point_count(500);
    c->set_chunk_count(1);
    c->set_payload_bytes(payload.size());
    c->set_has_normals(true);
    c->set_delta_base_version(base);
    c->set_delta_points(delta_points);
    c->set_data(payload);
    return m;
  };
  StreamAssembler assembler;
  assembler.add(header(1));
  const auto whole = assembler.add(level(1, encode_raw_points(v1, RawPrecision::kFloat64), 0, 0));
  ASSERT_TRUE(whole);
  EXPECT_EQ(whole->delta_base_version, 0u);
  // Version 3 against 1 (2 skipped).
  const PointDelta d13 = point_delta(v1, v3, true);
  assembler.add(header(3));
  const auto applied =
      assembler.add(level(3, encode_raw_delta(d13, RawPrecision::kFloat64), 1, d13.size()));
  ASSERT_TRUE(applied);
  EXPECT_EQ(applied->delta_base_version, 1u);
  EXPECT_EQ(applied->delta_points, d13.size());
  EXPECT_TRUE(same_bits(applied->points.positions, v3.positions));
  EXPECT_TRUE(same_bits(applied->points.normals, v3.normals));
  // A delta against version 2, which this client never held.
  const PointDelta d23 = point_delta(v2, v3, true);
  assembler.add(header(4));
  EXPECT_THROW(
      assembler.add(level(4, encode_raw_delta(d23, RawPrecision::kFloat64), 2, d23.size())),
      InvalidInput);
}

}  // namespace
}  // namespace mps::wire
