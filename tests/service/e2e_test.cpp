// End-to-end: a real mps-server on loopback, driven by the mps client binary.

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>

#include <grpcpp/grpcpp.h>

#include "grpc/health/v1/health.grpc.pb.h"
#include "harness.h"
#include "mps/editing.h"
#include "mps/hierarchy.h"
#include "mps/io.h"
#include "mps/mls.h"
#include "mps/point_set.h"
#include "mps/v1/mps.pb.h"
#include "mps/wire/codec.h"
#include "shapes.h"

namespace mps::test {
namespace {

namespace fs = std::filesystem;

// Bbox-normalized RMS between two point sets of equal size.
double normalized_rms(const PointSet& a, const PointSet& b, const PointSet& reference) {
  EXPECT_EQ(a.size(), b.size());
  if (a.size() != b.size()) return 1e9;
  return point_error(a.positions, b.positions, bounding_box(reference.positions).largest_side())
      .rms;
}

PointSet transformed(const PointSet& in, const Affine3x4& m) {
  PointSet out = in;
  for (Vec3& p : out.positions) p = m.leftCols<3>() * p + m.col(3);
  return out;
}

std::string join(const std::vector<double>& v) {
  std::string s;
  char buf[40];
  for (std::size_t i = 0; i < v.size(); ++i) {
    std::snprintf(buf, sizeof buf, "%s%.17g", i ? "," : "", v[i]);
    s += buf;
  }
  return s;
}

class ServiceE2E : public ::testing::Test {
 protected:
  void SetUp() override {
    const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
    dir_ = scratch_dir(info->name());
    server_ = std::make_unique<Server>(dir_);
    client_ = std::make_unique<Client>(*server_, dir_);
  }
  void TearDown() override {
    if (server_) {
      EXPECT_EQ(server_->stop(), 0) << "server did not stop cleanly";
    }
    fs::remove_all(dir_);
  }

  std::string path(const std::string& name) const { return (dir_ / name).string(); }

  // Generates a built-in model, uploads it, analyses it; returns the id.
  std::string prepare(const std::string& shape, std::size_t points, PointSet* model = nullptr,
                      int levels = 0) {
    const std::string file = path(shape + std::to_string(points) + ".ply");
    client_->ok({"generate", "--shape", shape, "--points", std::to_string(points), "--out", file});
    if (model) *model = read_point_set(file);
    const JsonValue up = client_->ok({"upload", file});
    const std::string id = up["id"].str();
    // The automatic depth down to a small coarsest level (4-5 levels on these sizes), or an
    // exact count.
    const JsonValue an =
        levels > 0 ? client_->ok({"analyze", id, "--levels", std::to_string(levels)})
                   : client_->ok({"analyze", id, "--coarsest", "300"});
    EXPECT_EQ(an["version"].integer(), 1);
    levels_ = static_cast<int>(an["levels"].size());
    return id;
  }

  PointSet fetch(const std::string& id, const std::vector<std::string>& options,
                 const std::string& name, JsonValue* json = nullptr) {
    std::vector<std::string> args = {"fetch", id, "--out", path(name)};
    args.insert(args.end(), options.begin(), options.end());
    const JsonValue j = client_->ok(args);
    if (json) *json = j;
    return read_point_set(path(name));
  }

  int levels_ = 0;  // levels of the last prepared hierarchy
  fs::path dir_;
  std::unique_ptr<Server> server_;
  std::unique_ptr<Client> client_;
};

TEST_F(ServiceE2E, HealthServiceAnswersServing) {
  const JsonValue health = client_->ok({"health"});
  EXPECT_TRUE(health["serving"].boolean());
}

TEST_F(ServiceE2E, HealthAnswersForMpsV1AndTurnsNotServingOnShutdown) {
  using grpc::health::v1::Health;
  using grpc::health::v1::HealthCheckRequest;
  using grpc::health::v1::HealthCheckResponse;
  auto channel = grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials());
  auto stub = Health::NewStub(channel);
  const auto deadline = [] { return std::chrono::system_clock::now() + std::chrono::seconds(20); };
  for (const std::string service : {"", "mps.v1.Mps"}) {
    grpc::ClientContext context;
    context.set_deadline(deadline());
    HealthCheckRequest request;
    request.set_service(service);
    HealthCheckResponse response;
    const grpc::Status status = stub->Check(&context, request, &response);
    ASSERT_TRUE(status.ok()) << "'" << service << "': " << status.error_message();
    EXPECT_EQ(response.status(), HealthCheckResponse::SERVING) << "'" << service << "'";
  }
  {
    grpc::ClientContext context;
    context.set_deadline(deadline());
    HealthCheckRequest request;
    request.set_service("mps.v1.NoSuchService");
    HealthCheckResponse response;
    EXPECT_EQ(stub->Check(&context, request, &response).error_code(),
              grpc::StatusCode::NOT_FOUND);
  }
  // A watcher of mps.v1.Mps sees SERVING, then NOT_SERVING once SIGTERM starts the drain.
  grpc::ClientContext context;
  context.set_deadline(deadline());
  HealthCheckRequest request;
  request.set_service("mps.v1.Mps");
  auto watch = stub->Watch(&context, request);
  HealthCheckResponse response;
  ASSERT_TRUE(watch->Read(&response));
  EXPECT_EQ(response.status(), HealthCheckResponse::SERVING);
  server_->process().signal(SIGTERM);
  ASSERT_TRUE(watch->Read(&response));
  EXPECT_EQ(response.status(), HealthCheckResponse::NOT_SERVING);
  context.TryCancel();
  watch->Finish();
  EXPECT_EQ(server_->stop(), 0) << "server did not stop cleanly";
  server_.reset();  // stopped: TearDown must not signal it again
}

// With --drain, a Check during the drain answers NOT_SERVING, and other calls are still served;
// a second SIGTERM ends the drain. The drain is long (10 minutes) and the test ends it, so that
// what it checks happens within the drain however slow the machine (a 2 s drain did not always
// cover the polls and the `mps list` process on a loaded one).
TEST_F(ServiceE2E, HealthChecksAnswerNotServingDuringTheDrain) {
  using grpc::health::v1::Health;
  using grpc::health::v1::HealthCheckRequest;
  using grpc::health::v1::HealthCheckResponse;
  server_.reset();
  server_ = std::make_unique<Server>(dir_, std::vector<std::string>{"--drain", "600"});
  client_ = std::make_unique<Client>(*server_, dir_);
  auto channel = grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials());
  auto stub = Health::NewStub(channel);
  server_->process().signal(SIGTERM);
  // The signal is handled on a thread of the server's: Check until it has been.
  HealthCheckResponse response;
  grpc::Status status;
  const auto give_up = std::chrono::steady_clock::now() + std::chrono::seconds(60);
  while (std::chrono::steady_clock::now() < give_up) {
    grpc::ClientContext context;
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
    HealthCheckRequest request;
    request.set_service("mps.v1.Mps");
    status = stub->Check(&context, request, &response);
    if (status.ok() && response.status() == HealthCheckResponse::NOT_SERVING) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(25));
  }
  ASSERT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(response.status(), HealthCheckResponse::NOT_SERVING);
  const Result listed = client_->run({"list"});  // still served during the drain
  EXPECT_EQ(listed.code, 0) << listed.err;
  // The second SIGTERM: the server stops now, not in 10 minutes.
  EXPECT_EQ(server_->stop(std::chrono::seconds(60)), 0) << "server did not stop cleanly";
  EXPECT_NE(server_->process().err().find("a second signal ends the drain"), std::string::npos)
      << server_->process().err();
  server_.reset();
}

TEST_F(ServiceE2E, RoundTripLosslessInBothModes) {
  PointSet input;
  const std::string id = prepare("bumps", 4000, &input);
  for (const std::string mode : {"points", "details"}) {
    JsonValue j;
    const PointSet finest = fetch(id, {"--mode", mode, "--lossless"}, mode + ".ply", &j);
    const double rms = normalized_rms(finest, input, input);
    std::printf("lossless %s mode: RMS %.3g (bbox-normalized), %lld bytes\n", mode.c_str(), rms,
                j["bytes"].integer());
    EXPECT_LE(rms, 1e-6) << mode;
    EXPECT_EQ(j["version"].integer(), 1);
  }
}

