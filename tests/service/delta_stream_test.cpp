// Followed streams that accept deltas (issue 16): under concurrent edits, every follower applies
// every delta it gets and holds, for each version it completes, exactly that version's levels as
// a fresh stream of its encoding gives them; a slow follower that skips versions gets deltas
// against the version it holds. An in-process server on loopback, real channels.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <atomic>
#include <cstring>
#include <map>
#include <mutex>
#include <thread>

#include "logic.h"
#include "loopback_server.h"
#include "mps/editing.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/assembler.h"
#include "mps/wire/convert.h"
#include "mps/wire/raw.h"
#include "registry.h"
#include "service.h"
#include "shapes.h"

namespace mps::server {
namespace {

bool same_bits(const std::vector<Vec3>& a, const std::vector<Vec3>& b) {
  return a.size() == b.size() &&
         (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(Vec3)) == 0);
}

/// What a client of `encoding` holds of `level` after a fresh stream: the server's doubles, or
/// each rounded to float32.
PointSet as_received(const PointSet& level, v1::LevelEncoding encoding, bool positions_only) {
  PointSet out = level;
  if (positions_only) out.normals.clear();
  if (encoding != v1::LEVEL_ENCODING_RAW_FLOAT32) return out;
  return wire::decode_raw_points(wire::encode_raw_points(out, wire::RawPrecision::kFloat32),
                                 out.size(), out.has_normals(), wire::RawPrecision::kFloat32);
}

struct FollowerSpec {
  std::string name;
  v1::LevelEncoding encoding;
  bool lossless;
  bool positions_only = false;
  bool accept_deltas = true;
  /// A follower that reads nothing after the first message until this many edits are done: the
  /// server stalls on its first version (flow control), the edits pile up, and its next version
  /// skips them.
  int stall_until_edits = 0;
  bool expect_deltas = true;
};

struct FollowerLog {
  std::map<std::uint64_t, std::vector<PointSet>> versions;  // every version completed
  std::size_t delta_levels = 0;
  std::size_t whole_levels_after_first = 0;
  std::vector<std::pair<std::uint64_t, std::uint64_t>> bases;  // (version, delta base)
  std::string error;
  std::atomic<std::uint64_t> completed{0};  ///< the last version held, for the editor to wait on
};

class DeltaStreams : public ::testing::Test {
 protected:
  void SetUp() override {
    registry_ = std::make_unique<Registry>(Limits{});
    service_ = std::make_unique<MpsService>(*registry_);
    server_ = test::serve_on_loopback(*service_, &port_);
    ASSERT_NE(port_, 0);
    const PointSet input = test::bumpy_sphere(20000, 0.05, 6);
    v1::AnalysisOptions options;
    options.set_levels(4);
    outcome_ = run_analysis(input, options);
    id_ = registry_->add("bumps", input);
    registry_->install(id_, 0, outcome_.model, outcome_.stats);
  }
  void TearDown() override {
    registry_->shutdown();
    server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(1));
    server_->Wait();
  }
  /// A stub on a connection of its own; `small_window`: HTTP/2 flow control holds the server to
  /// 64 KiB ahead of what the client read (no window growth by bandwidth probes).
  std::unique_ptr<v1::Mps::Stub> stub(bool small_window = false) const {
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);  // a connection each
    args.SetMaxReceiveMessageSize(8 << 20);
    if (small_window) {
      args.SetInt(GRPC_ARG_HTTP2_BDP_PROBE, 0);
      args.SetInt(GRPC_ARG_HTTP2_STREAM_LOOKAHEAD_BYTES, 64 << 10);
    }
    return v1::Mps::NewStub(grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port_),
                                                      grpc::InsecureChannelCredentials(), args));
  }

  /// Follows until it has completed version `last` (or an error), logging every version.
  void follow(const FollowerSpec& spec, const std::atomic<std::uint64_t>& last, FollowerLog& log,
              std::atomic<int>& ready, const std::atomic<int>& edits) const {
    try {
      const auto s = stub(spec.stall_until_edits > 0);
      v1::StreamLevelsRequest request;
      request.set_id(id_);
      request.set_follow(true);
      request.set_accept_deltas(spec.accept_deltas);
      request.mutable_quantization()->set_lossless(spec.lossless);
      request.add_accepted_encodings(spec.encoding);
      request.set_positions_only(spec.positions_only);
      grpc::ClientContext context;
      context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(120));
      auto reader = s->StreamLevels(&context, request);
      wire::StreamAssembler assembler;
      v1::StreamLevelsResponse message;
      std::vector<PointSet> levels;
      bool first = true;
      bool stalled = false;
      while (reader->Read(&message)) {
        if (spec.stall_until_edits > 0 && !stalled) {
          stalled = true;
          ready.fetch_add(1);
          while (edits.load() < spec.stall_until_edits && last.load() > 1) {
            std::this_thread::sleep_for(std::chrono::milliseconds(5));
          }
        }
        if (message.has_header()) levels.clear();
        auto level = assembler.add(message);
        if (!level) continue;
        if (level->delta_base_version != 0) {
          ++log.delta_levels;
          log.bases.emplace_back(level->version, level->delta_base_version);
        } else if (!first) {
          ++log.whole_levels_after_first;
        }
        levels.push_back(std::move(level->points));
        if (int(levels.size()) == int(assembler.header().level_count())) {
          log.versions[assembler.version()] = levels;
          log.completed.store(assembler.version());
          if (first && spec.stall_until_edits == 0) ready.fetch_add(1);
          first = false;
          if (assembler.version() == last.load()) {
            context.TryCancel();
            break;
          }
        }
      }
      reader->Finish();
    } catch (const std::exception& e) {
      log.error = e.what();
      ready.fetch_add(1);
    }
  }

  std::unique_ptr<Registry> registry_;
  std::unique_ptr<MpsService> service_;
  std::unique_ptr<grpc::Server> server_;
  int port_ = 0;
  AnalysisOutcome outcome_;
  std::string id_;
};

