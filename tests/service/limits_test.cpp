// Limits that did not hold (issue 23): quantization bits, band factors, streams' reservations and
// chunks under the message limit, the listen port, echoed inputs, misleading messages and control
// characters in names. Logic without a network where it can be, an in-process server on loopback
// where the behaviour is gRPC's, the real binaries where it is theirs.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <sqlite3.h>

#include <chrono>
#include <cmath>
#include <fstream>
#include <future>
#include <string>
#include <thread>

#include "analysed.h"
#include "calls.h"
#include "commands.h"
#include "fault_points.h"
#include "harness.h"
#include "logic.h"
#include "mps/error.h"
#include "mps/hierarchy.h"
#include "mps/io.h"
#include "mps/v1/mps.grpc.pb.h"
#include "registry.h"
#include "service.h"
#include "shapes.h"
#include "status_of.h"

namespace mps::server {
namespace {

const AnalysisOutcome& model_50() { return test::analysed_height_field(50).outcome; }

// --- 1. quantization bits -------------------------------------------------------------------

TEST(QuantizationBits, BeyondTheCapAreInvalidArgumentNamingTheLimit) {
  const Model& model = *model_50().model;
  for (const bool normals : {false, true}) {
    v1::StreamLevelsRequest request;
    if (normals) {
      request.mutable_quantization()->set_normal_bits(30);
    } else {
      request.mutable_quantization()->set_position_bits(30);
    }
    const grpc::Status s = status_of([&] { plan_stream(model, request); });
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
    EXPECT_NE(s.error_message().find(normals ? "normal_bits" : "position_bits"), std::string::npos)
        << s.error_message();
    EXPECT_NE(s.error_message().find("1.." + std::to_string(kMaxQuantizationBits)),
              std::string::npos)
        << s.error_message();
  }
  v1::StreamLevelsRequest at_cap;
  at_cap.mutable_quantization()->set_position_bits(std::uint32_t(kMaxQuantizationBits));
  at_cap.mutable_quantization()->set_normal_bits(std::uint32_t(kMaxQuantizationBits));
  EXPECT_TRUE(status_of([&] { plan_stream(model, at_cap); }).ok());
  // The symbol tables of the cap are reserved with the level's encoding.
  const StreamPlan plan = plan_stream(model, at_cap);
  EXPECT_GE(level_encoding_bytes(plan, 10, false), std::size_t(8) << kMaxQuantizationBits);
}

// The server's peak RSS stays bounded when a reader asks for 30 bits (it took 4.26 GB for a
// 537-point level), and the cap streams a sparse level within a few MiB more.
TEST(QuantizationBits, TheServerAnswersThirtyBitsAtOnceAndItsMemoryStaysBounded) {
  const auto dir = test::scratch_dir("limits-bits");
#ifdef __SANITIZE_ADDRESS__
  // ASan's shadow and quarantine put the server's own footprint (70 MiB) above the 64.
  const std::string budget_mb = "256";
#else
  const std::string budget_mb = "64";
#endif
  test::Server server(dir, {"--memory-budget-mb", budget_mb});
  test::Calls calls(server.address(), 60);
  std::string id;
  ASSERT_TRUE(calls.upload(test::height_field(40, 0.1), "bits", &id).ok());
  {
    const grpc::Status s = calls.analyze(id, nullptr, 2);
    ASSERT_TRUE(s.ok()) << s.error_message();
  }
  const auto stream = [&](std::uint32_t position_bits, std::uint32_t normal_bits) {
    grpc::ClientContext context;
    calls.deadline(context);
    v1::StreamLevelsRequest request;
    request.set_id(id);
    request.set_target_level(0);
    request.mutable_quantization()->set_position_bits(position_bits);
    request.mutable_quantization()->set_normal_bits(normal_bits);
    auto reader = calls.stub().StreamLevels(&context, request);
    v1::StreamLevelsResponse message;
    while (reader->Read(&message)) {
    }
    return reader->Finish();
  };
  const std::size_t before = test::peak_rss(server.process().pid());
  for (const auto& [p, n] : {std::pair{30u, 10u}, std::pair{14u, 30u}, std::pair{28u, 10u}}) {
    const grpc::Status s = stream(p, n);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  }
  const auto cap = std::uint32_t(kMaxQuantizationBits);
  EXPECT_TRUE(stream(cap, cap).ok());
  const std::size_t after = test::peak_rss(server.process().pid());
  std::cerr << "server peak RSS " << (before >> 20) << " MiB before, " << (after >> 20)
            << " MiB after\n";
  EXPECT_LT(after, before + (std::size_t(64) << 20));
}

// --- 2. band factors ------------------------------------------------------------------------

TEST(BandFactors, HugeFactorsAreRefusedBeforeSynthesisAndTheNextEditWorks) {
  const Model& model = *model_50().model;
  for (const double f : {1e300, -1e300, 1e100}) {
    v1::EditRequest scale;
    scale.mutable_band_scaling()->add_factors(f);
    scale.mutable_band_scaling()->add_factors(1);
    const grpc::Status s = status_of([&] { apply_edit(model, scale); });
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << f;
    EXPECT_NE(s.error_message().find("band 0"), std::string::npos) << s.error_message();
    // A live stream's factors are held to the same rule.
    v1::StreamLevelsRequest stream;
    stream.add_band_factors(1);
    stream.add_band_factors(f);
    EXPECT_EQ(status_of([&] { plan_stream(model, stream); }).error_code(),
              grpc::StatusCode::INVALID_ARGUMENT)
        << f;
  }
  v1::EditRequest sane;
  sane.mutable_band_scaling()->add_factors(1);
  sane.mutable_band_scaling()->add_factors(2);
  const EditOutcome ok = apply_edit(model, sane);
  ASSERT_TRUE(ok.model);
  EXPECT_EQ(ok.model->level_count(), model.level_count());
}

// A scale whose caller has gone stops between levels and installs nothing; the writer lock is
// free for the next edit. The scale holds at a fault point after its first level until the
// server sees the client's cancellation, so the case happens whatever the machine's speed.
TEST(BandFactors, ACancelledScaleStopsAndReleasesTheWriterLock) {
  Registry registry(Limits{});
  MpsService service(registry);
  const test::AnalysedModel& shared = test::analysed_height_field(50);
  const std::string id = registry.add("scaled", shared.input);
  registry.install(id, 0, shared.outcome.model);
  const std::uint64_t before = registry.snapshot(id).version;
  const std::size_t idle = registry.budget().used();

  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
  builder.RegisterService(&service);
  const std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  ASSERT_NE(port, 0);
  auto stub = v1::Mps::NewStub(grpc::CreateChannel("127.0.0.1:" + std::to_string(port),
                                                   grpc::InsecureChannelCredentials()));
  const auto scale = [&](double factor, grpc::ClientContext& context) {
    context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
    v1::EditRequest request;
    request.set_id(id);
    request.mutable_band_scaling()->add_factors(factor);
    v1::EditResponse response;
    return stub->Edit(&context, request, &response);
  };
  fault::arm("edit.scaled-level-1=hold");
  grpc::ClientContext first;
  std::future<grpc::Status> cancelled = std::async(std::launch::async, [&] {
    return scale(2, first);
  });
  // The edit is under way, holding the writer lock, once it reaches the point.
  ASSERT_TRUE(fault::wait_for_hits("edit.scaled-level-1", 1, std::chrono::seconds(60)));
  first.TryCancel();
  EXPECT_EQ(cancelled.get().error_code(), grpc::StatusCode::CANCELLED);
  // The client's status comes at once; the hold ends when the server has seen the cancellation
  // (disarming now would release it before the server knows, and the scale would go on). Its
  // reservations go back when its handler returns.
  const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(60);
  while (registry.budget().used() > idle && std::chrono::steady_clock::now() < until) {
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  ASSERT_LE(registry.budget().used(), idle) << "the cancelled scale did not return";
  fault::arm("");

  grpc::ClientContext second;
  const grpc::Status next = scale(1.5, second);
  EXPECT_TRUE(next.ok()) << next.error_code() << " " << next.error_message();
  // Only the second scale made a version.
  EXPECT_EQ(registry.snapshot(id).version, before + 1);
  registry.shutdown();
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(1));
  server->Wait();
}

// --- 6. what a stream reserves --------------------------------------------------------------

// A points-mode stream of a level reserves its message buffers and that level's encoded payload,
// not 160 bytes a point of it (168 MiB for each happy-1m stream of a 5 MB level).
TEST(StreamReservation, APointsStreamHoldsAboutItsEncodedLevel) {
  const AnalysisOutcome& outcome = model_50();
  for (const bool with_cache : {false, true}) {
    MemoryBudget budget(std::size_t(1) << 30);
    PayloadCache cache;
    cache.set_current("h1", 1);
    v1::StreamLevelsRequest request;
    request.set_id("h1");
    request.set_max_chunk_bytes(4096);
    const StreamPlan plan = plan_stream(*outcome.model, request);
    MemoryBudget::Reservation held = budget.reserve(stream_base_bytes(plan), "a stream");
    std::size_t worst_ratio_excess = 0;
    std::size_t levels = 0;
    const Emit emit = [&](const v1::StreamLevelsResponse& m) {
      if (!m.has_chunk() || m.chunk().chunk_index() != 0) return true;
      ++levels;
      const std::size_t payload = m.chunk().payload_bytes();
      const std::size_t extra = budget.used() - stream_base_bytes(plan);
      // Within a small factor of the encoded level (exactly it, here).
      if (extra > 2 * payload) worst_ratio_excess = std::max(worst_ratio_excess, extra);
      // The old reservation: 160 bytes a point of the level.
      EXPECT_LT(extra, outcome.model->point_count(int(m.chunk().level())) * 160);
      return true;
    };
    const Snapshot snapshot{outcome.model, 1};
    ASSERT_TRUE(stream_version("h1", snapshot, plan, emit, [] { return false; },
                               with_cache ? &cache : nullptr, nullptr, &held));
    EXPECT_EQ(levels, std::size_t(outcome.model->level_count()));
    EXPECT_EQ(worst_ratio_excess, 0u) << (with_cache ? "cached" : "uncached");
    EXPECT_LE(stream_base_bytes(plan), 2 * 4096 + (std::size_t(64) << 10));
  }
}

// --- 7. chunks under the message limit ------------------------------------------------------

// Every message of every mode fits the limit the plan was made for, chunk and framing together
// (1 MiB of data passed --max-message-mb 1 by 38 bytes). A small limit makes every level of a
// small model span several chunks.
TEST(MessageLimit, EveryStreamedMessageFitsTheLimit) {
  const AnalysisOutcome& outcome = model_50();
  const std::size_t limit = 16 << 10;
  for (const int mode : {0, 1, 2, 3}) {
    v1::StreamLevelsRequest request;
    request.set_id(std::string(200, 'i'));  // a long id takes room in every message
    const bool details = mode >= 2;
    request.set_mode(details ? v1::TRANSFER_MODE_DETAILS : v1::TRANSFER_MODE_POINTS);
    if (details) {
      request.add_accepted_encodings(v1::LEVEL_ENCODING_DRACO);
      request.add_accepted_encodings(v1::LEVEL_ENCODING_DETAILS);
    }
    request.mutable_quantization()->set_lossless(mode % 2 == 0);
    const StreamPlan plan = plan_stream(*outcome.model, request, limit);
    std::size_t largest = 0, chunks = 0;
    const Emit emit = [&](const v1::StreamLevelsResponse& m) {
      largest = std::max(largest, m.ByteSizeLong());
      chunks += m.has_chunk() ? 1 : 0;
      return true;
    };
    const Snapshot snapshot{outcome.model, 1};
    ASSERT_TRUE(stream_version(request.id(), snapshot, plan, emit, [] { return false; }));
    EXPECT_LE(largest, limit) << "mode " << mode;
    EXPECT_GT(chunks, std::size_t(outcome.model->level_count())) << "mode " << mode;
  }
  // The server's own limit: 1 MiB of data no longer goes whole.
  EXPECT_LE(max_chunk_data(std::size_t(1) << 20, 8) + kChunkFramingBytes + 8, std::size_t(1)
                                                                                << 20);
  EXPECT_EQ(max_chunk_data(std::size_t(4) << 20, 8), std::size_t(1) << 20);
}

// The real server with --max-message-mb 1 streams a level over 1 MiB in every mode.
TEST(MessageLimit, TheServerWithOneMiBStreamsALevelOverOneMiB) {
  const auto dir = test::scratch_dir("limits-message");
  test::Server server(dir, {"--max-message-mb", "1"});
  test::Calls calls(server.address(), 120);
  std::string id;
  // 25,600 points: the finest level is 1.2 MB lossless (48 bytes a point).
  ASSERT_TRUE(calls.upload(test::height_field(160, 0.1), "big", &id).ok());
  {
    const grpc::Status s = calls.analyze(id, nullptr, 2);
    ASSERT_TRUE(s.ok()) << s.error_message();
  }
  for (const bool details : {false, true}) {
    grpc::ClientContext context;
    calls.deadline(context);
    v1::StreamLevelsRequest request;
    request.set_id(id);
    request.mutable_quantization()->set_lossless(true);
    if (details) {
      request.set_mode(v1::TRANSFER_MODE_DETAILS);
      request.add_accepted_encodings(v1::LEVEL_ENCODING_DRACO);
      request.add_accepted_encodings(v1::LEVEL_ENCODING_DETAILS);
    }
    auto reader = calls.stub().StreamLevels(&context, request);
    v1::StreamLevelsResponse message;
    std::size_t largest_payload = 0;
    while (reader->Read(&message)) {
      if (message.has_chunk()) {
        largest_payload = std::max<std::size_t>(largest_payload, message.chunk().payload_bytes());
      }
    }
    const grpc::Status s = reader->Finish();
    EXPECT_TRUE(s.ok()) << (details ? "details: " : "points: ") << s.error_message();
    if (!details) {
      EXPECT_GT(largest_payload, std::size_t(1) << 20);
    }
  }
}

// --- 9. the listen port ---------------------------------------------------------------------

TEST(ListenPort, OutOfRangePortsExitTwoWithAReason) {
  const auto dir = test::scratch_dir("limits-listen");
  for (const char* address :
       {"127.0.0.1:4294967297", "127.0.0.1:99999", "127.0.0.1:65536", "127.0.0.1:", "127.0.0.1:-1",
        "127.0.0.1:12ab"}) {
    test::Child server({MPS_SERVER_BIN, "--listen", address}, (dir / "out").string(),
                       (dir / "err").string());
    EXPECT_EQ(server.wait(), 2) << address;
    EXPECT_EQ(test::slurp((dir / "out").string()).find("listening"), std::string::npos);
    EXPECT_NE(test::slurp((dir / "err").string()).find("0..65535"), std::string::npos) << address;
  }
}

// --- 10. echoed inputs ----------------------------------------------------------------------

TEST(EchoedInput, AThreeMiBIdAnswersNotFound) {
  Limits limits;
  limits.max_message_bytes = std::size_t(8) << 20;
  Registry registry(limits);
  MpsService service(registry);
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
  builder.SetMaxReceiveMessageSize(int(limits.max_message_bytes));
  builder.RegisterService(&service);
  const std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  ASSERT_NE(port, 0);
  grpc::ChannelArguments args;
  args.SetMaxSendMessageSize(int(limits.max_message_bytes));
  auto stub = v1::Mps::NewStub(grpc::CreateCustomChannel(
      "127.0.0.1:" + std::to_string(port), grpc::InsecureChannelCredentials(), args));
  const std::string id(3 << 20, 'x');
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
  v1::GetInfoRequest request;
  request.set_id(id);
  v1::HierarchyInfo info;
  const grpc::Status s = stub->GetInfo(&context, request, &info);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND) << s.error_message().substr(0, 200);
  EXPECT_LT(s.error_message().size(), 256u);
  EXPECT_NE(s.error_message().find(std::to_string(id.size()) + " bytes"), std::string::npos);
  EXPECT_LT(s.error_details().size(), 1024u);
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(1));
  server->Wait();
  // Cut at a character boundary, so that the message stays UTF-8.
  EXPECT_EQ(echoed(std::string(63, 'a') + "\xC3\xA9" + std::string(10, 'b')),
            std::string(63, 'a') + "... (75 bytes)");
}