TEST_F(ServiceE2E, RoundTripQuantizedWithinTheBound) {
  PointSet input;
  const std::string id = prepare("blob", 4000, &input);
  const int bits = 12;
  // Points mode: each coordinate within half a quantization step of the level's largest side.
  const double step = 1.0 / ((1 << bits) - 1);
  const double points_bound = std::sqrt(3.0) * 0.5 * step + 1e-6;
  const PointSet finest = fetch(id, {"--mode", "points", "--bits", std::to_string(bits)}, "q.ply");
  const double rms = normalized_rms(finest, input, input);
  std::printf("%d-bit points mode: RMS %.3g, bound %.3g\n", bits, rms, points_bound);
  EXPECT_LE(rms, points_bound);
  // Details mode shares the same error budget (points mode's RMS, half a step) over its levels;
  // the analysis' own reconstruction error (<= 1e-6) comes on top.
  const PointSet synthesized =
      fetch(id, {"--mode", "details", "--bits", std::to_string(bits)}, "qd.ply");
  const double rms_details = normalized_rms(synthesized, input, input);
  std::printf("%d-bit details mode: RMS %.3g, points mode RMS %.3g, bound %.3g\n", bits,
              rms_details, rms, points_bound);
  EXPECT_LE(rms_details, points_bound);
}

TEST_F(ServiceE2E, DetailsModeMovesFewerBytesThanPointsMode) {
  const std::string id = prepare("blob", 8000);
  for (const std::string precision : {"--lossless", "--bits=14"}) {
    const JsonValue points = client_->ok(
        {"stream", id, "--out", path("p"), "--no-write", "--mode", "points", precision});
    const JsonValue details = client_->ok(
        {"stream", id, "--out", path("d"), "--no-write", "--mode", "details", precision});
    const long long pb = points["bytes"].integer();
    const long long db = details["bytes"].integer();
    std::printf("full stream %s, 8000 points: points mode %lld bytes, details mode %lld bytes "
                "(%.0f%%)\n",
                precision.c_str(), pb, db, 100.0 * double(db) / double(pb));
    RecordProperty("points_mode_bytes" + precision, std::to_string(pb));
    RecordProperty("details_mode_bytes" + precision, std::to_string(db));
    // Blob's points come in random order (no Draco prediction helps points mode): details mode is
    // below points mode lossless and quantized at equal error.
    EXPECT_LT(db, pb);
    EXPECT_EQ(points["levels"].size(), details["levels"].size());
  }
}

// The server pauses 3 s after it has sent level 0 (fault point stream.sent-level-0), before it
// synthesizes the finer levels: level 0 arrives before the finest is made on any machine (a fast
// server could otherwise make every level before a loaded client reads the first), unless the
// server holds level 0 back until the end.
TEST_F(ServiceE2E, LevelsArriveCoarseToFineAndTheCoarsestBeforeTheFinestIsSynthesized) {
  server_.reset();
  server_ = std::make_unique<Server>(dir_, std::vector<std::string>{}, "paused", false,
                                     std::vector<std::string>{
                                         "MPS_FAULT_POINTS=stream.sent-level-0=pause(3000)"});
  client_ = std::make_unique<Client>(*server_, dir_);
  const std::string id = prepare("bumps", 16000);
  // Band factors make the server synthesize every level live for this stream.
  ASSERT_GE(levels_, 3);
  std::vector<double> ones(std::size_t(levels_ - 1), 1.0);
  const JsonValue s = client_->ok(
      {"stream", id, "--out", path("s"), "--scale", join(ones), "--mode", "points"});
  const auto& levels = s["levels"];
  ASSERT_EQ(levels.size(), std::size_t(levels_));
  const std::size_t finest = levels.size() - 1;
  for (std::size_t i = 0; i < levels.size(); ++i) {
    EXPECT_EQ(levels[i]["level"].integer(), static_cast<long long>(i));
    if (i > 0) {
      EXPECT_GE(levels[i]["arrival_ms"].num(), levels[i - 1]["arrival_ms"].num());
    }
    EXPECT_TRUE(fs::exists(levels[i]["file"].str()));
  }
  // The server's clock starts after the request left the client, so the finest level's server
  // ready time is a lower bound of when it was synthesized on the client's clock.
  const double first = levels[0]["arrival_ms"].num();
  const double finest_ready = levels[finest]["server_ready_ms"].num();
  std::printf("time to first level %.2f ms; finest synthesized at >= %.2f ms (%.2f ms of "
              "synthesis); full stream %.1f ms\n",
              first, finest_ready, levels[finest]["server_synthesis_ms"].num(),
              s["seconds"].num() * 1000);
  EXPECT_GT(levels[finest]["server_synthesis_ms"].num(), 0);
  EXPECT_GE(finest_ready, 3000);  // after the pause
  EXPECT_LT(first, finest_ready);
}

TEST_F(ServiceE2E, RigidEditOfTheCoarsestLevelMovesTheFinestAndStaleVersionsAreRefused) {
  PointSet input;
  const std::string id = prepare("blob", 4000, &input);
  const double c = std::cos(0.6), s = std::sin(0.6);
  Affine3x4 m;
  m << c, -s, 0, 0.3,  //
      s, c, 0, -1.2,   //
      0, 0, 1, 0.5;
  std::vector<double> numbers;
  for (int r = 0; r < 3; ++r)
    for (int k = 0; k < 4; ++k) numbers.push_back(m(r, k));
  const JsonValue edit = client_->ok(
      {"deform", id, "--level", "0", "--transform", join(numbers), "--expect-version", "1"});
  EXPECT_EQ(edit["version"].integer(), 2);
  const PointSet finest = fetch(id, {"--lossless"}, "edited.ply");
  const double rms = normalized_rms(finest, transformed(input, m), input);
  std::printf("rigid edit of level 0: finest level RMS %.3g from the transformed input\n", rms);
  EXPECT_LE(rms, 1e-6);

  // A stale expected version is refused and changes nothing.
  const Result stale = client_->run(
      {"deform", id, "--level", "0", "--transform", join(numbers), "--expect-version", "1"});
  EXPECT_NE(stale.code, 0);
  EXPECT_NE(stale.err.find("ABORTED"), std::string::npos) << stale.err;
  EXPECT_NE(stale.err.find("current version is 2"), std::string::npos) << stale.err;
  EXPECT_EQ(client_->ok({"info", id})["version"].integer(), 2);
  const Result stale_scale = client_->run({"scale", id, "--factors", "1,2", "--expect-version", "1"});
  EXPECT_NE(stale_scale.code, 0);
  EXPECT_NE(stale_scale.err.find("ABORTED"), std::string::npos);
}

TEST_F(ServiceE2E, RenderDrawsLevelsOfAHierarchyAndLocalFiles) {
  const std::string id = prepare("blob", 4000);
  ASSERT_GE(levels_, 2);
  const std::string strip = path("strip.png");
  const JsonValue j = client_->ok({"render", id, "--level", "0," + std::to_string(levels_ - 1),
                                   "--width", "96", "--height", "80", "--out", strip});
  EXPECT_EQ(j["width"].integer(), 2 * 96);
  EXPECT_EQ(j["height"].integer(), 80);
  EXPECT_EQ(j["version"].integer(), 1);
  EXPECT_GT(j["covered_pixels"].integer(), 2 * 96 * 80 / 10);
  const std::string png = slurp(strip);
  ASSERT_GT(png.size(), 8u);
  EXPECT_EQ(png.substr(1, 3), "PNG");
  // A local file: no server needed, the same picture as its level from the server.
  const std::string file = path("coarse.ply");
  client_->ok({"fetch", id, "--level", "0", "--out", file});
  const JsonValue local = client_->ok({"render", file, "--out", path("local.png")});
  EXPECT_TRUE(local["local"].boolean());
  EXPECT_GT(local["covered_pixels"].integer(), 0);
  // Errors: a version not held, a level out of range, a wrong extension.
  for (const auto& args : std::vector<std::vector<std::string>>{
           {"render", id, "--version", "7", "--out", path("x.png")},
           {"render", id, "--level", "99", "--out", path("x.png")},
           {"render", id, "--out", path("x.jpg")}}) {
    const Result r = client_->run(args);
    EXPECT_NE(r.code, 0) << args[2];
    EXPECT_FALSE(fs::exists(path("x.png")));
  }
}

