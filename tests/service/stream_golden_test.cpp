// Golden digests of the streams (issue 24): one generated, analysed model streamed in every mode
// through the logic layer (plan_stream, stream_version), each level's bytes reduced to an FNV-1a
// digest and compared with the values pinned below. A refactoring of the stream must keep every
// byte: these digests say where it did not.
//
// Analysis and synthesis call exp, and glibc's libmvec picks its variant by CPU, so the model's
// last bits may differ on another machine. The test pins a digest of the analysed hierarchy (and
// of the edited version) too: where that differs, the payload comparison is skipped with the
// reason; where it matches, every payload must. The points-mode payloads are also checked against
// what the wire codec makes of the model's levels directly, which holds on any CPU.

#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <map>
#include <string>
#include <vector>

#include "analysed.h"
#include "logic.h"
#include "mps/wire/codec.h"
#include "mps/wire/raw.h"

namespace mps::server {
namespace {

/// FNV-1a, 64 bits.
class Fnv {
 public:
  void add(const void* data, std::size_t size) {
    const auto* p = static_cast<const unsigned char*>(data);
    for (std::size_t i = 0; i < size; ++i) {
      hash_ ^= p[i];
      hash_ *= 0x100000001b3ull;
    }
  }
  void add(std::string_view s) { add(s.data(), s.size()); }
  template <class T>
  void add_value(const T& v) {
    add(&v, sizeof v);
  }
  template <class T>
  void add_vector(const std::vector<T>& v) {
    add_value(v.size());
    if (!v.empty()) add(v.data(), v.size() * sizeof(T));
  }
  std::uint64_t value() const { return hash_; }

 private:
  std::uint64_t hash_ = 0xcbf29ce484222325ull;
};

std::uint64_t digest_of(std::string_view bytes) {
  Fnv f;
  f.add(bytes);
  return f.value();
}

void add_level(Fnv& f, const PointSet& level) {
  f.add_vector(level.positions);
  f.add_vector(level.normals);
}

/// Every level and detail tuple of a model: what the streams are made of.
std::uint64_t model_digest(const Model& model) {
  Fnv f;
  for (int l = 0; l < model.level_count(); ++l) add_level(f, model.level(l));
  for (const DetailLevel& d : model.hierarchy().details) {
    f.add_vector(d.triangles);
    f.add_vector(d.beta1);
    f.add_vector(d.beta2);
    f.add_vector(d.delta);
    f.add_vector(d.delta_tilde);
    f.add_vector(d.corrected);
    f.add_vector(d.correction);
    f.add_vector(d.fast_correction);
  }
  return f.value();
}

/// One level as a stream sent it: its chunks' data joined, and the chunk fields that say how to
/// read it (not the timings).
struct SentLevel {
  int level = 0;
  v1::LevelEncoding encoding = v1::LEVEL_ENCODING_UNSPECIFIED;
  std::uint64_t points = 0;
  bool has_normals = false;
  std::uint64_t delta_base = 0;
  std::uint64_t delta_points = 0;
  std::uint32_t chunks = 0;
  std::string payload;