// --- 11. messages that name the real problem ------------------------------------------------

TEST(Messages, AFarOutlierHugeCoordinatesAndAHugeTransformSayWhatTheyAre) {
  const auto analysis_error = [](const PointSet& input) {
    try {
      analyze(input);
    } catch (const InvalidInput& e) {
      return std::string(e.what());
    }
    return std::string();
  };
  PointSet outlier = test::sphere(2000);
  outlier.positions[1234] = Vec3(1e30, 0, 0);
  const std::string far = analysis_error(outlier);
  EXPECT_NE(far.find("point 1234"), std::string::npos) << far;
  EXPECT_NE(far.find("far outside"), std::string::npos) << far;
  EXPECT_EQ(far.find("collinear"), std::string::npos) << far;

  PointSet huge = test::sphere(2000);
  for (Vec3& p : huge.positions) p *= 1e300;
  const std::string large = analysis_error(huge);
  EXPECT_NE(large.find("too large"), std::string::npos) << large;
  EXPECT_EQ(large.find("coincide"), std::string::npos) << large;

  // Genuinely collinear points still say so.
  PointSet line;
  for (int i = 0; i < 100; ++i) line.positions.push_back(Vec3(i, 2 * i, 0));
  EXPECT_NE(analysis_error(line).find("collinear"), std::string::npos);

  PointSet points = test::sphere(100);
  Affine3x4 scale = identity_affine();
  for (int i = 0; i < 3; ++i) scale(i, i) = 1e300;
  try {
    transform_points(points, scale);
    ADD_FAILURE() << "1e300 I was accepted";
  } catch (const InvalidInput& e) {
    const std::string what = e.what();
    EXPECT_NE(what.find("scale is out of range"), std::string::npos) << what;
    EXPECT_EQ(what.find("singular"), std::string::npos) << what;
  }
}

