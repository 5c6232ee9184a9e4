// Attribute edits through the service (issue 26, EditRequest.attributes), without a store and on
// SQLite: an edit is a new version that changes only the values it names (every position and
// normal of every level, every other value, bit for bit), reaches a follower that asks for
// colour, is undone by Revert bit for bit, survives a restart, and hostile requests are refused
// with INVALID_ARGUMENT (ABORTED for a stale expected_version) and change nothing.
#include <gtest/gtest.h>

#include <condition_variable>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <unistd.h>
#include <vector>

#include "logic.h"
#include "mps/error.h"
#include "mps/io.h"
#include "mps/wire/assembler.h"
#include "mps/wire/codec.h"
#include "mps/wire/delta.h"
#include "registry.h"
#include "shapes.h"
#include "store.h"
#include "upload_server.h"

namespace mps::server {
namespace {

namespace fs = std::filesystem;

bool same_bits(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(Vec3)) == 0;
}
bool same_bits(const std::vector<double>& a, const std::vector<double>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(double)) == 0;
}

// Every level of `a` and `b`: positions and normals bit for bit, and the attributes too unless
// `attributes_too` is false.
void expect_same_levels(const Model& a, const Model& b, bool attributes_too) {
  ASSERT_EQ(a.level_count(), b.level_count());
  for (int l = 0; l < a.level_count(); ++l) {
    const PointSet& x = a.level(l);
    const PointSet& y = b.level(l);
    EXPECT_TRUE(same_bits(x.positions, y.positions)) << "level " << l;
    EXPECT_TRUE(same_bits(x.normals, y.normals)) << "level " << l;
    if (!attributes_too) continue;
    ASSERT_EQ(x.attributes.size(), y.attributes.size());
    for (std::size_t k = 0; k < x.attributes.size(); ++k) {
      EXPECT_TRUE(same_bits(x.attributes[k].values, y.attributes[k].values))
          << "level " << l << " channel " << x.attributes[k].name;
    }
  }
}

v1::Vector3 vector(double x, double y, double z) {
  v1::Vector3 v;
  v.set_x(x);
  v.set_y(y);
  v.set_z(z);
  return v;
}

// A follower of `id` that asks for colour, from the finest level only: the finest level of every
// version it completes, as decoded. With `deltas`, a lossless one that accepts deltas.
class ColourFollower {
 public:
  ColourFollower(v1::Mps::Stub& stub, const std::string& id, std::uint32_t finest,
                 bool deltas = false) {
    Uploads::prepare(context_, kAlice);
    v1::StreamLevelsRequest request;
    request.set_id(id);
    request.set_follow(true);
    request.set_start_level(finest);
    request.add_attributes("color");
    request.set_accept_deltas(deltas);
    request.mutable_quantization()->set_lossless(deltas);
    thread_ = std::thread([this, &stub, request] {
      auto reader = stub.StreamLevels(&context_, request);
      wire::StreamAssembler assembler;
      v1::StreamLevelsResponse message;
      while (reader->Read(&message)) {
        if (std::optional<wire::ReceivedLevel> level = assembler.add(message)) {
          std::lock_guard lock(mutex_);
          delta_points_[level->version] =
              level->delta_base_version != 0 ? std::optional(level->delta_points) : std::nullopt;
          payload_bytes_[level->version] = level->payload_bytes;
          received_[level->version] = std::move(level->points);
          changed_.notify_all();
        }
      }
      reader->Finish();
    });
  }
  ~ColourFollower() {
    context_.TryCancel();
    thread_.join();
  }
  // The finest level of `version` as received, waiting up to 60 s for it (empty if it never
  // came).
  PointSet wait_for(std::uint64_t version) {
    std::unique_lock lock(mutex_);
    changed_.wait_for(lock, 60s, [&] { return received_.count(version) > 0; });
    const auto it = received_.find(version);
    return it == received_.end() ? PointSet{} : it->second;
  }
  // The points of the delta `version` came as (none: it came whole).
  std::optional<std::size_t> delta_points(std::uint64_t version) {
    std::lock_guard lock(mutex_);
    return delta_points_[version];
  }