  std::uint64_t digest() const {
    Fnv f;
    f.add_value(level);
    f.add_value(int(encoding));
    f.add_value(points);
    f.add_value(has_normals);
    f.add_value(delta_base);
    f.add_value(delta_points);
    f.add_value(chunks);
    f.add(payload);
    return f.value();
  }
};

struct SentStream {
  std::string header;  ///< the header message's fields, serialized
  std::vector<SentLevel> levels;
};

SentStream record(const Snapshot& snapshot, const v1::StreamLevelsRequest& request,
                  const Snapshot* base = nullptr) {
  SentStream out;
  const StreamPlan plan = plan_stream(*snapshot.model, request);
  const bool done = stream_version(
      "golden", snapshot, plan,
      [&](const v1::StreamLevelsResponse& m) {
        if (m.has_header()) {
          out.header = m.header().SerializeAsString();
          return true;
        }
        const v1::LevelChunk& c = m.chunk();
        if (c.chunk_index() == 0) {
          out.levels.push_back({int(c.level()),
                                c.encoding(),
                                c.point_count(),
                                c.has_normals(),
                                c.delta_base_version(),
                                c.delta_points(),
                                c.chunk_count(),
                                {}});
        }
        out.levels.back().payload += c.data();
        return true;
      },
      [] { return false; }, nullptr, base);
  EXPECT_TRUE(done);
  return out;
}

/// A request with small chunks, so that levels go in several.
v1::StreamLevelsRequest request_of(v1::TransferMode mode, bool lossless,
                                   std::vector<v1::LevelEncoding> encodings = {}) {
  v1::StreamLevelsRequest r;
  r.set_mode(mode);
  r.mutable_quantization()->set_lossless(lossless);
  r.set_max_chunk_bytes(4096);
  for (const auto e : encodings) r.add_accepted_encodings(e);
  return r;
}

struct Case {
  std::string name;
  v1::StreamLevelsRequest request;
  bool edited = false;  ///< stream the edited version, as deltas against the analysed one
};

std::vector<Case> cases() {
  using v1::LEVEL_ENCODING_DETAILS;
  using v1::LEVEL_ENCODING_DRACO;
  using v1::LEVEL_ENCODING_RAW_FLOAT32;
  using v1::LEVEL_ENCODING_RAW_FLOAT64;
  const auto P = v1::TRANSFER_MODE_POINTS;
  const auto D = v1::TRANSFER_MODE_DETAILS;
  std::vector<Case> out;
  out.push_back({"points lossless draco", request_of(P, true)});
  out.push_back({"points lossless raw64", request_of(P, true, {LEVEL_ENCODING_RAW_FLOAT64})});
  out.push_back({"points raw32", request_of(P, false, {LEVEL_ENCODING_RAW_FLOAT32})});
  out.push_back({"points draco 14 bit ordered", request_of(P, false)});
  Case spacing{"points draco 12 bit any order spacing", request_of(P, false)};
  spacing.request.set_any_order(true);
  spacing.request.mutable_quantization()->set_position_bits(12);
  spacing.request.mutable_quantization()->set_spacing_relative(true);
  out.push_back(spacing);
  Case spacing_ordered{"points draco ordered spacing", request_of(P, false)};
  spacing_ordered.request.mutable_quantization()->set_spacing_relative(true);
  out.push_back(spacing_ordered);
  Case positions{"points raw64 positions only", request_of(P, true, {LEVEL_ENCODING_RAW_FLOAT64})};
  positions.request.set_positions_only(true);
  out.push_back(positions);
  Case positions_draco{"points draco positions only", request_of(P, false)};
  positions_draco.request.set_positions_only(true);
  out.push_back(positions_draco);
  out.push_back(
      {"details lossless", request_of(D, true, {LEVEL_ENCODING_DRACO, LEVEL_ENCODING_DETAILS})});
  out.push_back({"details quantized matched",
                 request_of(D, false, {LEVEL_ENCODING_DRACO, LEVEL_ENCODING_DETAILS})});
  Case bits{"details quantized 12 detail bits",
            request_of(D, false, {LEVEL_ENCODING_DRACO, LEVEL_ENCODING_DETAILS})};
  bits.request.mutable_quantization()->set_detail_bits(12);
  out.push_back(bits);
  Case grouped{"details grouped any order",
               request_of(D, false, {LEVEL_ENCODING_DRACO, LEVEL_ENCODING_DETAILS})};
  grouped.request.set_any_order(true);
  out.push_back(grouped);
  Case grouped_raw{"details grouped raw32 base",
                   request_of(D, false, {LEVEL_ENCODING_RAW_FLOAT32, LEVEL_ENCODING_DETAILS})};
  grouped_raw.request.set_any_order(true);
  out.push_back(grouped_raw);
  for (const auto mode : {P, D}) {
    Case live{mode == P ? "points live band factors" : "details live band factors",
              request_of(mode, true, {LEVEL_ENCODING_DRACO, LEVEL_ENCODING_DETAILS})};
    live.request.add_band_factors(1.5);
    live.request.add_band_factors(0.5);
    out.push_back(live);
  }
  Case live_quantized{"points live band factors quantized", request_of(P, false)};
  live_quantized.request.add_band_factors(0.8);
  live_quantized.request.add_band_factors(1.2);
  out.push_back(live_quantized);
  Case from_one{"points start 1 target 1", request_of(P, true)};
  from_one.request.set_start_level(1);
  from_one.request.set_target_level(1);
  out.push_back(from_one);
  for (const auto& [name, encoding, lossless] :
       {std::tuple{"deltas raw64", LEVEL_ENCODING_RAW_FLOAT64, true},
        std::tuple{"deltas raw32", LEVEL_ENCODING_RAW_FLOAT32, false},
        std::tuple{"deltas lossless draco", LEVEL_ENCODING_DRACO, true}}) {
    Case delta{name, request_of(P, lossless, {encoding}), true};
    delta.request.set_follow(true);
    delta.request.set_accept_deltas(true);
    out.push_back(delta);
  }
  Case whole{"edited version without deltas", request_of(P, true), true};
  out.push_back(whole);
  return out;
}

// Pinned on the machine the digests were made on (x86-64, Debian 12's glibc); see the header.
constexpr std::uint64_t kModelDigest = 0x92c9c302eb492abaull;
constexpr std::uint64_t kEditedDigest = 0x631080651611c665ull;
const std::map<std::string, std::vector<std::uint64_t>>& pinned() {
  // Per case: the header's digest, then each level's.
  static const std::map<std::string, std::vector<std::uint64_t>> table = {
      {"points lossless draco",
       {0x8096a2e012adb0beull, 0xf7f6cbc6db2ddba7ull, 0xf0cdddc1bc1ff71full,
        0xf4544fdecb67beffull}},
      {"points lossless raw64",
       {0x8096a7e012adb93dull, 0x0509edc358218f4bull, 0x60dd36b85f08d761ull,
        0xa29b0f54c0d438e7ull}},
      {"points raw32",
       {0x15c82b2e06ca87e9ull, 0x659096f379341a06ull, 0x8eecc0a815dbb563ull,
        0xd605b44d7432426full}},
      {"points draco 14 bit ordered",
       {0x15c8292e06ca8483ull, 0x6576bcdb217c123bull, 0x2a7b74e4f0689ff5ull,
        0x344ca95b1365dd96ull}},
      {"points draco 12 bit any order spacing",
       {0xbb24dfb07f3df400ull, 0xa05cba6aa91e7623ull, 0x58b5edc3dd7ca51cull,
        0x0c0ad7e7c5b5793aull}},
      {"points draco ordered spacing",
       {0x62ceb545d07792b6ull, 0xef593fc7bb5a11a8ull, 0xcbc549ba8c9b9265ull,
        0x344ca95b1365dd96ull}},
      {"points raw64 positions only",
       {0x8096a7e012adb93dull, 0x5c280265837b618aull, 0x69f3ff9ba107553eull,
        0x125e618547521c1full}},
      {"points draco positions only",
       {0x15c8292e06ca8483ull, 0xaa0e46c37bf7cc31ull, 0xa7e9e4ffd948f0c0ull,
        0xc03e3dab62fc17d2ull}},
      {"details lossless",
       {0x6c9e5afc45e697fbull, 0xf7f6cbc6db2ddba7ull, 0x21b0d64f186312e7ull,
        0x7b4f4439744ced37ull}},
      {"details quantized matched",
       {0x64c2aa910ce31efeull, 0xde998bf35ce25b8full, 0x4b4f086ee50fe981ull,
        0x2c82bfd1206ad99bull}},
      {"details quantized 12 detail bits",
       {0x5d69e4dc49a28004ull, 0x6576bcdb217c123bull, 0x09ce31ce1500677dull,
        0x2f0dcce97ae0ba24ull}},
      {"details grouped any order",
       {0x64c2aa910ce31efeull, 0x484fd5d90311948dull, 0xd92edc0bef21def8ull,
        0x2b2e1bbc865f7b52ull}},
      {"details grouped raw32 base",
       {0x64c2a8910ce31b98ull, 0x659096f379341a06ull, 0xce2031188586a472ull,
        0x379355d2d8f784e4ull}},
      {"points live band factors",
       {0x6e8522752aa37176ull, 0xf7f6cbc6db2ddba7ull, 0xe4bddadbe5944dc5ull,
        0x4ec91e256ea73e95ull}},
      {"details live band factors",
       {0xb85a0bf63f173de3ull, 0xf7f6cbc6db2ddba7ull, 0x21b0d64f186312e7ull,
        0x7b4f4439744ced37ull}},
      {"points live band factors quantized",
       {0xaa073693ad194fceull, 0x6576bcdb217c123bull, 0x54bfb6702f272437ull,
        0x265deaf741ff0430ull}},
      {"points start 1 target 1",
       {0xc8c8b146762e26a7ull, 0xf0cdddc1bc1ff71full}},
      {"deltas raw64",
       {0x6b942c6ed9ecf29full, 0xb3ca4b14c6f893a0ull, 0x60d68f0387787ef5ull,
        0x1ae8ec47ac194c50ull}},
      {"deltas raw32",
       {0xc984afa085b2f433ull, 0x76095d444a753c65ull, 0xbed57f89c63d2067ull,
        0x08c84eecf5021591ull}},
      {"deltas lossless draco",
       {0x5314596ecc785528ull, 0x5e185f76799605ffull, 0xa3868125f194c4f0ull,
        0x0563e215d8448f9dull}},
      {"edited version without deltas",
       {0x317e5bf4a1844e3bull, 0xf7f6cbc6db2ddba7ull, 0xb55cc12884cdfddbull,
        0xd1ed3ee893fcd5f8ull}},
  };
  return table;
}

class StreamGolden : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    const test::AnalysedModel& shared = test::analysed_height_field(40);
    analysed_ = new Snapshot{shared.outcome.model, 1};
    // A few points of level 1 move: the finer levels follow, level 0 stays.
    v1::EditRequest edit;
    edit.set_wait_for_levels(true);
    v1::PositionsEdit* positions = edit.mutable_positions();
    positions->set_level(1);
    const PointSet& level1 = shared.outcome.model->level(1);
    for (const std::uint32_t i : {3u, 17u, 40u}) {
      positions->add_indices(i);
      const Vec3 p = level1.positions[i];
      positions->add_positions(p.x());
      positions->add_positions(p.y());
      positions->add_positions(p.z() + 0.01);
    }
    const EditOutcome outcome = apply_edit(*shared.outcome.model, edit);
    ASSERT_TRUE(outcome.model);
    edited_ = new Snapshot{outcome.model, 2};
  }