// --- 12. control characters in names -------------------------------------------------------

TEST(Names, ControlCharactersAreRefused) {
  Registry registry(Limits{});
  for (const std::string& name : {std::string("a\x1b[31mred"), std::string("bell\a"),
                                 std::string("two\nlines"), std::string("c1 \xC2\x9B" "31m"),
                                 std::string("del\x7F")}) {
    const grpc::Status s = status_of([&] { registry.add(name, test::sphere(100)); });
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << name;
    EXPECT_NE(s.error_message().find("control character"), std::string::npos);
  }
  EXPECT_TRUE(registry.list().empty());
  // Printable text, UTF-8 included, is a name like any other.
  EXPECT_TRUE(status_of([&] { registry.add("caf\xC3\xA9 model #2", test::sphere(100)); }).ok());
}

// A name stored before the refusal (written into the store here) is listed escaped.
TEST(Names, TheClientEscapesControlCharactersOfStoredNames) {
  EXPECT_EQ(client::printable("a\x1b[31m\a\n\\ \xC2\x9B caf\xC3\xA9"),
            "a\\x1b[31m\\x07\\x0a\\\\ \\x9b caf\xC3\xA9");
  const auto dir = test::scratch_dir("limits-names");
  const std::string db = (dir / "mps.db").string();
  std::filesystem::remove(db);
  const std::string model = (dir / "m.ply").string();
  write_point_set(model, test::sphere(200));
  std::string id;
  {
    test::Server server(dir, {"--store", "sqlite:" + db}, "first");
    test::Client client(server, dir);
    id = client.ok({"upload", model, "--name", "plain"})["id"].str();
    EXPECT_EQ(server.stop(), 0);
  }
  sqlite3* handle = nullptr;
  ASSERT_EQ(sqlite3_open(db.c_str(), &handle), SQLITE_OK);
  ASSERT_EQ(sqlite3_exec(handle, "UPDATE hierarchies SET name = 'evil' || char(27) || '[2J' || "
                                 "char(7) || char(10) || 'x'",
                         nullptr, nullptr, nullptr),
            SQLITE_OK);
  sqlite3_close(handle);
  test::Server server(dir, {"--store", "sqlite:" + db}, "second");
  test::Client client(server, dir);
  const test::Result listed = client.run({"list"}, false);
  ASSERT_EQ(listed.code, 0) << listed.err;
  EXPECT_NE(listed.out.find("evil\\x1b[2J\\x07\\x0ax"), std::string::npos) << listed.out;
  EXPECT_EQ(listed.out.find('\x1b'), std::string::npos);
  EXPECT_EQ(listed.out.find('\a'), std::string::npos);
}

}  // namespace
}  // namespace mps::server