// Issue 26: `generate --colors` makes a coloured built-in model, and `render` of its hierarchy
// draws its colours (the server sends them), `--shaded` the clay of before.
TEST_F(ServiceE2E, RenderDrawsTheColoursOfAColouredHierarchy) {
  const std::string file = path("rgb.ply");
  client_->ok({"generate", "--shape", "bumps", "--points", "3000", "--colors", "--out", file});
  const PointSet model = read_point_set(file);
  ASSERT_EQ(model.attributes.size(), 1u);
  EXPECT_EQ(model.attributes[0].name, "color");
  const std::string id = client_->ok({"upload", file})["id"].str();
  client_->ok({"analyze", id, "--levels", "3"});
  const std::vector<std::string> size = {"--width", "96", "--height", "96"};
  const auto render = [&](std::vector<std::string> args) {
    args.insert(args.end(), size.begin(), size.end());
    client_->ok(args);
  };
  render({"render", id, "--out", path("remote.png")});
  render({"render", id, "--out", path("remote-clay.png"), "--shaded"});
  render({"render", file, "--out", path("local-clay.png"), "--shaded"});
  PointSet plain = model;
  plain.attributes.clear();
  write_ply(path("plain.ply"), plain);
  render({"render", path("plain.ply"), "--out", path("plain.png")});
  // Byte comparisons of the PNGs (EXPECT_TRUE: a failure would print them otherwise).
  EXPECT_TRUE(slurp(path("remote.png")) != slurp(path("remote-clay.png")));
  EXPECT_TRUE(slurp(path("local-clay.png")) == slurp(path("plain.png")));
}

TEST_F(ServiceE2E, ColouredUploadKeepsItsAttributesAndInfoListsThem) {
  PointSet model = test::bumpy_sphere(3000, 0.05, 6);
  test::add_test_attributes(model);
  const std::string file = path("coloured.ply");
  write_ply(file, model);
  const std::string id = client_->ok({"upload", file})["id"].str();
  client_->ok({"analyze", id, "--levels", "3"});
  const JsonValue info = client_->ok({"info", id});
  ASSERT_EQ(info["attributes"].size(), 2u);
  EXPECT_EQ(info["attributes"][std::size_t(0)]["name"].str(), "color");
  EXPECT_EQ(info["attributes"][std::size_t(0)]["type"].str(), "uint8");
  EXPECT_EQ(info["attributes"][std::size_t(0)]["components"].integer(), 3);
  EXPECT_EQ(info["attributes"][std::size_t(1)]["name"].str(), "intensity");
  EXPECT_EQ(info["attributes"][std::size_t(1)]["type"].str(), "float32");
  // A Draco file with a COLOR attribute too (mps upload sends it as PLY).
  const std::string drc = path("coloured.drc");
  write_draco(drc, model);
  const std::string from_drc = client_->ok({"upload", drc})["id"].str();
  const JsonValue drc_info = client_->ok({"info", from_drc});
  ASSERT_EQ(drc_info["attributes"].size(), 2u);
  EXPECT_EQ(drc_info["attributes"][std::size_t(0)]["name"].str(), "color");
  EXPECT_EQ(drc_info["attributes"][std::size_t(1)]["name"].str(), "generic0");
  // A hierarchy without attributes lists none.
  const std::string plain = prepare("bumps", 2000, nullptr, 3);
  EXPECT_FALSE(client_->ok({"info", plain}).has("attributes"));
}

// Issue 26, attribute edits: `mps set-attribute` over a box, then for listed indices (negative
// values too), changes exactly those values as new versions; a value the channel cannot hold is
// refused; `mps revert` gives the colours back bit for bit.
TEST_F(ServiceE2E, SetAttributeChangesTheNamedValuesAndRevertGivesThemBack) {
  PointSet model = test::bumpy_sphere(3000, 0.05, 6);
  test::add_test_attributes(model);
  const std::string file = path("coloured.ply");
  write_ply(file, model);
  const std::string id = client_->ok({"upload", file})["id"].str();
  client_->ok({"analyze", id, "--levels", "3"});
  const PointSet before = fetch(id, {"--attributes", "all", "--lossless"}, "before.ply");
  const JsonValue red =
      client_->ok({"set-attribute", id, "color", "255,0,0", "--box", "0,-2,-2,2,2,2"});
  EXPECT_EQ(red["version"].integer(), 2);
  EXPECT_GT(red["points_changed"].integer(), 0);
  const JsonValue dim = client_->ok(
      {"set-attribute", id, "intensity", "-1.5,0.25", "--indices", "3,7", "--level", "2"});
  EXPECT_EQ(dim["version"].integer(), 3);
  const PointSet after = fetch(id, {"--attributes", "all", "--lossless"}, "after.ply");
  ASSERT_EQ(after.size(), before.size());
  EXPECT_EQ(after.positions, before.positions);
  for (std::size_t i = 0; i < before.size(); ++i) {
    const bool inside = before.positions[i].x() >= 0;
    for (std::size_t c = 0; c < 3; ++c) {
      const double want = inside ? (c == 0 ? 255 : 0) : before.attributes[0].values[3 * i + c];
      ASSERT_EQ(after.attributes[0].values[3 * i + c], want) << i;
    }
    const double intensity = i == 3 ? -1.5 : i == 7 ? 0.25 : before.attributes[1].values[i];
    ASSERT_EQ(after.attributes[1].values[i], intensity) << i;
  }
  const Result refused =
      client_->run({"set-attribute", id, "color", "300,0,0", "--indices", "1"});
  EXPECT_NE(refused.code, 0);
  EXPECT_NE(refused.err.find("INVALID_ARGUMENT"), std::string::npos) << refused.err;
  client_->ok({"revert", id, "--to-version", "1"});
  const PointSet back = fetch(id, {"--attributes", "all", "--lossless"}, "back.ply");
  EXPECT_EQ(back.attributes[0].values, before.attributes[0].values);
  EXPECT_EQ(back.attributes[1].values, before.attributes[1].values);
}

// Issue 26, streams: --attributes carries colour (Draco COLOR, 8-bit exact) and the float
// intensity (GENERIC, exact, or quantized at --attribute-bits) in every level; the PLY and DRC
// files written carry them, colour as uchar red green blue. The finest level is the input's.
TEST_F(ServiceE2E, ColoursComeBackExactAtTheFinestLevelLosslessAndQuantized) {
  PointSet model = test::bumpy_sphere(3000, 0.05, 6);
  test::add_test_attributes(model);
  const std::string file = path("coloured.ply");
  write_ply(file, model);
  const std::string id = client_->ok({"upload", file})["id"].str();
  client_->ok({"analyze", id, "--levels", "3"});
  const PointAttribute& colour = model.attributes[0];
  const PointAttribute& intensity = model.attributes[1];
  for (const std::string out : {"lossless.ply", "lossless.drc", "quantized.ply", "quantized.drc"}) {
    std::vector<std::string> options = {"--attributes", "all"};
    if (out.rfind("lossless", 0) == 0) options.push_back("--lossless");
    const PointSet back = fetch(id, options, out);
    ASSERT_EQ(back.size(), model.size()) << out;
    ASSERT_EQ(back.attributes.size(), 2u) << out;
    EXPECT_EQ(back.attributes[0].type, AttributeType::kUint8) << out;
    EXPECT_EQ(back.attributes[0].values, colour.values) << out;  // bit for bit
    EXPECT_EQ(back.attributes[1].values, intensity.values) << out;  // float32 exact
    EXPECT_TRUE(back.has_normals()) << out;
  }
  std::ifstream ply(path("quantized.ply"), std::ios::binary);
  std::string head(600, '\0');
  ply.read(head.data(), std::streamsize(head.size()));
  EXPECT_NE(head.find("property uchar red"), std::string::npos);
  // 8 bits of the intensity's range: within half a step; colour still exact.
  const PointSet eight = fetch(id, {"--attributes", "all", "--attribute-bits", "8"}, "eight.ply");
  ASSERT_EQ(eight.attributes.size(), 2u);
  EXPECT_EQ(eight.attributes[0].values, colour.values);
  const auto [lo, hi] = std::minmax_element(intensity.values.begin(), intensity.values.end());
  double worst = 0;
  for (std::size_t i = 0; i < intensity.values.size(); ++i) {
    worst = std::max(worst, std::abs(eight.attributes[1].values[i] - intensity.values[i]));
  }
  EXPECT_LE(worst, 0.5 * (*hi - *lo) / 255 * 1.01);
  EXPECT_GT(worst, 0);  // quantized indeed
  // A stream of colours alone: every level has colour, no normals, no intensity.
  const JsonValue j = client_->ok(
      {"stream", id, "--out", path("colours"), "--attributes", "positions,colors"});
  ASSERT_EQ(j["levels"].size(), 3u);
  for (int l = 0; l < 3; ++l) {
    const PointSet level = read_point_set(path("colours/level_" + std::to_string(l) + ".ply"));
    EXPECT_FALSE(level.has_normals());
    ASSERT_EQ(level.attributes.size(), 1u);
    EXPECT_EQ(level.attributes[0].name, "color");
    if (l == 2) {
      EXPECT_EQ(level.attributes[0].values, colour.values);
    }
  }
  // What the hierarchy lacks, and raw encodings, are refused with the reason.
  const Result unknown = client_->run({"fetch", id, "--out", path("x.ply"), "--attributes",
                                       "positions,albedo"});
  EXPECT_NE(unknown.code, 0);
  EXPECT_NE(unknown.err.find("albedo"), std::string::npos) << unknown.err;
  EXPECT_NE(unknown.err.find("INVALID_ARGUMENT"), std::string::npos) << unknown.err;
  const Result raw = client_->run({"fetch", id, "--out", path("x.ply"), "--attributes",
                                   "positions,colors", "--encoding", "raw64", "--lossless"});
  EXPECT_NE(raw.code, 0);
  EXPECT_NE(raw.err.find("LEVEL_ENCODING_DRACO"), std::string::npos) << raw.err;
  // Without a selection the levels carry no attributes (the streams of before).
  EXPECT_TRUE(fetch(id, {}, "plain.ply").attributes.empty());
  // Details mode: the base level's channels, then each detail level's residuals; the client's
  // synthesis rebuilds every level's values bit for bit, lossless and quantized.
  for (const bool lossless : {true, false}) {
    std::vector<std::string> args = {"stream", id, "--out", path(lossless ? "dl" : "dq"),
                                     "--mode", "details", "--attributes", "all"};
    if (lossless) args.push_back("--lossless");
    const JsonValue d = client_->ok(args);
    ASSERT_EQ(d["levels"].size(), 3u);
    EXPECT_EQ(d["levels"][std::size_t(2)]["encoding"].str(), "details");
    const std::vector<std::string> levels = {"level_0.ply", "level_1.ply", "level_2.ply"};
    for (int l = 0; l < 3; ++l) {
      const PointSet got = read_point_set(path((lossless ? "dl/" : "dq/") + levels[l]));
      const PointSet want = read_point_set(path("colours/" + levels[l]));
      ASSERT_EQ(got.attributes.size(), 2u) << l;
      EXPECT_EQ(got.attributes[0].values, want.attributes[0].values) << l << lossless;
      if (l == 2) {
        EXPECT_EQ(got.attributes[1].values, intensity.values) << lossless;
      }
    }
  }
  // Grouped details are fitted to the client's levels: no residuals of stored ones there.
  const Result grouped = client_->run({"stream", id, "--out", path("g"), "--mode", "details",
                                       "--any-order", "--attributes", "all"});
  EXPECT_NE(grouped.code, 0);
  EXPECT_NE(grouped.err.find("grouped"), std::string::npos) << grouped.err;
}