  static const Snapshot* analysed_;
  static const Snapshot* edited_;
};
const Snapshot* StreamGolden::analysed_ = nullptr;
const Snapshot* StreamGolden::edited_ = nullptr;

std::string hex(std::uint64_t v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "0x%016llxull", static_cast<unsigned long long>(v));
  return buf;
}

TEST_F(StreamGolden, EveryModeSendsThePinnedBytes) {
  const std::uint64_t model = model_digest(*analysed_->model);
  const std::uint64_t edited = model_digest(*edited_->model);
  std::map<std::string, std::vector<std::uint64_t>> got;
  std::string table;
  for (const Case& c : cases()) {
    const SentStream s =
        c.edited ? record(*edited_, c.request, analysed_) : record(*analysed_, c.request);
    if (c.request.accept_deltas()) {
      // The edit moved 3 points of level 1 (and the normals of their neighbours): level 0 goes
      // as an empty delta, level 1 as a delta of a few points.
      ASSERT_GE(s.levels.size(), 2u) << c.name;
      EXPECT_EQ(s.levels[0].delta_base, 1u) << c.name;
      EXPECT_EQ(s.levels[0].delta_points, 0u) << c.name;
      EXPECT_EQ(s.levels[1].delta_base, 1u) << c.name;
      EXPECT_GE(s.levels[1].delta_points, 3u) << c.name;
      EXPECT_LT(s.levels[1].delta_points * 2, s.levels[1].points) << c.name;
    }
    std::vector<std::uint64_t>& digests = got[c.name];
    digests.push_back(digest_of(s.header));
    for (const SentLevel& l : s.levels) digests.push_back(l.digest());
    table += "      {\"" + c.name + "\", {";
    for (std::size_t i = 0; i < digests.size(); ++i) table += (i ? ", " : "") + hex(digests[i]);
    table += "}},\n";
  }
  std::printf("model %s edited %s\n%s", hex(model).c_str(), hex(edited).c_str(), table.c_str());
  if (model != kModelDigest || edited != kEditedDigest) {
    GTEST_SKIP()
        << "the analysed model's digest " << hex(model) << " (edited " << hex(edited)
        << ") is not the pinned " << hex(kModelDigest) << " (" << hex(kEditedDigest)
        << "): exp (libmvec) rounds otherwise on this CPU, so the payloads differ by "
           "right; the codec oracle (PointsModePayloadsAreTheCodecsOfTheLevels) still runs";
  }
  ASSERT_EQ(got.size(), pinned().size());
  for (const auto& [name, digests] : pinned()) {
    ASSERT_TRUE(got.count(name)) << name;
    EXPECT_EQ(got[name], digests) << name;
  }
}