TEST_F(DeltaStreams, FollowersUnderConcurrentEditsHoldEveryVersionExactly) {
  constexpr int kStallEdits = 6;  // the stalled follower reads on after this many edits
  constexpr std::size_t kStalled = 4;
  const std::vector<FollowerSpec> specs = {
      {"lossless draco", v1::LEVEL_ENCODING_DRACO, true},
      {"raw64", v1::LEVEL_ENCODING_RAW_FLOAT64, false},
      {"raw32", v1::LEVEL_ENCODING_RAW_FLOAT32, false},
      {"raw32 positions only", v1::LEVEL_ENCODING_RAW_FLOAT32, false, true},
      {"stalled lossless draco", v1::LEVEL_ENCODING_DRACO, true, false, true, kStallEdits},
      // Quantized Draco quantizes over each level's box: whole levels, deltas or not.
      {"quantized draco", v1::LEVEL_ENCODING_DRACO, false, false, true, 0, false},
      {"raw64 without deltas", v1::LEVEL_ENCODING_RAW_FLOAT64, false, false, false, 0, false},
  };
  constexpr int kEdits = 12;
  // Each edit below moves points, so each makes a version: the followers stop at 1 + kEdits (or
  // at the version an edit failed on).
  std::atomic<std::uint64_t> last{1 + kEdits};
  std::atomic<int> ready{0};
  std::atomic<int> edits{0};
  std::vector<FollowerLog> logs(specs.size());
  std::vector<std::thread> followers;
  for (std::size_t f = 0; f < specs.size(); ++f) {
    followers.emplace_back([&, f] { follow(specs[f], last, logs[f], ready, edits); });
  }
  const auto give_up = std::chrono::steady_clock::now() + std::chrono::seconds(120);
  while (ready.load() < int(specs.size()) && std::chrono::steady_clock::now() < give_up) {
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  EXPECT_EQ(ready.load(), int(specs.size())) << "followers not under way after 120 s";

  // Region edits of level 0 and of level 1, back to back, with a record of every version made.
  std::map<std::uint64_t, std::shared_ptr<const Model>> models;
  models[1] = outcome_.model;
  const auto editor = stub();
  for (int e = 0; e < kEdits; ++e) {
    const Snapshot current = registry_->snapshot(id_);
    const int level = e % 3 == 2 ? 1 : 0;
    const PointSet& points = current.model->level(level);
    v1::EditRequest request;
    request.set_id(id_);
    request.set_expected_version(current.version);
    v1::RegionEdit* region = request.mutable_region();
    region->set_level(std::uint32_t(level));
    Affine3x4 lift = identity_affine();
    lift.col(3) = 0.04 * points.normals[std::size_t(37 * e) % points.size()];
    wire::to_proto(lift, region->mutable_transform());
    wire::to_proto(points.positions[std::size_t(37 * e) % points.size()], region->mutable_center());
    region->set_radius(0.3);
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
    v1::EditResponse response;
    const grpc::Status status = editor->Edit(&context, request, &response);
    const bool made = status.ok() && response.version() == current.version + 1;
    EXPECT_TRUE(made) << status.error_message() << " (version " << response.version() << ")";
    if (!made) {
      last = current.version;
      break;
    }
    models[response.version()] = registry_->snapshot(id_).model;
    if (edits.fetch_add(1) + 1 == kStallEdits) {
      // Edits answer in milliseconds: let every follower catch up once (the stalled one across
      // the versions it skipped) before the union of all edits moves more than half of a level
      // (whole levels, no delta, then). Every follower, not only the stalled one: on a loaded
      // machine another could otherwise fall behind all the edits and get no delta at all.
      const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(120);
      const auto caught_up = [&] {
        for (const FollowerLog& log : logs) {
          if (log.completed.load() < response.version()) return false;
        }
        return true;
      };
      while (!caught_up() && std::chrono::steady_clock::now() < until) {
        std::this_thread::sleep_for(std::chrono::milliseconds(2));
      }
      EXPECT_TRUE(caught_up()) << "a follower did not reach version " << response.version();
    }
  }
  for (std::thread& t : followers) t.join();
  ASSERT_EQ(models.size(), std::size_t(1 + kEdits));
  // The edits answered before their finer levels were made (EditRequest in mps.proto): each
  // version the server made is, bit for bit, a full synthesis of what the version stores.
  for (const auto& [version, model] : models) {
    std::vector<PointSet> stored;
    for (int l = 0; l <= model->anchor_level(); ++l) stored.push_back(model->level(l));
    const Model full =
        Model::restored(model->hierarchy_ptr(), model->synthesis_options(), std::move(stored));
    for (int l = 0; l < model->level_count(); ++l) {
      EXPECT_TRUE(same_bits(model->level(l).positions, full.level(l).positions))
          << "version " << version << " level " << l;
      EXPECT_TRUE(same_bits(model->level(l).normals, full.level(l).normals))
          << "version " << version << " level " << l;
    }
  }

  const Model& final_model = *models.rbegin()->second;
  for (std::size_t f = 0; f < specs.size(); ++f) {
    const FollowerSpec& spec = specs[f];
    const FollowerLog& log = logs[f];
    SCOPED_TRACE(spec.name);
    ASSERT_TRUE(log.error.empty()) << log.error;
    ASSERT_FALSE(log.versions.empty());
    EXPECT_EQ(log.versions.rbegin()->first, models.rbegin()->first) << "did not reach the last";
    for (const auto& [version, levels] : log.versions) {
      ASSERT_TRUE(models.count(version)) << version;
      const Model& model = *models[version];
      ASSERT_EQ(int(levels.size()), model.level_count());
      for (int l = 0; l < model.level_count(); ++l) {
        const PointSet expected = as_received(model.level(l), spec.encoding, spec.positions_only);
        if (!spec.lossless && spec.encoding == v1::LEVEL_ENCODING_DRACO) {
          EXPECT_EQ(levels[std::size_t(l)].size(), expected.size());
          continue;  // quantized: not exact, and never a delta
        }
        EXPECT_TRUE(same_bits(levels[std::size_t(l)].positions, expected.positions))
            << "version " << version << " level " << l;
        EXPECT_TRUE(same_bits(levels[std::size_t(l)].normals, expected.normals))
            << "version " << version << " level " << l;
      }
    }
    if (spec.expect_deltas) {
      EXPECT_GT(log.delta_levels, 0u);
      // Every delta is against the version this follower completed before it.
      std::uint64_t previous = 0;
      for (const auto& [version, levels] : log.versions) {
        for (const auto& [v, base] : log.bases) {
          if (v == version) {
            EXPECT_EQ(base, previous) << "version " << version;
          }
        }
        previous = version;
      }
    } else {
      EXPECT_EQ(log.delta_levels, 0u);
    }
    // The last version held is a fresh lossless fetch's, bit for bit (lossless followers).
    if (spec.lossless || spec.encoding == v1::LEVEL_ENCODING_RAW_FLOAT64) {
      const auto& held = log.versions.rbegin()->second;
      for (int l = 0; l < final_model.level_count(); ++l) {
        EXPECT_TRUE(same_bits(held[std::size_t(l)].positions, final_model.level(l).positions));
      }
    }
  }
  // The stalled follower skipped versions, and its deltas spanned them.
  const FollowerLog& slow = logs[kStalled];
  EXPECT_LT(slow.versions.size(), models.size()) << "the stalled follower skipped nothing";
  bool spanned = false;
  for (const auto& [version, base] : slow.bases) spanned = spanned || version > base + 1;
  EXPECT_TRUE(spanned);

  // A fresh lossless stream of the final version against the lossless followers' last levels.
  const auto s = stub();
  v1::StreamLevelsRequest request;
  request.set_id(id_);
  request.mutable_quantization()->set_lossless(true);
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
  auto reader = s->StreamLevels(&context, request);
  wire::StreamAssembler assembler;
  v1::StreamLevelsResponse message;
  std::vector<PointSet> fresh;
  while (reader->Read(&message)) {
    if (auto level = assembler.add(message)) fresh.push_back(std::move(level->points));
  }
  ASSERT_TRUE(reader->Finish().ok());
  ASSERT_EQ(fresh.size(), logs[0].versions.rbegin()->second.size());
  for (std::size_t l = 0; l < fresh.size(); ++l) {
    EXPECT_TRUE(same_bits(fresh[l].positions, logs[0].versions.rbegin()->second[l].positions));
    EXPECT_TRUE(same_bits(fresh[l].normals, logs[0].versions.rbegin()->second[l].normals));
  }
}

/// Every level of a lossless stream of the current version of `id`.
std::vector<PointSet> fetch(v1::Mps::Stub& stub, const std::string& id, std::uint64_t* version) {
  v1::StreamLevelsRequest request;
  request.set_id(id);
  request.mutable_quantization()->set_lossless(true);
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
  auto reader = stub.StreamLevels(&context, request);
  wire::StreamAssembler assembler;
  v1::StreamLevelsResponse message;
  std::vector<PointSet> out;
  while (reader->Read(&message)) {
    if (auto level = assembler.add(message)) out.push_back(std::move(level->points));
  }
  EXPECT_TRUE(reader->Finish().ok());
  *version = assembler.version();
  return out;
}

// An Edit answers before its finer levels exist; a stream sent right after it gets exactly the
// new version's levels, those a synchronous edit (wait_for_levels) makes, and those of a full
// synthesis of the edited level.
TEST_F(DeltaStreams, AFetchRightAfterAnEditGetsExactlyTheNewVersionsLevels) {
  const auto s = stub();
  const Model& before = *outcome_.model;
  const PointSet& level0 = before.level(0);
  v1::EditRequest request;
  request.set_id(id_);
  request.set_expected_version(1);
  v1::RegionEdit* region = request.mutable_region();
  region->set_level(0);
  Affine3x4 lift = identity_affine();
  lift.col(3) = 0.05 * level0.normals[11];
  wire::to_proto(lift, region->mutable_transform());
  wire::to_proto(level0.positions[11], region->mutable_center());
  region->set_radius(0.3);
  v1::EditResponse response;
  {
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
    ASSERT_TRUE(s->Edit(&context, request, &response).ok());
  }
  EXPECT_EQ(response.version(), 2u);
  EXPECT_TRUE(response.levels_pending());
  std::uint64_t version = 0;
  const std::vector<PointSet> fetched = fetch(*s, id_, &version);
  EXPECT_EQ(version, 2u);

  // The same edit again from version 1, answered after every level (a revert to version 1
  // first: version 3 equals 1), and a full synthesis of the edited level 0.
  v1::RevertRequest revert;
  revert.set_id(id_);
  revert.set_to_version(1);
  v1::RevertResponse reverted;
  {
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
    ASSERT_TRUE(s->Revert(&context, revert, &reverted).ok());
  }
  request.set_expected_version(reverted.version());
  request.set_wait_for_levels(true);
  v1::EditResponse waited;
  {
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
    ASSERT_TRUE(s->Edit(&context, request, &waited).ok());
  }
  EXPECT_FALSE(waited.levels_pending());
  const std::shared_ptr<const Model> sync = registry_->snapshot(id_).model;
  for (int l = 0; l < sync->level_count(); ++l) EXPECT_TRUE(sync->level_ready(l)) << l;
  const Model full =
      Model::restored(before.hierarchy_ptr(), before.synthesis_options(), {fetched[0]});
  ASSERT_EQ(int(fetched.size()), before.level_count());
  for (int l = 0; l < before.level_count(); ++l) {
    SCOPED_TRACE("level " + std::to_string(l));
    EXPECT_TRUE(same_bits(fetched[std::size_t(l)].positions, sync->level(l).positions));
    EXPECT_TRUE(same_bits(fetched[std::size_t(l)].normals, sync->level(l).normals));
    EXPECT_TRUE(same_bits(fetched[std::size_t(l)].positions, full.level(l).positions));
    EXPECT_TRUE(same_bits(fetched[std::size_t(l)].normals, full.level(l).normals));
  }
  if (before.level_count() > 1) {
    EXPECT_FALSE(
        same_bits(fetched.back().positions, before.level(before.level_count() - 1).positions))
        << "the edit changed nothing of the finest level";
  }
}

/// The levels of one stream of the newest version (raw float64, lossless).
std::vector<PointSet> stream_once(v1::Mps::Stub& stub, const std::string& id,
                                  bool positions_only) {
  v1::StreamLevelsRequest request;
  request.set_id(id);
  request.add_accepted_encodings(v1::LEVEL_ENCODING_RAW_FLOAT64);
  request.set_positions_only(positions_only);
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
  auto reader = stub.StreamLevels(&context, request);
  wire::StreamAssembler assembler;
  v1::StreamLevelsResponse message;
  std::vector<PointSet> levels;
  while (reader->Read(&message)) {
    if (auto level = assembler.add(message)) levels.push_back(std::move(level->points));
  }
  const grpc::Status status = reader->Finish();
  EXPECT_TRUE(status.ok()) << status.error_message();
  return levels;
}

// Issue 28: the finest level's normals are made when a client first asks for them. A
// positions-only stream, of the analysed version and of an edited one, computes none (the
// process's count of lazily made normals stays put); a stream with normals then makes them.
TEST_F(DeltaStreams, PositionsOnlyStreamsComputeNoNormals) {
  const auto s = stub();
  const int finest = outcome_.model->level_count() - 1;
  const std::size_t before = Model::lazy_normals_made();
  ASSERT_FALSE(registry_->snapshot(id_).model->normals_ready(finest));
  std::vector<PointSet> levels = stream_once(*s, id_, true);
  ASSERT_EQ(int(levels.size()), finest + 1);
  EXPECT_TRUE(same_bits(levels.back().positions, *outcome_.model->positions_ptr(finest)));
  EXPECT_FALSE(levels.back().has_normals());

  // A region edit of level 0: its finer levels are made incrementally, the finest without
  // normals.
  const PointSet& coarse = outcome_.model->level(0);
  v1::EditRequest request;
  request.set_id(id_);
  request.set_expected_version(1);
  Affine3x4 lift = identity_affine();
  lift.col(3) = 0.04 * coarse.normals[5];
  wire::to_proto(lift, request.mutable_region()->mutable_transform());
  wire::to_proto(coarse.positions[5], request.mutable_region()->mutable_center());
  request.mutable_region()->set_radius(0.3);
  grpc::ClientContext context;
  v1::EditResponse response;
  ASSERT_TRUE(s->Edit(&context, request, &response).ok());
  ASSERT_EQ(response.version(), 2u);
  levels = stream_once(*s, id_, true);
  const std::shared_ptr<const Model> edited = registry_->snapshot(id_).model;
  ASSERT_EQ(int(levels.size()), finest + 1);
  EXPECT_TRUE(same_bits(levels.back().positions, *edited->positions_ptr(finest)));
  EXPECT_EQ(Model::lazy_normals_made(), before);
  EXPECT_FALSE(edited->normals_ready(finest));
  EXPECT_FALSE(outcome_.model->normals_ready(finest));

  // Asked for, they are made: the edited version's in full (its previous version made none).
  levels = stream_once(*s, id_, false);
  ASSERT_EQ(int(levels.size()), finest + 1);
  EXPECT_EQ(Model::lazy_normals_made(), before + edited->point_count(finest));
  EXPECT_TRUE(same_bits(levels.back().normals, edited->level(finest).normals));
}

}  // namespace
}  // namespace mps::server