TEST_F(ServiceE2E, AnEditThatMovesNothingAnswersTheSameVersion) {
  const std::string id = prepare("bumps", 3000, nullptr, 3);
  const JsonValue same = client_->ok(
      {"deform", id, "--level", "0", "--transform", "1,0,0,0,0,1,0,0,0,0,1,0", "--expect-version",
       "1"});
  EXPECT_EQ(same["version"].integer(), 1);
  EXPECT_EQ(same["points_moved"].integer(), 0);
  // A region around no point moves nothing either.
  const JsonValue far = client_->ok({"deform", id, "--level", "0", "--transform",
                                     "1,0,0,0,0,1,0,0,0,0,1,0.5", "--center", "40,40,40",
                                     "--radius", "1"});
  EXPECT_EQ(far["version"].integer(), 1);
  EXPECT_EQ(far["points_moved"].integer(), 0);
  // The CLI's JSON carries every outcome of the wire's OutcomeCounts (MPS_DETAIL_OUTCOMES).
  const JsonValue info = client_->ok({"info", id});
  EXPECT_EQ(info["version"].integer(), 1);
  const auto& outcomes = info["outcomes"].obj();
  EXPECT_EQ(int(outcomes.size()), v1::OutcomeCounts::descriptor()->field_count());
  for (int f = 0; f < v1::OutcomeCounts::descriptor()->field_count(); ++f) {
    EXPECT_EQ(outcomes.count(v1::OutcomeCounts::descriptor()->field(f)->name()), 1u);
  }
  const JsonValue moved = client_->ok(
      {"deform", id, "--level", "0", "--transform", "1,0,0,0,0,1,0,0,0,0,1,0.5"});
  EXPECT_EQ(moved["version"].integer(), 2);
  EXPECT_GT(moved["points_moved"].integer(), 0);
}

TEST_F(ServiceE2E, StreamJsonCarriesWallClockAndCanLeaveNormalsOut) {
  const std::string id = prepare("blob", 3000, nullptr, 3);
  const auto now_ms = [] {
    return std::chrono::duration_cast<std::chrono::milliseconds>(
               std::chrono::system_clock::now().time_since_epoch())
        .count();
  };
  const long long before = now_ms();
  const JsonValue full = client_->ok({"stream", id, "--out", path("full")});
  const JsonValue bare =
      client_->ok({"stream", id, "--out", path("bare"), "--attributes", "positions"});
  const long long after = now_ms();
  ASSERT_EQ(full["levels"].size(), std::size_t(levels_));
  ASSERT_EQ(bare["levels"].size(), std::size_t(levels_));
  long long previous = before;
  for (const JsonValue* j : {&full, &bare}) {
    for (std::size_t l = 0; l < j->operator[]("levels").size(); ++l) {
      const long long at = (*j)["levels"][l]["received_unix_ms"].integer();
      EXPECT_GE(at, previous);  // in order, within the two commands' run
      EXPECT_LE(at, after);
      previous = at;
    }
  }
  for (int l = 0; l < levels_; ++l) {
    const std::string name = "level_" + std::to_string(l) + ".ply";
    const PointSet with = read_point_set(path("full/" + name));
    const PointSet without = read_point_set(path("bare/" + name));
    EXPECT_TRUE(with.has_normals());
    EXPECT_FALSE(without.has_normals());
    EXPECT_LT(bare["levels"][l]["bytes"].integer(), full["levels"][l]["bytes"].integer());
  }
  const Result details =
      client_->run({"stream", id, "--out", path("d"), "--mode", "details", "--attributes",
                    "positions"});
  EXPECT_NE(details.code, 0);
  EXPECT_NE(client_->run({"stream", id, "--out", path("d"), "--attributes", "normals"}).code, 0);
}