// What points mode sends is the wire codec's encoding of each stored level, on any CPU.
TEST_F(StreamGolden, PointsModePayloadsAreTheCodecsOfTheLevels) {
  const Model& model = *analysed_->model;
  int checked = 0;
  for (const Case& c : cases()) {
    if (c.edited || c.request.mode() != v1::TRANSFER_MODE_POINTS ||
        c.request.band_factors_size() != 0) {
      continue;
    }
    const StreamPlan plan = plan_stream(model, c.request);
    const SentStream s = record(*analysed_, c.request);
    ASSERT_EQ(int(s.levels.size()), plan.target_level - plan.start_level + 1) << c.name;
    for (const SentLevel& sent : s.levels) {
      const PointSet& level = model.level(sent.level);
      std::string expected;
      if (plan.points_encoding == v1::LEVEL_ENCODING_DRACO) {
        wire::PointEncoding e = plan.points;
        if (plan.spacing_relative && sent.level < plan.target_level) {
          const double ratio = double(model.level(plan.target_level).size()) / double(level.size());
          e.position_bits = std::max(1, e.position_bits - int(std::lround(0.5 * std::log2(ratio))));
        }
        expected = wire::encode_points(level, e);
      } else {
        PointSet copy = level;
        if (!plan.points.with_normals) copy.normals.clear();
        expected =
            wire::encode_raw_points(copy, plan.points_encoding == v1::LEVEL_ENCODING_RAW_FLOAT64
                                              ? wire::RawPrecision::kFloat64
                                              : wire::RawPrecision::kFloat32);
      }
      EXPECT_EQ(sent.payload, expected) << c.name << " level " << sent.level;
      EXPECT_EQ(sent.points, level.size());
      EXPECT_EQ(sent.has_normals, plan.points.with_normals);
      ++checked;
    }
  }
  EXPECT_GE(checked, 20);
}

}  // namespace
}  // namespace mps::server