 private:
  grpc::ClientContext context_;
  std::thread thread_;
  std::mutex mutex_;
  std::condition_variable changed_;
  std::map<std::uint64_t, PointSet> received_;
  std::map<std::uint64_t, std::optional<std::size_t>> delta_points_;
  std::map<std::uint64_t, std::size_t> payload_bytes_;

 public:
  // The bytes of `version`'s finest level on the wire.
  std::size_t payload_bytes(std::uint64_t version) {
    std::lock_guard lock(mutex_);
    return payload_bytes_[version];
  }
};

class AttributeEdits : public ::testing::TestWithParam<std::string> {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() /
           ("mps-attribute-edits-" + GetParam() + "-" + std::to_string(::getpid()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    limits_.keep_versions = 8;
    open();
    PointSet input = test::bumpy_sphere(3000, 0.05, 6);
    test::add_test_attributes(input);
    ASSERT_TRUE(server_->send(encode_ply(input), v1::PAYLOAD_FORMAT_PLY, kAlice, &id_).ok());
    v1::AnalysisOptions options;
    options.set_levels(3);
    AnalysisOutcome outcome = run_analysis(*registry().view(id_).input, options);
    registry().install(id_, 0, outcome.model, outcome.stats);
  }
  void TearDown() override {
    server_.reset();
    store_.reset();
    fs::remove_all(dir_);
  }
  // The server anew on the same store (a restart).
  void open() {
    server_.reset();
    store_.reset();
    if (GetParam() == "sqlite") store_ = open_store("sqlite:" + (dir_ / "mps.db").string());
    server_ = std::make_unique<Uploads>(limits_, store_.get());
  }
  Registry& registry() { return server_->registry(); }
  std::shared_ptr<const Model> model(std::uint64_t version = 0) {
    return registry().snapshot(id_, version).model;
  }
  std::uint64_t version() { return registry().snapshot(id_).version; }

  grpc::Status edit(const v1::AttributeEdit& change, v1::EditResponse* out,
                    std::uint64_t expected = 0) {
    grpc::ClientContext context;
    Uploads::prepare(context, kAlice);
    v1::EditRequest request;
    request.set_id(id_);
    request.set_expected_version(expected);
    *request.mutable_attributes() = change;
    return server_->stub().Edit(&context, request, out);
  }
  grpc::Status revert(std::uint64_t to) {
    grpc::ClientContext context;
    Uploads::prepare(context, kAlice);
    v1::RevertRequest request;
    request.set_id(id_);
    request.set_to_version(to);
    v1::RevertResponse response;
    return server_->stub().Revert(&context, request, &response);
  }
  // Red over the half x >= 0 of the finest level.
  static v1::AttributeEdit red_half() {
    v1::AttributeEdit change;
    change.set_name("color");
    *change.mutable_box()->mutable_min() = vector(0, -2, -2);
    *change.mutable_box()->mutable_max() = vector(2, 2, 2);
    for (const double v : {255.0, 0.0, 0.0}) change.add_values(v);
    return change;
  }

  fs::path dir_;
  Limits limits_;
  std::unique_ptr<Store> store_;
  std::unique_ptr<Uploads> server_;
  std::string id_;
};

TEST_P(AttributeEdits, AnEditChangesOnlyWhatItNamesReachesFollowersAndRevertsBitForBit) {
  const std::shared_ptr<const Model> before = model();
  const int finest = before->level_count() - 1;
  ColourFollower follower(server_->stub(), id_, std::uint32_t(finest));
  ASSERT_FALSE(follower.wait_for(1).empty());  // it holds version 1 before the edit

  v1::EditResponse response;
  ASSERT_TRUE(edit(red_half(), &response, 1).ok());
  EXPECT_EQ(response.version(), 2u);
  EXPECT_EQ(response.points_moved(), 0u);
  const std::shared_ptr<const Model> after = model();
  expect_same_levels(*before, *after, false);
  EXPECT_EQ(after->anchor_level(), finest);
  const PointSet& old_finest = before->level(finest);
  const PointSet& new_finest = after->level(finest);
  std::size_t red = 0;
  for (std::size_t i = 0; i < old_finest.size(); ++i) {
    const bool inside = old_finest.positions[i].x() >= 0;
    for (std::size_t c = 0; c < 3; ++c) {
      const double want = inside ? (c == 0 ? 255 : 0) : old_finest.attributes[0].values[3 * i + c];
      ASSERT_EQ(new_finest.attributes[0].values[3 * i + c], want) << i;
    }
    red += inside && old_finest.attributes[0].values[3 * i + 1] != 0;
  }
  EXPECT_GT(red, 0u);
  EXPECT_LE(red, response.attribute_points_changed());
  EXPECT_TRUE(same_bits(new_finest.attributes[1].values, old_finest.attributes[1].values));
  for (int l = 0; l < finest; ++l) {
    EXPECT_TRUE(same_bits(after->level(l).attributes[0].values,
                          before->level(l).attributes[0].values));
  }
  // The follower receives the new colours (8-bit colour is exact in every quantization).
  const PointSet followed = follower.wait_for(2);
  ASSERT_EQ(followed.attributes.size(), 1u);
  EXPECT_EQ(followed.attributes[0].values, new_finest.attributes[0].values);

  ASSERT_TRUE(revert(1).ok());
  EXPECT_EQ(version(), 3u);
  expect_same_levels(*before, *model(), true);
  EXPECT_EQ(follower.wait_for(3).attributes[0].values, old_finest.attributes[0].values);
}

TEST_P(AttributeEdits, ACoarseEditIsDurableAndItsFinerLevelsFollowTheResiduals) {
  const std::shared_ptr<const Model> before = model();
  v1::AttributeEdit change;
  change.set_name("intensity");
  change.set_level(1);
  for (const std::uint32_t i : {0u, 5u, 9u}) change.mutable_indices()->add_indices(i);
  for (const double v : {0.5, 1.5, -2.0}) change.add_values(v);
  v1::EditResponse response;
  ASSERT_TRUE(edit(change, &response).ok());
  EXPECT_EQ(response.attribute_points_changed(), 3u);
  const std::shared_ptr<const Model> after = model();
  expect_same_levels(*before, *after, false);
  EXPECT_EQ(after->level(1).attributes[1].values[5], 1.5);
  EXPECT_FALSE(same_bits(after->level(2).attributes[1].values,
                         before->level(2).attributes[1].values));
  if (GetParam() != "sqlite") return;
  open();  // a restart: the version comes back from the store
  expect_same_levels(*after, *model(2), true);
  expect_same_levels(*before, *model(1), true);
  ASSERT_TRUE(revert(1).ok());
  expect_same_levels(*before, *model(), true);
  open();
  expect_same_levels(*before, *model(3), true);
}

TEST_P(AttributeEdits, HostileEditsAreRefusedAndChangeNothing) {
  const std::shared_ptr<const Model> before = model();
  const std::size_t n = before->point_count(before->level_count() - 1);
  const auto refused = [&](const v1::AttributeEdit& change, grpc::StatusCode code,
                           const char* what) {
    v1::EditResponse response;
    const grpc::Status status = edit(change, &response, code == grpc::StatusCode::ABORTED ? 7 : 0);
    EXPECT_EQ(status.error_code(), code) << what << ": " << status.error_message();
    EXPECT_EQ(version(), 1u) << what;
  };
  const auto with = [](std::function<void(v1::AttributeEdit&)> f) {
    v1::AttributeEdit change = red_half();
    f(change);
    return change;
  };
  const double nan = std::numeric_limits<double>::quiet_NaN();
  using grpc::StatusCode;
  refused(with([](auto& c) { c.set_name("class"); }), StatusCode::INVALID_ARGUMENT, "channel");
  refused(with([](auto& c) { c.set_name(""); }), StatusCode::INVALID_ARGUMENT, "no name");
  refused(with([](auto& c) { c.add_values(1); }), StatusCode::INVALID_ARGUMENT, "4 values");
  refused(with([](auto& c) { c.set_values(0, 256); }), StatusCode::INVALID_ARGUMENT, "256");
  refused(with([](auto& c) { c.set_values(0, 0.5); }), StatusCode::INVALID_ARGUMENT, "0.5");
  refused(with([&](auto& c) { c.set_values(0, nan); }), StatusCode::INVALID_ARGUMENT, "NaN");
  refused(with([&](auto& c) {
            c.set_name("intensity");
            c.clear_values();
            c.add_values(nan);
          }),
          StatusCode::INVALID_ARGUMENT, "NaN float");
  refused(with([](auto& c) {
            c.set_name("intensity");
            c.clear_values();
            c.add_values(1e300);
          }),
          StatusCode::INVALID_ARGUMENT, "beyond float32");
  refused(with([](auto& c) { c.set_level(3); }), StatusCode::INVALID_ARGUMENT, "level");
  refused(with([](auto& c) { c.clear_selection(); }), StatusCode::INVALID_ARGUMENT, "no points");
  refused(with([](auto& c) { c.mutable_box()->clear_max(); }), StatusCode::INVALID_ARGUMENT,
          "half a box");
  refused(with([&](auto& c) { c.mutable_box()->mutable_min()->set_y(nan); }),
          StatusCode::INVALID_ARGUMENT, "NaN box");
  refused(with([](auto& c) { *c.mutable_box()->mutable_min() = vector(3, 0, 0); }),
          StatusCode::INVALID_ARGUMENT, "inverted box");
  refused(with([](auto& c) {
            *c.mutable_sphere()->mutable_center() = vector(0, 0, 0);
            c.mutable_sphere()->set_radius(-1);
          }),
          StatusCode::INVALID_ARGUMENT, "negative radius");
  refused(with([&](auto& c) { c.mutable_indices()->add_indices(std::uint32_t(n)); }),
          StatusCode::INVALID_ARGUMENT, "index out of range");
  refused(with([](auto& c) {
            c.mutable_indices()->add_indices(4);
            c.mutable_indices()->add_indices(4);
          }),
          StatusCode::INVALID_ARGUMENT, "repeated index");
  refused(with([](auto& c) {
            c.mutable_indices()->add_indices(1);
            c.mutable_indices()->add_indices(2);
            c.add_values(1);
          }),
          StatusCode::INVALID_ARGUMENT, "4 values for 2 points");
  refused(red_half(), StatusCode::ABORTED, "stale expected_version");
  expect_same_levels(*before, *model(), true);

  // Nothing selected, or the values already held: the current version answers.
  v1::EditResponse response;
  v1::AttributeEdit far = red_half();
  *far.mutable_box()->mutable_min() = vector(50, 50, 50);
  *far.mutable_box()->mutable_max() = vector(51, 51, 51);
  ASSERT_TRUE(edit(far, &response).ok());
  EXPECT_EQ(response.version(), 1u);
  EXPECT_EQ(response.attribute_points_changed(), 0u);
  v1::AttributeEdit same;
  same.set_name("color");
  same.mutable_indices()->add_indices(0);
  for (int c = 0; c < 3; ++c) same.add_values(before->level(2).attributes[0].values[c]);
  ASSERT_TRUE(edit(same, &response).ok());
  EXPECT_EQ(response.version(), 1u);
  EXPECT_EQ(version(), 1u);
}

// Issue 26: BandScalingEdit.scale_attributes scales the attribute residuals (without it colours
// stay bit for bit), is shown by GetInfo, kept across a restart and undone by Revert.
TEST_P(AttributeEdits, BandScalingScalesAttributeDetailsOnlyWhenAsked) {
  const std::shared_ptr<const Model> before = model();
  const auto scale = [&](bool attributes) {
    grpc::ClientContext context;
    Uploads::prepare(context, kAlice);
    v1::EditRequest request;
    request.set_id(id_);
    request.mutable_band_scaling()->add_factors(1);
    request.mutable_band_scaling()->add_factors(2);
    request.mutable_band_scaling()->set_scale_attributes(attributes);
    v1::EditResponse response;
    EXPECT_TRUE(server_->stub().Edit(&context, request, &response).ok());
    return response.version();
  };
  EXPECT_EQ(scale(false), 2u);
  const std::shared_ptr<const Model> plain = model();
  EXPECT_TRUE(same_bits(plain->level(2).attributes[0].values, before->level(2).attributes[0].values));
  EXPECT_EQ(scale(true), 3u);  // the same factors, now scaling the colours: a new version
  const std::shared_ptr<const Model> scaled = model();
  expect_same_levels(*plain, *scaled, false);
  EXPECT_FALSE(same_bits(scaled->level(2).attributes[0].values,
                         before->level(2).attributes[0].values));
  EXPECT_EQ(scale(true), 3u);  // unchanged: no version
  v1::HierarchyInfo info;
  fill_info(registry().view(id_), &info);
  EXPECT_TRUE(info.band_scaling_scales_attributes());
  if (GetParam() == "sqlite") {
    open();
    expect_same_levels(*scaled, *model(3), true);
    EXPECT_TRUE(model(3)->synthesis_options().scale_attributes);
    expect_same_levels(*plain, *model(2), true);
    EXPECT_FALSE(model(2)->synthesis_options().scale_attributes);
  }
  ASSERT_TRUE(revert(1).ok());
  expect_same_levels(*before, *model(), true);
  EXPECT_FALSE(model()->synthesis_options().scale_attributes);
}

// Issue 26, deltas with channels: a point whose values alone changed is in the delta with them;
// the Draco delta carries the channels exact (8-bit colour, float32, float64) after its index,
// and applying it gives the new level bit for bit; a delta whose channels do not fit the level,
// or a payload read with another layout, is refused.
TEST(AttributeDelta, ValuesTravelInDeltasAndApplyBitForBit) {
  PointSet before = test::sphere(500);
  test::add_test_attributes(before);
  before.attributes.push_back({"depth", AttributeType::kFloat64, 1, {}});
  for (std::size_t i = 0; i < before.size(); ++i) {
    before.attributes[2].values.push_back(0.1 * double(i) + 1e-12);
  }
  PointSet after = before;
  after.positions[3] += Vec3(1e-3, 0, 0);          // moved
  after.attributes[0].values[3 * 10 + 1] = 77;     // colour
  after.attributes[1].values[20] = double(0.3f);   // intensity
  after.attributes[2].values[30] = -5.25e-7;       // depth
  const std::vector<std::string> names = {"color", "intensity", "depth"};
  const wire::PointDelta delta = wire::point_delta(before, after, true, names);
  EXPECT_EQ(delta.indices, (std::vector<Index>{3, 10, 20, 30}));
  ASSERT_EQ(delta.points.attributes.size(), 3u);
  // Only colour named: the intensity and depth edits are not its changes.
  EXPECT_EQ(wire::point_delta(before, after, true, {"color"}).indices,
            (std::vector<Index>{3, 10}));
  EXPECT_EQ(wire::point_delta(before, after, true).indices, (std::vector<Index>{3}));
  wire::PointEncoding encoding{.precision = wire::Precision::kFloat64};
  encoding.attributes = names;
  const std::string payload = wire::encode_delta(delta, encoding);
  const wire::PointDelta back =
      wire::decode_delta(payload, delta.size(), attribute_layout(before.attributes));
  PointSet level = before;
  wire::apply_point_delta(level, back);
  EXPECT_TRUE(same_bits(level.positions, after.positions));
  for (std::size_t k = 0; k < 3; ++k) {
    EXPECT_TRUE(same_bits(level.attributes[k].values, after.attributes[k].values)) << k;
  }
  // Without channels the payload is the delta of before, byte for byte.
  wire::PointDelta bare = delta;
  bare.points.attributes.clear();
  EXPECT_EQ(wire::encode_delta(delta, {.precision = wire::Precision::kFloat64}),
            wire::encode_delta(bare, {.precision = wire::Precision::kFloat64}));
  // Hostile: another layout, a channel the level lacks, a channel of another type.
  PointAttributes two = attribute_layout(before.attributes);
  two.pop_back();
  EXPECT_THROW(wire::decode_delta(payload, delta.size(), two), InvalidInput);
  PointAttributes retyped = attribute_layout(before.attributes);
  retyped[0].components = 4;
  EXPECT_THROW(wire::decode_delta(payload, delta.size(), retyped), InvalidInput);
  PointSet lacking = before;
  lacking.attributes.pop_back();
  EXPECT_THROW(wire::apply_point_delta(lacking, back), InvalidInput);
  EXPECT_THROW(wire::point_delta(lacking, after, true, names), InvalidInput);
}

// Issue 26: a lossless follower that asks for colour and accepts deltas gets an attribute edit
// of a few points as a delta of those points, and holds the version's colours bit for bit; an
// edit of most of the level comes whole.
TEST_P(AttributeEdits, AFollowerWithColourGetsAnAttributeEditAsADelta) {
  const std::shared_ptr<const Model> before = model();
  const int finest = before->level_count() - 1;
  ColourFollower follower(server_->stub(), id_, std::uint32_t(finest), true);
  ASSERT_FALSE(follower.wait_for(1).empty());
  v1::AttributeEdit few;
  few.set_name("color");
  for (const std::uint32_t i : {2u, 30u, 31u, 400u, 1999u}) few.mutable_indices()->add_indices(i);
  for (const double v : {1.0, 2.0, 3.0}) few.add_values(v);
  v1::EditResponse response;
  ASSERT_TRUE(edit(few, &response).ok());
  ASSERT_EQ(response.attribute_points_changed(), 5u);
  const PointSet second = follower.wait_for(2);
  EXPECT_EQ(follower.delta_points(2), std::optional<std::size_t>(5));
  // The figure (bytes do not depend on load): the delta against the whole level.
  std::printf("attribute edit of 5 points: delta %zu bytes, whole level %zu bytes\n",
              follower.payload_bytes(2), follower.payload_bytes(1));
  EXPECT_LT(follower.payload_bytes(2) * 20, follower.payload_bytes(1));
  ASSERT_EQ(second.attributes.size(), 1u);
  EXPECT_EQ(second.attributes[0].values, model()->level(finest).attributes[0].values);
  EXPECT_TRUE(same_bits(second.positions, before->level(finest).positions));
  // Most of the level: whole.
  v1::AttributeEdit most = red_half();
  *most.mutable_box()->mutable_min() = vector(-2, -2, -2);
  ASSERT_TRUE(edit(most, &response).ok());
  const PointSet third = follower.wait_for(3);
  EXPECT_EQ(follower.delta_points(3), std::nullopt);
  EXPECT_EQ(third.attributes[0].values, model()->level(finest).attributes[0].values);
  // Reverted to version 2: a delta again, of what differs from the version it holds.
  ASSERT_TRUE(revert(2).ok());
  const PointSet fourth = follower.wait_for(4);
  EXPECT_EQ(fourth.attributes[0].values, second.attributes[0].values);
}

INSTANTIATE_TEST_SUITE_P(Stores, AttributeEdits, ::testing::Values("memory", "sqlite"));

}  // namespace
}  // namespace mps::server