// Band scaling over the wire above a deformed level 1 (issue 15 section 0): a `stream --scale` in
// both modes and a committed `scale`, against Model::with_band_factors on the same hierarchy
// analysed here, and the zeroed band on the MLS surface of the received level below it. The
// comparison with the Model alone would miss a band index that both sides count the same wrong
// way; the surface check does not depend on the core's bookkeeping.
TEST_F(ServiceE2E, BandScalingAboveADeformedLevelMatchesTheModelAndZeroesTheBand) {
  PointSet input;
  const int depth = 4;  // fixed: the zeroed band and one finer band above the anchor
  const std::string id = prepare("bumps", 8000, &input, depth);
  ASSERT_EQ(levels_, depth);
  // The server's analysis, with the options prepare() sends (thread counts do not matter), of what
  // it received: `upload` sends the file as lossless float32 Draco.
  wire::PointEncoding float32;
  float32.precision = wire::Precision::kFloat32;
  const PointSet uploaded = wire::decode_points(wire::encode_points(input, float32));
  AnalysisOptions options;
  options.levels = depth;
  options.min_level_points = 100;
  const auto hierarchy = std::make_shared<const Hierarchy>(analyze(uploaded, options).hierarchy);
  ASSERT_EQ(hierarchy->level_count(), depth);
  const Model original(hierarchy);
  const Scalar unit = bounding_box(input.positions).largest_side();
  const auto read_levels = [&](const JsonValue& stream) {
    std::vector<PointSet> out;
    for (std::size_t i = 0; i < stream["levels"].size(); ++i) {
      EXPECT_EQ(stream["levels"][i]["level"].integer(), static_cast<long long>(i));
      out.push_back(read_point_set(stream["levels"][i]["file"].str()));
    }
    return out;
  };
  const auto expect_levels = [&](const std::vector<PointSet>& got, const Model& expected,
                                 const std::string& what) {
    ASSERT_EQ(static_cast<int>(got.size()), expected.level_count()) << what;
    for (int l = 0; l < expected.level_count(); ++l) {
      const PointSet& want = expected.level(l);
      ASSERT_EQ(got[std::size_t(l)].size(), want.size()) << what << " level " << l;
      EXPECT_LE(point_error(got[std::size_t(l)].positions, want.positions, unit).max, 1e-12)
          << what << " level " << l;
    }
  };
  expect_levels(read_levels(client_->ok({"stream", id, "--out", path("v1"), "--lossless"})),
                original, "version 1");

  // Version 2: a region of level 1 twisted, pushed and stretched.
  const int anchor = 1;
  const double c = std::cos(0.4), s = std::sin(0.4);
  Affine3x4 m;
  m << 1.1 * c, -1.1 * s, 0, 0.15,  //
      1.1 * s, 1.1 * c, 0, 0,       //
      0, 0, 1.1, 0.1;
  std::vector<double> numbers;
  for (int r = 0; r < 3; ++r)
    for (int k = 0; k < 4; ++k) numbers.push_back(m(r, k));
  const Vec3 center(0.6, 0.3, 0.7);
  const double radius = 0.9;
  const JsonValue edit = client_->ok({"deform", id, "--level", std::to_string(anchor),
                                      "--transform", join(numbers), "--center",
                                      join({center.x(), center.y(), center.z()}), "--radius",
                                      join({radius}), "--expect-version", "1"});
  ASSERT_EQ(edit["version"].integer(), 2);
  PointSet edited = original.level(anchor);
  EXPECT_EQ(transform_region(edited, m, center, radius, hierarchy->normal_k),
            static_cast<std::size_t>(edit["points_moved"].integer()));
  const Model deformed = original.deformed(anchor, edited);

  std::vector<double> factors(std::size_t(depth - 1), 1);
  factors[std::size_t(anchor)] = 0;  // {1, 0, 1}: the band that builds level 2
  const Model expected = deformed.with_band_factors({factors.begin(), factors.end()});

  // Live factors on version 2, levels sent as points (synthesized by the server level by level)
  // and as details (synthesized by the client).
  for (const std::string mode : {"points", "details"}) {
    const JsonValue live = client_->ok({"stream", id, "--out", path("live-" + mode), "--scale",
                                        join(factors), "--mode", mode, "--lossless"});
    expect_levels(read_levels(live), expected, "stream --scale, " + mode + " mode");
  }
  // Committed factors: version 3, a plain stream.
  const JsonValue scale =
      client_->ok({"scale", id, "--factors", join(factors), "--expect-version", "2"});
  ASSERT_EQ(scale["version"].integer(), 3);
  const std::vector<PointSet> committed =
      read_levels(client_->ok({"stream", id, "--out", path("v3"), "--lossless"}));
  expect_levels(committed, expected, "committed scale");

  // The zeroed band lies on S of the deformed level below it, as received (Eq. 15 stops at
  // |n^T(q - a)| <= 1e-8 h).
  ASSERT_EQ(committed.size(), std::size_t(depth));
  ASSERT_TRUE(committed[std::size_t(anchor)].has_normals());
  const MlsSurface below(committed[std::size_t(anchor)], hierarchy->mls);
  Scalar worst = 0;
  for (const Vec3& p : committed[std::size_t(anchor + 1)].positions) {
    const LocalFrame f = below.frame(p);
    worst = std::max(worst, std::abs(f.implicit) / f.h);
  }
  EXPECT_LT(worst, 1e-8);
  // And it removed a band that is there: the received level moved off the unscaled one.
  EXPECT_GT(point_error(committed[std::size_t(anchor + 1)].positions,
                        deformed.level(anchor + 1).positions, unit)
                .rms,
            1e-4);
}

TEST_F(ServiceE2E, FollowedStreamStaysOnEachVersionAndReceivesTheNext) {
  PointSet input;
  const std::string id = prepare("bumps", 4000, &input);
  const PointSet v1 = fetch(id, {"--lossless"}, "v1.ply");
  auto follower = client_->start(
      {"stream", id, "--out", path("f"), "--follow", "--versions", "2", "--lossless"});
  // Wait for the follower's first version to be complete before editing.
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
  const std::string last = "level_" + std::to_string(levels_ - 1) + ".ply";
  while (!fs::exists(path("f/v1_" + last)) && std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  ASSERT_TRUE(fs::exists(path("f/v1_" + last))) << follower->err();
  client_->ok({"deform", id, "--level", "0", "--transform", "1,0,0,2,0,1,0,0,0,0,1,0"});
  ASSERT_EQ(follower->wait(), 0) << follower->err();
  const JsonValue j = JsonValue::parse(follower->out());
  ASSERT_EQ(j["versions"].size(), 2u);
  EXPECT_EQ(j["versions"][0].integer(), 1);
  EXPECT_EQ(j["versions"][1].integer(), 2);
  const PointSet first = read_point_set(path("f/v1_" + last));
  const PointSet second = read_point_set(path("f/v2_" + last));
  EXPECT_EQ(point_error(first.positions, v1.positions).max, 0);
  Affine3x4 shift = identity_affine();
  shift(0, 3) = 2;
  EXPECT_LE(normalized_rms(second, transformed(v1, shift), input), 1e-6);
}

// Issue 16: `stream --follow` takes deltas (the changed points) with --lossless and writes whole
// levels as before; under edits landing back to back, the last version it writes is a fresh
// lossless fetch's, bit for bit, and its deltas are against the version it held.
TEST_F(ServiceE2E, FollowerAppliesDeltasAndEndsOnAFreshFetchBitForBit) {
  const std::string id = prepare("bumps", 6000);
  const std::string finest = std::to_string(levels_ - 1);
  const PointSet level0 = fetch(id, {"--lossless", "--level", "0"}, "level0.ply");
  constexpr int kEdits = 6;
  auto follower = client_->start({"stream", id, "--out", path("f"), "--follow", "--lossless",
                                  "--until-version", std::to_string(1 + kEdits)});
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
  while (!fs::exists(path("f/v1_level_" + finest + ".ply")) &&
         std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  ASSERT_TRUE(fs::exists(path("f/v1_level_" + finest + ".ply"))) << follower->err();
  for (int e = 0; e < kEdits; ++e) {
    const Vec3 c = level0.positions[std::size_t(41 * e) % level0.size()];
    client_->ok({"deform", id, "--level", e % 2 == 0 ? "0" : "1", "--transform",
                 "1,0,0,0,0,1,0,0,0,0,1,0.03", "--center", join({c.x(), c.y(), c.z()}),
                 "--radius", "0.3", "--expect-version", std::to_string(1 + e)});
  }
  ASSERT_EQ(follower->wait(), 0) << follower->err();
  const JsonValue j = JsonValue::parse(follower->out());
  std::size_t deltas = 0;
  long long previous = 0, held = 0;
  for (const JsonValue& level : j["levels"].arr()) {
    const long long version = level["version"].integer();
    if (version != held) {
      previous = held;
      held = version;
    }
    const long long base = level["delta_base_version"].integer();
    if (base != 0) {
      ++deltas;
      EXPECT_EQ(base, previous) << "a delta against a version the follower did not hold";
      EXPECT_LE(level["delta_points"].integer() * 2, level["points"].integer());
      EXPECT_LT(level["bytes"].integer(), level["points"].integer() * 48 / 2);
    }
  }
  EXPECT_GT(deltas, 0u);
  EXPECT_EQ(held, 1 + kEdits);
  for (int l = 0; l < levels_; ++l) {
    const std::string name = "level_" + std::to_string(l) + ".ply";
    EXPECT_EQ(slurp(path("f/v" + std::to_string(held) + "_" + name)),
              (fetch(id, {"--lossless", "--level", std::to_string(l)}, "fresh_" + name),
               slurp(path("fresh_" + name))))
        << "level " << l;
  }
}

TEST_F(ServiceE2E, SixteenClientsStreamWhileAnotherEdits) {
  PointSet input;
  const std::string id = prepare("blob", 3000, &input, 3);
  std::vector<PointSet> reference;  // version 1's levels
  for (int l = 0; l < levels_; ++l) {
    reference.push_back(fetch(id, {"--lossless", "--level", std::to_string(l)},
                              "ref" + std::to_string(l) + ".ply"));
  }
  std::vector<std::unique_ptr<Child>> streams;
  for (int i = 0; i < 16; ++i) {
    streams.push_back(client_->start(
        {"stream", id, "--out", path(std::string("c") + std::to_string(i)), "--lossless"}));
  }
  // Each edit translates level 0 by +0.5 in x: version v is version 1 shifted by 0.5 (v - 1).
  for (int e = 0; e < 3; ++e) {
    client_->ok({"deform", id, "--level", "0", "--transform", "1,0,0,0.5,0,1,0,0,0,0,1,0"});
  }
  for (int i = 0; i < 16; ++i) {
    ASSERT_EQ(streams[i]->wait(), 0) << streams[i]->err();
    const JsonValue j = JsonValue::parse(streams[i]->out());
    ASSERT_EQ(j["levels"].size(), std::size_t(levels_));
    const long long version = j["levels"][0]["version"].integer();
    for (const auto& level : j["levels"].arr()) {
      EXPECT_EQ(level["version"].integer(), version) << "a stream mixed versions";
      // Not torn: the whole level is one version's level.
      Affine3x4 shift = identity_affine();
      shift(0, 3) = 0.5 * double(version - 1);
      const PointSet got = read_point_set(level["file"].str());
      const int l = static_cast<int>(level["level"].integer());
      EXPECT_LE(normalized_rms(got, transformed(reference[l], shift), input), 1e-6)
          << "client " << i << " level " << l << " version " << version;
    }
  }
  EXPECT_EQ(client_->ok({"info", id})["version"].integer(), 4);
}

// The depth a client asks for, end to end: `--levels N` exactly, `--coarsest POINTS` at most, and
// a depth the shape cannot have, or both at once, refused with the reason in one line.
TEST_F(ServiceE2E, RequestedDepthIsHonouredOrRefusedWithTheReason) {
  const std::string file = path("depth.ply");
  client_->ok({"generate", "--shape", "bumps", "--points", "12000", "--out", file});
  const std::string id = client_->ok({"upload", file})["id"].str();
  const JsonValue three = client_->ok({"analyze", id, "--levels", "3"});
  EXPECT_EQ(three["levels"].size(), 3u);
  EXPECT_NE(three["depth"].str().find("as requested"), std::string::npos) << three["depth"].str();
  const JsonValue small = client_->ok({"analyze", id, "--coarsest", "400"});
  ASSERT_GE(small["levels"].size(), 3u);
  EXPECT_LE(small["levels"][0]["points"].integer(), 400);
  EXPECT_GT(small["levels"][1]["points"].integer(), 400);
  const JsonValue automatic = client_->ok({"analyze", id});
  EXPECT_LE(automatic["levels"][0]["points"].integer(), 2000);
  for (const auto& [args, words] :
       std::vector<std::pair<std::vector<std::string>, std::string>>{
           {{"analyze", id, "--levels", "12"}, "fewer than the minimum"},
           {{"analyze", id, "--levels", "3", "--coarsest", "400"}, "not both"},
           {{"analyze", id, "--levels", "40"}, "levels must be in"}}) {
    const Result r = client_->run(args);
    EXPECT_NE(r.code, 0) << args[3];
    EXPECT_NE(r.err.find("INVALID_ARGUMENT"), std::string::npos) << r.err;
    EXPECT_NE(r.err.find(words), std::string::npos) << r.err;
  }
  // The refused requests left the last analysis in place.
  EXPECT_EQ(client_->ok({"info", id})["levels"].size(), automatic["levels"].size());
}

/// A tiled analysis (--tile-points): one hierarchy, streamed losslessly back to the input, whose
/// info lists each tile with its points per level and the server that analysed it.
TEST_F(ServiceE2E, TiledAnalysisListsItsTilesAndStreamsTheInputBack) {
  PointSet input;
  const std::string file = path("tiled.ply");
  client_->ok({"generate", "--shape", "bumps", "--points", "12000", "--out", file});
  input = read_point_set(file);
  const std::string id = client_->ok({"upload", file})["id"].str();
  const JsonValue an = client_->ok({"analyze", id, "--tile-points", "2000", "--coarsest", "300"});
  const JsonValue& tiles = an["tiles"];
  ASSERT_GT(tiles.size(), 4u);
  const std::size_t levels = an["levels"].size();
  std::vector<long long> per_level(levels, 0);
  for (const JsonValue& t : tiles.arr()) {
    EXPECT_EQ(t["analysed_by"].str(), server_->address());
    ASSERT_EQ(t["points"].size(), levels);
    for (std::size_t l = 0; l < levels; ++l) per_level[l] += t["points"][l].integer();
  }
  for (std::size_t l = 0; l < levels; ++l) {
    EXPECT_EQ(per_level[l], an["levels"][l]["points"].integer()) << "level " << l;
  }
  EXPECT_EQ(per_level.back(), an["input_points"].integer());
  EXPECT_EQ(per_level.back(), (long long)input.size());
  // The coarsest level is one tile, the root.
  long long roots = 0;
  for (const JsonValue& t : tiles.arr()) roots += t["points"][0].integer() > 0;
  EXPECT_EQ(roots, 1);
  // Info shows the same tiles; the finest level streams back to the input.
  EXPECT_EQ(client_->ok({"info", id})["tiles"].size(), tiles.size());
  const PointSet finest = fetch(id, {"--mode", "details", "--lossless"}, "tiled-finest.ply");
  EXPECT_LE(normalized_rms(finest, input, input), 1e-6);
  // Tiles smaller than the floor are refused with the reason.
  const Result small = client_->run({"analyze", id, "--tile-points", "500"});
  EXPECT_NE(small.code, 0);
  EXPECT_NE(small.err.find("INVALID_ARGUMENT"), std::string::npos) << small.err;
  EXPECT_NE(small.err.find("tile_points must be at least 1000"), std::string::npos) << small.err;
}

TEST_F(ServiceE2E, BadInputGetsTheRightStatusAndTheServerServesOthersUnchanged) {
  const std::string good = prepare("bumps", 3000);
  const PointSet before = fetch(good, {"--lossless"}, "before.ply");
  const auto expect_error = [&](const std::vector<std::string>& args, const std::string& code,
                                const std::string& words) {
    const Result r = client_->run(args);
    EXPECT_NE(r.code, 0) << args[0];
    EXPECT_NE(r.err.find(code), std::string::npos) << r.err;
    EXPECT_NE(r.err.find(words), std::string::npos) << r.err;
    EXPECT_EQ(std::count(r.err.begin(), r.err.end(), '\n'), 1) << "one line: " << r.err;
  };

  // Truncated and corrupted Draco.
  const std::string drc = path("good.drc");
  client_->ok({"generate", "--shape", "blob", "--points", "2000", "--out", drc});
  const std::string bytes = slurp(drc);
  std::ofstream(path("truncated.drc"), std::ios::binary) << bytes.substr(0, bytes.size() / 2);
  std::string corrupted = bytes;
  for (std::size_t i = 0; i < 16; ++i) corrupted[i] = char(0x5A ^ i);
  std::ofstream(path("corrupted.drc"), std::ios::binary) << corrupted;
  expect_error({"upload", path("truncated.drc")}, "INVALID_ARGUMENT", "Draco");
  expect_error({"upload", path("corrupted.drc")}, "INVALID_ARGUMENT", "Draco");
  // Malformed PLY and NaN coordinates, sent unchanged for the server to judge.
  std::ofstream(path("malformed.ply"))
      << "ply\nformat ascii 1.0\nelement vertex 40\nproperty float x\nproperty float y\n"
         "property float z\nend_header\n0 0 0\n1 1\n";
  expect_error({"upload", "--raw", path("malformed.ply")}, "INVALID_ARGUMENT", "");
  {
    std::ofstream nan(path("nan.ply"));
    nan << "ply\nformat ascii 1.0\nelement vertex 40\nproperty float x\nproperty float y\n"
           "property float z\nend_header\n";
    for (int i = 0; i < 40; ++i) nan << i << " " << (i == 17 ? "nan" : "0.5") << " 1\n";
  }
  expect_error({"upload", "--raw", path("nan.ply")}, "INVALID_ARGUMENT", "");
  // Unknown ids.
  expect_error({"info", "h999"}, "NOT_FOUND", "h999");
  expect_error({"analyze", "h999"}, "NOT_FOUND", "h999");
  expect_error({"fetch", "h999", "--level", "0", "--out", path("x.ply")}, "NOT_FOUND", "h999");
  // Out-of-range level.
  expect_error({"fetch", good, "--level", "42", "--out", path("x.ply")}, "INVALID_ARGUMENT",
               "level");
  // A cancelled stream: the client hangs up after the first version of a followed stream.
  const Result cancelled = client_->run({"stream", good, "--out", path("cancel"), "--follow",
                                         "--versions", "1", "--no-write"});
  EXPECT_EQ(cancelled.code, 0) << cancelled.err;
  // A deadline that expires mid-follow.
  const Result expired = client_->run(
      {"--timeout", "0.5", "stream", good, "--out", path("exp"), "--follow", "--no-write"});
  EXPECT_NE(expired.code, 0);
  EXPECT_NE(expired.err.find("DEADLINE_EXCEEDED"), std::string::npos) << expired.err;

  // The other hierarchy is unchanged and still served.
  EXPECT_TRUE(client_->ok({"health"})["serving"].boolean());
  const JsonValue info = client_->ok({"info", good});
  EXPECT_EQ(info["version"].integer(), 1);
  const PointSet after = fetch(good, {"--lossless"}, "after.ply");
  EXPECT_EQ(point_error(after.positions, before.positions).max, 0);
  EXPECT_EQ(client_->ok({"list"})["hierarchies"].size(), 1u);
}

TEST_F(ServiceE2E, LimitsAnswerResourceExhausted) {
  Server limited(dir_, {"--max-upload-points", "1000", "--max-hierarchies", "1", "--max-streams",
                        "1"},
                 "limited");
  Client client(limited, dir_);
  client.ok({"generate", "--shape", "bumps", "--points", "2000", "--out", path("big.ply")});
  client.ok({"generate", "--shape", "bumps", "--points", "900", "--out", path("small.ply")});
  Result r = client.run({"upload", path("big.ply")});
  EXPECT_NE(r.code, 0);
  EXPECT_NE(r.err.find("RESOURCE_EXHAUSTED"), std::string::npos) << r.err;
  const std::string id = client.ok({"upload", path("small.ply")})["id"].str();
  r = client.run({"upload", path("small.ply")});
  EXPECT_NE(r.err.find("RESOURCE_EXHAUSTED"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("hierarchies"), std::string::npos) << r.err;
  client.ok({"analyze", id, "--levels", "3", "--min-points", "50"});
  auto follower = client.start({"stream", id, "--out", path("one"), "--follow"});
  // Once the follower holds the only stream slot (it has written its first version's finest
  // level), another stream is refused: one probe, once that is so (probes that hoped the
  // follower had connected by then could take the slot first).
  const std::string held = path("one/v1_level_2.ply");
  const auto give_up = std::chrono::steady_clock::now() + std::chrono::seconds(60);
  while (!fs::exists(held) && std::chrono::steady_clock::now() < give_up &&
         follower->wait_for(std::chrono::milliseconds(10)) == -1) {
  }
  ASSERT_TRUE(fs::exists(held)) << follower->err();
  const Result second = client.run({"stream", id, "--out", path("two"), "--no-write"});
  EXPECT_NE(second.code, 0);
  EXPECT_NE(second.err.find("RESOURCE_EXHAUSTED"), std::string::npos) << second.err;
  // SIGTERM with a followed stream open: the server cancels it and exits cleanly.
  EXPECT_EQ(limited.stop(), 0);
  EXPECT_NE(follower->wait(), 0);
}

TEST_F(ServiceE2E, InteropWithDracoCommandLineTools) {
  if (std::string(MPS_DRACO_ENCODER).empty() || std::string(MPS_DRACO_DECODER).empty()) {
    GTEST_SKIP() << "draco_encoder/draco_decoder not installed";
  }
  // A file encoded by Debian's draco_encoder (kd-tree point cloud encoding) uploads fine.
  const PointSet model = bumpy_sphere(3000);
  PlyWriteOptions float32;
  write_ply(path("model.ply"), model, float32);
  Child encoder({MPS_DRACO_ENCODER, "-point_cloud", "-i", path("model.ply"), "-o",
                 path("model.drc"), "-qp", "16"},
                path("enc.out"), path("enc.err"));
  ASSERT_EQ(encoder.wait(), 0) << encoder.err();
  const JsonValue up = client_->ok({"upload", path("model.drc")});
  EXPECT_EQ(up["points"].integer(), static_cast<long long>(model.size()));
  const std::string id = up["id"].str();
  client_->ok({"analyze", id, "--levels", "3"});
  // A .drc the client writes decodes with draco_decoder.
  const JsonValue f = client_->ok({"fetch", id, "--out", path("finest.drc"), "--bits", "14"});
  Child decoder({MPS_DRACO_DECODER, "-i", path("finest.drc"), "-o", path("finest.ply")},
                path("dec.out"), path("dec.err"));
  ASSERT_EQ(decoder.wait(), 0) << decoder.err();
  const PointSet decoded = read_point_set(path("finest.ply"));
  EXPECT_EQ(decoded.size(), model.size());
  const PointSet ours = wire::decode_points(slurp(path("finest.drc")));
  EXPECT_LE(point_error(decoded.positions, ours.positions).max, 1e-6);

  // A lossless .drc is float32 Draco (draco_decoder 1.5.5 writes no valid PLY from float64
  // attributes): it decodes into a PLY whose points are the exact levels rounded to float32.
  const PointSet exact = fetch(id, {"--lossless", "--encoding", "raw64"}, "exact.ply");
  client_->ok({"fetch", id, "--out", path("lossless.drc"), "--lossless"});
  Child lossless({MPS_DRACO_DECODER, "-i", path("lossless.drc"), "-o", path("lossless.ply")},
                 path("dec2.out"), path("dec2.err"));
  ASSERT_EQ(lossless.wait(), 0) << lossless.err();
  const PointSet from_tool = read_point_set(path("lossless.ply"));
  ASSERT_EQ(from_tool.size(), exact.size());
  ASSERT_TRUE(from_tool.has_normals());
  for (std::size_t i = 0; i < exact.size(); ++i) {
    for (int c = 0; c < 3; ++c) {
      ASSERT_EQ(from_tool.positions[i][c], double(float(exact.positions[i][c]))) << i;
    }
  }
}

TEST_F(ServiceE2E, RawEncodingsMatchDracoLosslessAndRefuseLosslessFloat32) {
  const std::string id = prepare("blob", 3000);
  JsonValue j;
  const PointSet draco = fetch(id, {"--lossless"}, "draco.ply");
  const PointSet raw64 = fetch(id, {"--lossless", "--encoding", "raw64"}, "raw64.ply", &j);
  EXPECT_EQ(j["levels"][0]["bytes"].integer(), static_cast<long long>(48 * draco.size()));
  EXPECT_EQ(raw64.positions, draco.positions);
  EXPECT_EQ(raw64.normals, draco.normals);
  const PointSet raw32 = fetch(id, {"--encoding", "raw32"}, "raw32.ply", &j);
  EXPECT_EQ(j["levels"][0]["bytes"].integer(), static_cast<long long>(24 * draco.size()));
  EXPECT_LE(point_error(raw32.positions, draco.positions).max, 1e-6);
  const Result refused =
      client_->run({"fetch", id, "--out", path("x.ply"), "--lossless", "--encoding", "raw32"});
  EXPECT_NE(refused.code, 0);
  EXPECT_NE(refused.err.find("INVALID_ARGUMENT"), std::string::npos) << refused.err;
  // Details mode: the first level raw, the finer ones as details, the same levels.
  const PointSet details =
      fetch(id, {"--lossless", "--mode", "details", "--encoding", "raw64"}, "details.ply", &j);
  EXPECT_EQ(details.positions, draco.positions);
}

// Issue 27: `mps add` and `mps erase` make versions that info describes and revert undoes; the
// refusals answer their statuses and change nothing.
TEST_F(ServiceE2E, AddAndEraseMakeVersionsAndTheirRefusalsChangeNothing) {
  const std::string id = prepare("bumps", 4000);
  const auto finest_points = [&] {
    const JsonValue info = client_->ok({"info", id});
    return info["levels"][info["levels"].size() - 1]["points"].integer();
  };
  const std::int64_t original = finest_points();
  const std::string scan = path("scan.ply");
  client_->ok({"generate", "--shape", "blob", "--points", "1000", "--out", scan});
  const std::int64_t scan_points = std::int64_t(read_point_set(scan).size());
  const JsonValue added = client_->ok({"add", id, scan});
  EXPECT_EQ(added["version"].integer(), 2);
  EXPECT_EQ(added["points_added"].integer(), scan_points);
  EXPECT_EQ(added["finest_points"].integer(), original + scan_points);
  const JsonValue info = client_->ok({"info", id});
  EXPECT_EQ(info["points_added"].integer(), scan_points);

  // Far away: nothing to erase, no version.
  EXPECT_EQ(client_->ok({"erase", id, "--sphere", "50,50,50,1"})["version"].integer(), 2);
  const Result everything = client_->run({"erase", id, "--box", "-99,-99,-99,99,99,99"});
  EXPECT_NE(everything.code, 0);
  EXPECT_NE(everything.err.find("FAILED_PRECONDITION"), std::string::npos) << everything.err;
  const Result inverted = client_->run({"erase", id, "--box", "1,0,0,0,1,1"});
  EXPECT_NE(inverted.err.find("INVALID_ARGUMENT"), std::string::npos) << inverted.err;
  const Result both = client_->run({"erase", id, "--box", "0,0,0,1,1,1", "--sphere", "0,0,0,1"});
  EXPECT_NE(both.code, 0);
  EXPECT_EQ(client_->ok({"info", id})["version"].integer(), 2);

  const JsonValue erased = client_->ok({"erase", id, "--sphere", "0,0,0,0.25"});
  EXPECT_EQ(erased["version"].integer(), 3);
  EXPECT_GT(erased["points_removed"].integer(), 0);
  EXPECT_EQ(client_->ok({"info", id})["points_removed"].integer(),
            erased["points_removed"].integer());
  client_->ok({"revert", id, "--to-version", "1"});
  EXPECT_EQ(finest_points(), original);
}

// Issue 25: `stream --box` on a tiled hierarchy. The finest level of a lossless region stream is
// exactly the points of a lossless fetch inside the box (which cuts through tiles); --any-order
// and --bits keep the same points; --version composes; a box outside the model streams empty
// levels; a malformed box is INVALID_ARGUMENT.
TEST_F(ServiceE2E, RegionStreamsCutTiledLevelsToTheBox) {
  const std::string file = path("region.ply");
  client_->ok({"generate", "--shape", "bumps", "--points", "12000", "--out", file});
  const std::string id = client_->ok({"upload", file})["id"].str();
  const JsonValue an = client_->ok({"analyze", id, "--tile-points", "2000", "--coarsest", "300"});
  ASSERT_GT(an["tiles"].size(), 4u);
  const int levels = int(an["levels"].size());
  const PointSet whole = fetch(id, {"--lossless"}, "whole.ply");
  const BoundingBox all = bounding_box(whole.positions);
  // A box over a corner of the model: about a quarter of each axis's range, off the tiles' cuts.
  const Vec3 min = all.min + 0.31 * all.extent(), max = all.min + 0.77 * all.extent();
  std::vector<Vec3> expected;
  for (const Vec3& p : whole.positions) {
    if ((p.array() >= min.array()).all() && (p.array() <= max.array()).all()) expected.push_back(p);
  }
  ASSERT_GT(expected.size(), 100u);
  ASSERT_LT(expected.size(), whole.size() / 2);
  std::string box;
  for (const Vec3& v : {min, max}) {
    for (int a = 0; a < 3; ++a) {
      char buf[40];
      std::snprintf(buf, sizeof buf, "%.17g", v[a]);
      box += (box.empty() ? "" : ",") + std::string(buf);
    }
  }
  const std::string last = "level_" + std::to_string(levels - 1) + ".ply";
  const JsonValue lossless =
      client_->ok({"stream", id, "--out", path("r"), "--box", box, "--lossless", "--version", "1"});
  ASSERT_EQ(int(lossless["levels"].size()), levels);
  EXPECT_EQ(read_point_set(path("r/" + last)).positions, expected);
  const JsonValue quantized =
      client_->ok({"stream", id, "--out", path("q"), "--box", box, "--any-order", "--bits", "12"});
  EXPECT_EQ(quantized["levels"][levels - 1]["points"].integer(), (long long)expected.size());
  // The region holds fewer coarse points than the whole level.
  const JsonValue full = client_->ok({"stream", id, "--out", path("f"), "--no-write"});
  EXPECT_LT(lossless["levels"][0]["points"].integer(), full["levels"][0]["points"].integer());
  const JsonValue outside = client_->ok(
      {"stream", id, "--out", path("o"), "--box", "100,100,100,101,101,101", "--lossless"});
  ASSERT_EQ(int(outside["levels"].size()), levels);
  for (const JsonValue& l : outside["levels"].arr()) EXPECT_EQ(l["points"].integer(), 0);
  EXPECT_EQ(read_point_set(path("o/" + last)).size(), 0u);
  for (const char* bad : {"1,1,1,0,2,2", "nan,0,0,1,1,1", "1,2,3"}) {
    const Result refused = client_->run({"stream", id, "--out", path("b"), "--box", bad});
    EXPECT_NE(refused.code, 0) << bad;
  }
  const Result inverted = client_->run({"stream", id, "--out", path("b"), "--box", "1,1,1,0,2,2"});
  EXPECT_NE(inverted.err.find("INVALID_ARGUMENT"), std::string::npos) << inverted.err;
  // Details mode over a region: the client synthesizes the box's closure and keeps the target
  // level's points inside the box, those of the lossless points stream bit for bit.
  const JsonValue details = client_->ok({"stream", id, "--out", path("d"), "--box", box, "--mode",
                                         "details", "--lossless", "--version", "1"});
  ASSERT_EQ(int(details["levels"].size()), levels);
  const PointSet synthesized = read_point_set(path("d/" + last));
  EXPECT_EQ(synthesized.positions, expected);
  EXPECT_EQ(synthesized.normals, read_point_set(path("r/" + last)).normals);
  const JsonValue whole_details = client_->ok(
      {"stream", id, "--out", path("wd"), "--no-write", "--mode", "details", "--lossless"});
  EXPECT_LT(details["bytes"].integer(), whole_details["bytes"].integer());
  // Quantized: the whole quantized details stream's finest points inside the box.
  client_->ok({"stream", id, "--out", path("dq"), "--box", box, "--mode", "details", "--version",
               "1"});
  client_->ok({"stream", id, "--out", path("wq"), "--mode", "details", "--version", "1"});
  // The files hold float32: the region's points are, in order, the whole stream's points in the
  // box (a point within float32 rounding of a face may go either way, so none is asked of those).
  const std::vector<Vec3> region_q = read_point_set(path("dq/" + last)).positions;
  const Vec3 slack = 1e-5 * all.extent();
  std::size_t next = 0, inside = 0;
  for (const Vec3& p : read_point_set(path("wq/" + last)).positions) {
    if (next < region_q.size() && region_q[next] == p) {
      ++next;
      ++inside;
    } else {
      EXPECT_FALSE((p.array() >= (min + slack).array()).all() &&
                   (p.array() <= (max - slack).array()).all())
          << "a point inside the box is missing";
    }
  }
  EXPECT_EQ(next, region_q.size());  // every point of the region is one of the whole stream's
  EXPECT_GT(inside, 100u);
  const JsonValue details_outside = client_->ok({"stream", id, "--out", path("do"), "--box",
                                                 "100,100,100,101,101,101", "--mode", "details"});
  for (const JsonValue& l : details_outside["levels"].arr()) EXPECT_EQ(l["points"].integer(), 0);
  // Grouped details (--any-order) are not sent over a region.
  const Result grouped = client_->run(
      {"stream", id, "--out", path("b"), "--box", box, "--mode", "details", "--any-order"});
  EXPECT_NE(grouped.err.find("INVALID_ARGUMENT"), std::string::npos) << grouped.err;
}

// Issue 25: `stream --camera` sends finer levels only near the camera, `--spacing` whole levels
// up to the first fine enough, `--budget` bounds the points.
TEST_F(ServiceE2E, LevelOfDetailStreamsRefineOnlyWhereAsked) {
  const std::string id = prepare("bumps", 6000);
  const JsonValue full = client_->ok({"stream", id, "--out", path("full"), "--no-write"});
  const auto points = [](const JsonValue& j, int l) { return j["levels"][l]["points"].integer(); };
  const int finest = levels_ - 1;
  // A camera just outside the model on +x, with a tight error: the finest level near it only.
  const JsonValue near = client_->ok(
      {"stream", id, "--out", path("near"), "--no-write", "--camera", "1.3,0,0,60,1000,40"});
  EXPECT_EQ(points(near, 0), points(full, 0));
  EXPECT_GT(points(near, finest), 0);
  EXPECT_LT(points(near, finest), points(full, finest) / 2);
  const JsonValue coarse = client_->ok(
      {"stream", id, "--out", path("coarse"), "--no-write", "--spacing", "1000"});
  EXPECT_EQ(points(coarse, 0), points(full, 0));
  for (int l = 1; l <= finest; ++l) EXPECT_EQ(points(coarse, l), 0) << l;
  const JsonValue budget = client_->ok({"stream", id, "--out", path("b"), "--no-write",
                                        "--spacing", "1e-9", "--budget",
                                        std::to_string(points(full, 0))});
  EXPECT_EQ(points(budget, 0), points(full, 0));
  EXPECT_EQ(points(budget, 1), 0);
  EXPECT_NE(client_->run({"stream", id, "--out", path("x"), "--camera", "1,2,3"}).code, 0);
}

}  // namespace
}  // namespace mps::test
