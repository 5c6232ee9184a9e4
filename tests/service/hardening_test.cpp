// Hostile input against the service (issue 17): absurd edits, bad configuration, clients that
// hold resources, the memory budget. Logic without a network where it can be, an in-process
// server on loopback where the behaviour is gRPC's.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <chrono>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <thread>

#include "analysed.h"
#include "calls.h"
#include "fault_points.h"
#include "harness.h"
#include "logic.h"
#include "loopback_server.h"
#include "mps/error.h"
#include "mps/io.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "registry.h"
#include "service.h"
#include "shapes.h"
#include "status_of.h"

namespace mps::server {
namespace {

// Polls `done` every 10 ms for up to 30 s: a condition the test waits for, however loaded the
// machine (a fixed sleep hopes it has happened by then).
bool eventually(const std::function<bool()>& done) {
  const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(30);
  while (!done()) {
    if (std::chrono::steady_clock::now() > end) return false;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  return true;
}

// One analysed model shared by the edit tests (analysis is the slow part).
class HostileEdits : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    const test::AnalysedModel& shared = test::analysed_height_field(50);
    input_ = &shared.input;
    outcome_ = &shared.outcome;
  }
  static const PointSet* input_;
  static const AnalysisOutcome* outcome_;
};
const PointSet* HostileEdits::input_ = nullptr;
const AnalysisOutcome* HostileEdits::outcome_ = nullptr;

// Issue 17: translations of 1e300 then 1e308 read freed memory in the MLS (the kd-tree left stale
// indices where squared distances overflowed). Each is refused on its own, with a reason.
TEST_F(HostileEdits, HugeTranslationsAreInvalidArgumentWithAReason) {
  const Model& model = *outcome_->model;
  for (double t : {1e300, 1e308, -1e308}) {
    const grpc::Status s = status_of([&] { apply_edit(model, test::translation_of_level0(t)); });
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << t;
    EXPECT_NE(s.error_message().find("diagonals"), std::string::npos) << s.error_message();
  }
  // The same edits one after the other, the first forced through the core as if accepted: the
  // core itself must not read out of bounds on such coordinates (ASan builds catch it).
  const auto shift = [](double t) {
    Affine3x4 m = identity_affine();
    m(0, 3) = t;
    return m;
  };
  PointSet far = model.level(0);
  transform_points(far, shift(1e300));
  const Model moved = model.deformed(0, far);
  transform_points(far, shift(1e308));
  const Model farther = moved.deformed(0, far);
  EXPECT_EQ(farther.level_count(), model.level_count());
  // A sane translation, well inside the reach, is accepted.
  const EditOutcome ok = apply_edit(model, test::translation_of_level0(3.0));
  EXPECT_EQ(ok.model->level(0).size(), model.level(0).size());
}

TEST_F(HostileEdits, AbsurdBandFactorsAndPositionsAreRefused) {
  const Model& model = *outcome_->model;
  v1::EditRequest bands;
  bands.mutable_band_scaling()->add_factors(1e100);
  bands.mutable_band_scaling()->add_factors(1e100);
  EXPECT_EQ(status_of([&] { apply_edit(model, bands); }).error_code(),
            grpc::StatusCode::INVALID_ARGUMENT);
  v1::EditRequest positions;
  positions.mutable_positions()->set_level(0);
  positions.mutable_positions()->add_indices(3);
  for (double v : {1e308, 0.0, 0.0}) positions.mutable_positions()->add_positions(v);
  EXPECT_EQ(status_of([&] { apply_edit(model, positions); }).error_code(),
            grpc::StatusCode::INVALID_ARGUMENT);
  // The same request a reasonable distance away is an edit like any other.
  positions.mutable_positions()->set_positions(0, model.level(0).positions[3].x() + 0.01);
  EXPECT_TRUE(status_of([&] { apply_edit(model, positions); }).ok());

  // A stream's live band factors are checked the same way (they would fail Draco's encoding).
  v1::StreamLevelsRequest stream;
  stream.add_band_factors(1e100);
  stream.add_band_factors(1e100);
  // Refused by the plan already, before any level is synthesized (check_band_reach).
  const Snapshot snapshot{outcome_->model, 1};
  EXPECT_EQ(status_of([&] {
              const StreamPlan plan = plan_stream(model, stream);
              stream_version(
                  "h1", snapshot, plan, [](const v1::StreamLevelsResponse&) { return true; },
                  [] { return false; });
            }).error_code(),
            grpc::StatusCode::INVALID_ARGUMENT);
}

// The registry keeps the version it had when an edit is refused: the refusal happens before
// install, and the stored model still streams.
TEST_F(HostileEdits, ARefusedEditLeavesTheStoredHierarchyStreamable) {
  Registry registry(Limits{});
  const std::string id = registry.add("h", *input_);
  registry.install(id, 0, outcome_->model);
  const Snapshot before = registry.snapshot(id);
  EXPECT_FALSE(
      status_of([&] { apply_edit(*before.model, test::translation_of_level0(1e300)); }).ok());
  const Snapshot after = registry.snapshot(id);
  EXPECT_EQ(after.version, before.version);
  EXPECT_EQ(after.model, before.model);
  const StreamPlan plan = plan_stream(*after.model, v1::StreamLevelsRequest{});
  EXPECT_TRUE(stream_version(
      id, after, plan, [](const v1::StreamLevelsResponse&) { return true; }, [] { return false; }));
}


// --- configuration ---------------------------------------------------------------------------

TEST(Configuration, ValidateRefusesUnusableLimitsWithTheSettingNamed) {
  EXPECT_NO_THROW(validate(Limits{}));
  const auto refused = [](const std::function<void(Limits&)>& change) {
    Limits limits;
    change(limits);
    try {
      validate(limits);
    } catch (const std::invalid_argument& e) {
      return std::string(e.what());
    }
    return std::string();
  };
  EXPECT_NE(refused([](Limits& l) { l.max_concurrent_streams = 0; }).find("stream"),
            std::string::npos);
  EXPECT_NE(refused([](Limits& l) { l.max_concurrent_streams = -1; }), "");
  EXPECT_NE(refused([](Limits& l) { l.max_follow_streams = 65; }).find("follower"),
            std::string::npos);
  EXPECT_NE(refused([](Limits& l) { l.max_message_bytes = std::size_t(4096) << 20; })
                .find("message"),
            std::string::npos);
  EXPECT_NE(refused([](Limits& l) { l.max_hierarchies = 0; }), "");
  EXPECT_NE(refused([](Limits& l) { l.max_tenant_bytes = 0; }).find("quota"), std::string::npos);
  // List pages by bytes: many hierarchies are no reason to refuse a start.
  EXPECT_EQ(refused([](Limits& l) { l.max_hierarchies = 100'000; }), "");
  EXPECT_NE(refused([](Limits& l) { l.memory_budget_bytes = 0; }), "");
  EXPECT_NE(refused([](Limits& l) { l.upload_idle_timeout = std::chrono::milliseconds(0); }), "");
}

// The server binary refuses bad flags with exit status 2 and a reason on stderr, before it
// listens (issue 17: --max-message-mb 4096 overflowed and refused every upload).
TEST(Configuration, TheServerRefusesBadFlagsAtStart) {
  const auto dir = std::filesystem::temp_directory_path() / "mps_hardening_flags";
  std::filesystem::create_directories(dir);
  const std::vector<std::vector<std::string>> bad = {
      {"--max-message-mb", "4096"},    {"--max-streams", "0"},  {"--max-streams", "-1"},
      {"--max-hierarchies", "0"},      {"--grace", "-1"},       {"--memory-budget-mb", "0"},
      {"--max-follow-streams", "100"}, {"--max-tenant-mb", "0"}};
  for (const auto& flags : bad) {
    std::vector<std::string> argv = {MPS_SERVER_BIN, "--listen", "127.0.0.1:0"};
    argv.insert(argv.end(), flags.begin(), flags.end());
    test::Child server(argv, (dir / "out").string(), (dir / "err").string());
    const int status = server.wait();
    EXPECT_EQ(status, 2) << flags[0] << " " << flags[1];
    EXPECT_EQ(test::slurp((dir / "out").string()).find("listening"), std::string::npos);
    EXPECT_FALSE(test::slurp((dir / "err").string()).empty()) << flags[0];
  }
}

// --- the memory budget -----------------------------------------------------------------------

TEST(MemoryBudget, ReservesBeforeTheWorkAndReleasesAfter) {
  MemoryBudget budget(1000);
  {
    MemoryBudget::Reservation a = budget.reserve(600, "a");
    EXPECT_EQ(budget.used(), 600u);
    const grpc::Status s = status_of([&] { budget.reserve(600, "an analysis of 7 points"); });
    EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
    EXPECT_NE(s.error_message().find("an analysis of 7 points"), std::string::npos);
    MemoryBudget::Reservation b = budget.reserve(400, "b");
    EXPECT_EQ(status_of([&] { b.grow(1, "c"); }).error_code(),
              grpc::StatusCode::RESOURCE_EXHAUSTED);
    MemoryBudget::Reservation moved = std::move(a);
    EXPECT_EQ(budget.used(), 1000u);
    moved.resize(100);  // an estimate corrected
    EXPECT_EQ(budget.used(), 500u);
    EXPECT_EQ(status_of([&] { budget.reserve(std::numeric_limits<std::size_t>::max(), "x"); })
                  .error_code(),
              grpc::StatusCode::RESOURCE_EXHAUSTED);
  }
  EXPECT_EQ(budget.used(), 0u);
}

// Stored hierarchies hold their bytes in the budget until deleted, and names are capped.
TEST(MemoryBudget, TheRegistryHoldsInputsAndModelsUntilDeleted) {
  Limits limits;
  limits.memory_budget_bytes = 1 << 20;
  Registry registry(limits);
  const PointSet sphere = test::sphere(2000);  // 96 KB of positions and normals
  const std::string id = registry.add("s", sphere);
  const std::size_t held = registry.budget().used();
  EXPECT_GE(held, 2000 * 2 * sizeof(Vec3));
  // A reservation for an analysis that does not fit is refused while the entry is held ...
  EXPECT_EQ(status_of([&] { registry.budget().reserve(limits.memory_budget_bytes - held + 1, "a"); })
                .error_code(),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
  registry.remove(id);
  EXPECT_EQ(registry.budget().used(), 0u);
  // ... names beyond the limit are INVALID_ARGUMENT, whatever the payload.
  EXPECT_EQ(status_of([&] { registry.add(std::string(limits.max_name_bytes + 1, 'n'), sphere); })
                .error_code(),
            grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_EQ(registry.budget().used(), 0u);
}

TEST(Streams, FollowersCannotTakeEverySlot) {
  Limits limits;
  limits.max_concurrent_streams = 3;
  limits.max_follow_streams = 1;
  Registry registry(limits);
  auto follower = registry.acquire_stream(true);
  EXPECT_EQ(status_of([&] { registry.acquire_stream(true); }).error_code(),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
  auto a = registry.acquire_stream(false);
  auto b = registry.acquire_stream(false);
  EXPECT_EQ(status_of([&] { registry.acquire_stream(false); }).error_code(),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
}

TEST_F(HostileEdits, DetailBitsAreCapped) {
  v1::StreamLevelsRequest stream;
  stream.set_mode(v1::TRANSFER_MODE_DETAILS);
  stream.mutable_quantization()->set_detail_bits(30);
  EXPECT_EQ(status_of([&] { plan_stream(*outcome_->model, stream); }).error_code(),
            grpc::StatusCode::INVALID_ARGUMENT);
  stream.mutable_quantization()->set_detail_bits(std::uint32_t(kMaxDetailBits));
  const StreamPlan plan = plan_stream(*outcome_->model, stream);
  EXPECT_LE(level_encoding_bytes(plan, outcome_->model->point_count(0), true),
            std::size_t(64) << 20);
}

// --- an in-process server on loopback --------------------------------------------------------

class InProcess : public ::testing::Test {
 protected:
  void start(const Limits& limits) {
    registry_ = std::make_unique<Registry>(limits);
    service_ = std::make_unique<MpsService>(*registry_);
    server_ = test::serve_on_loopback(*service_, &port_);
    ASSERT_NE(port_, 0);
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(port_),
                                   grpc::InsecureChannelCredentials());
    stub_ = v1::Mps::NewStub(channel_);
  }
  void TearDown() override {
    if (!server_) return;
    registry_->shutdown();
    server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(1));
    server_->Wait();
    EXPECT_TRUE(service_->wait_for_analyses(std::chrono::steady_clock::now() +
                                            std::chrono::seconds(30)));
  }
  static void deadline(grpc::ClientContext& context, double seconds) {
    context.set_deadline(std::chrono::system_clock::now() +
                         std::chrono::milliseconds(std::llround(seconds * 1000)));
  }
  // Uploads `points` whole; returns the status and the id.
  grpc::Status upload(const PointSet& points, const std::string& name, std::string* id) {
    grpc::ClientContext context;
    deadline(context, 30);
    v1::UploadResponse response;
    auto writer = stub_->Upload(&context, &response);
    const std::string payload =
        wire::encode_points(points, {.precision = wire::Precision::kFloat64});
    v1::UploadRequest header;
    header.mutable_header()->set_name(name);
    header.mutable_header()->set_total_bytes(payload.size());
    writer->Write(header);
    v1::UploadRequest chunk;
    chunk.set_chunk(payload);
    writer->Write(chunk);
    writer->WritesDone();
    const grpc::Status s = writer->Finish();
    if (id) *id = response.id();
    return s;
  }

  std::unique_ptr<Registry> registry_;
  std::unique_ptr<MpsService> service_;
  std::unique_ptr<grpc::Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::Mps::Stub> stub_;
  int port_ = 0;
};

// A slow-drip upload (a header, then nothing) is cancelled after the idle timeout, its thread
// and memory released; the server serves others meanwhile and after.
TEST_F(InProcess, ASlowDripUploadIsCancelledAndItsMemoryReleased) {
  Limits limits;
  // 2 s: long enough for this test to see the reservation before the idle timeout ends it at
  // load 15 too, and far below the call's deadline.
  limits.upload_idle_timeout = std::chrono::seconds(2);
  start(limits);
  grpc::ClientContext context;
  deadline(context, 120);
  v1::UploadResponse response;
  auto writer = stub_->Upload(&context, &response);
  v1::UploadRequest header;
  header.mutable_header()->set_name("drip");
  header.mutable_header()->set_total_bytes(1 << 20);
  ASSERT_TRUE(writer->Write(header));
  // What it claims is not held, only what arrived (issue 23; it was the claimed 1 MiB ahead):
  // once the server holds a 4 KiB chunk's bytes, it holds far less than the claim.
  v1::UploadRequest chunk;
  chunk.set_chunk(std::string(4096, 'x'));
  ASSERT_TRUE(writer->Write(chunk));
  EXPECT_TRUE(eventually([&] { return registry_->budget().used() >= std::size_t(4096); }));
  EXPECT_LT(registry_->budget().used(), std::size_t(256) << 10);
  std::string other;
  EXPECT_TRUE(upload(test::sphere(200), "other", &other).ok());
  const auto start = std::chrono::steady_clock::now();
  const grpc::Status s = writer->Finish();
  const double waited =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  EXPECT_TRUE(s.error_code() == grpc::StatusCode::CANCELLED ||
              s.error_code() == grpc::StatusCode::DEADLINE_EXCEEDED)
      << s.error_code() << " " << s.error_message();
  // The idle timeout (2 s) ended it, not the call's own deadline (120 s), whatever the load.
  EXPECT_LT(waited, 60.0);
  // Only the finished upload is held, once the handler has returned (the client learns of the
  // cancellation first).
  EXPECT_TRUE(eventually([&] { return registry_->budget().used() < std::size_t(1) << 20; }));
  EXPECT_EQ(registry_->list().size(), 1u);
}

TEST_F(InProcess, LongNamesAreRefusedAndListStaysSmall) {
  Limits limits;
  start(limits);
  std::string id;
  const grpc::Status s = upload(test::sphere(100), std::string(3 << 20, 'n'), &id);
  // gRPC's own 4 MiB receive limit or the name cap: either way no hierarchy is created.
  EXPECT_TRUE(s.error_code() == grpc::StatusCode::INVALID_ARGUMENT ||
              s.error_code() == grpc::StatusCode::RESOURCE_EXHAUSTED)
      << s.error_code();
  EXPECT_EQ(upload(test::sphere(100), std::string(limits.max_name_bytes + 1, 'n'), &id)
                .error_code(),
            grpc::StatusCode::INVALID_ARGUMENT);
  for (int i = 0; i < 8; ++i) {
    ASSERT_TRUE(upload(test::sphere(100), std::string(limits.max_name_bytes, 'a' + i), &id).ok());
  }
  grpc::ClientContext context;
  deadline(context, 10);
  v1::ListResponse list;
  ASSERT_TRUE(stub_->List(&context, v1::ListRequest{}, &list).ok());
  EXPECT_EQ(list.hierarchies_size(), 8);
  EXPECT_LE(list.ByteSizeLong(), 8 * kListEntryBytes);
}

// A page of List ends before its reply would pass the message limit, and the next page goes on
// from there: however many hierarchies a tenant holds, however long their names, every one is
// listed once.
TEST(ListPages, EndBeforeTheMessageLimitAndListEveryHierarchyOnce) {
  std::vector<EntryView> views(40);
  for (std::size_t i = 0; i < views.size(); ++i) {
    views[i].id = "h";  // appended: GCC 12's -Wrestrict false positive on "h" + std::string
    views[i].id += std::to_string(i + 1);
    views[i].name = std::string(4096, char('a' + i % 26));
    views[i].order = i + 1;
  }
  const std::size_t max_bytes = 20 << 10;
  v1::ListRequest request;
  request.set_page_size(1000);
  std::vector<std::string> seen;
  for (int page = 0; page < 40; ++page) {
    v1::ListResponse response;
    list_page(views, request, &response, max_bytes);
    EXPECT_LE(response.ByteSizeLong(), max_bytes);
    EXPECT_GE(response.hierarchies_size(), 1);
    for (const auto& h : response.hierarchies()) seen.push_back(h.id());
    if (response.next_page_token().empty()) break;
    request.set_page_token(response.next_page_token());
  }
  ASSERT_EQ(seen.size(), views.size());
  for (std::size_t i = 0; i < views.size(); ++i) EXPECT_EQ(seen[i], views[i].id);
}

// Two concurrent analyses that do not both fit the budget: one answers RESOURCE_EXHAUSTED at
// once instead of both overshooting it.
TEST_F(InProcess, ConcurrentAnalysesReserveBeforeTheyStart) {
  const PointSet input = test::height_field(60, 0.1);
  Limits limits;
  // Room for both inputs and one analysis's reservation, not two.
  limits.memory_budget_bytes = 2 * input.size() * 2 * sizeof(Vec3) +
                               estimated_analysis_bytes(input) + estimated_model_bytes(input) +
                               input.size() * 100;
  start(limits);
  std::string a, b;
  ASSERT_TRUE(upload(input, "a", &a).ok());
  ASSERT_TRUE(upload(input, "b", &b).ok());
  const auto analyze = [&](const std::string& id) {
    grpc::ClientContext context;
    deadline(context, 60);
    v1::AnalyzeRequest request;
    request.set_id(id);
    request.mutable_options()->set_levels(3);
    request.mutable_options()->set_min_level_points(100);
    auto reader = stub_->Analyze(&context, request);
    v1::AnalyzeResponse message;
    while (reader->Read(&message)) {
    }
    return reader->Finish();
  };
  // The first is held once it has reserved, so that the second runs while the first holds its
  // memory, however fast the machine (unheld, the first could end before the second starts).
  fault::Armed held("analysis.reserved=hold");
  grpc::Status first, second;
  std::thread t([&] { first = analyze(a); });
  EXPECT_TRUE(fault::wait_for_hits("analysis.reserved", 1, std::chrono::seconds(60)));
  second = analyze(b);
  EXPECT_LE(registry_->budget().used(), limits.memory_budget_bytes);
  fault::arm("");  // the first computes on
  t.join();
  EXPECT_TRUE(first.ok()) << first.error_message();
  EXPECT_EQ(second.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << second.error_message();
  EXPECT_LE(registry_->budget().used(), limits.memory_budget_bytes);
}

// A cancelled analysis answers CANCELLED at once and stops; a shutdown during one answers
// CANCELLED too, without waiting for gRPC's grace. Each analysis is held after its first
// progress report (fault point analysis.progress), so that it is computing when the deadline
// passes or the shutdown comes, however fast or slow the machine; the hold ends only when its
// call is abandoned.
TEST_F(InProcess, AnalysesAnswerCancellationAndShutdownAtOnce) {
  start(Limits{});
  std::string id;
  ASSERT_TRUE(upload(test::height_field(100, 0.1), "big", &id).ok());
  const auto analyze = [&](double seconds, double* took) {
    grpc::ClientContext context;
    deadline(context, seconds);
    v1::AnalyzeRequest request;
    request.set_id(id);
    const auto start = std::chrono::steady_clock::now();
    auto reader = stub_->Analyze(&context, request);
    v1::AnalyzeResponse message;
    while (reader->Read(&message)) {
    }
    const grpc::Status s = reader->Finish();
    *took = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    return s;
  };
  fault::Armed held("analysis.progress=hold");
  double took = 0;
  const grpc::Status expired = analyze(0.05, &took);
  EXPECT_EQ(expired.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
  EXPECT_LT(took, 20.0);  // the deadline's 0.05 s, not the held analysis (forever)
  // The server abandoned the call and its analysis stopped: nothing released the hold but that.
  EXPECT_TRUE(service_->wait_for_analyses(std::chrono::steady_clock::now() +
                                          std::chrono::seconds(60)));
  EXPECT_EQ(registry_->view(id).snapshot.version, 0u);

  fault::arm("analysis.progress=hold");
  grpc::Status during;
  std::thread t([&] { during = analyze(120, &took); });
  EXPECT_TRUE(fault::wait_for_hits("analysis.progress", 1, std::chrono::seconds(60)));
  // A grace of 30 s: a handler that answered only when gRPC cancels it would take all of it.
  const auto stop = std::chrono::steady_clock::now();
  registry_->shutdown();
  server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(30));
  server_->Wait();
  const double shutdown_s =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - stop).count();
  t.join();
  EXPECT_EQ(during.error_code(), grpc::StatusCode::CANCELLED) << during.error_message();
  EXPECT_LT(shutdown_s, 15.0);
  std::cerr << "shutdown during an analysis: " << shutdown_s << " s\n";
  server_.reset();
  EXPECT_TRUE(service_->wait_for_analyses(std::chrono::steady_clock::now() +
                                          std::chrono::seconds(60)));
}


// --- the real binary ------------------------------------------------------------------------

// SIGTERM while an analysis computes: its client gets CANCELLED (the proto's word for a
// shutdown), and the process is gone within --grace plus slack (issue 17: 4.3 s with --grace 1,
// answered UNAVAILABLE). The signal comes once the client has read the analysis's first progress
// message, and the server holds the analysis there (fault point analysis.progress): it is
// computing when the signal lands, however fast the machine. Held ("hold") it stops at the
// shutdown; stalled ("stall") it never looks at its cancellation, and the grace alone ends the
// process.
TEST(ServerProcess, SigtermDuringAnAnalysisAnswersCancelledWithinTheGrace) {
  for (const std::string action : {"hold", "stall"}) {
    SCOPED_TRACE(action);
    const auto dir = test::scratch_dir("sigterm-" + action);
    test::Server server(dir, {"--grace", "0.5"}, "server", false,
                        {"MPS_FAULT_POINTS=analysis.progress=" + action});
    test::Calls calls(server.address(), 60);
    std::string id;
    ASSERT_TRUE(calls.upload(test::height_field(100, 0.1), "big", &id).ok());
    grpc::ClientContext context;
    calls.deadline(context);
    v1::AnalyzeRequest request;
    request.set_id(id);
    auto reader = calls.stub().Analyze(&context, request);
    v1::AnalyzeResponse message;
    ASSERT_TRUE(reader->Read(&message) && message.has_progress());  // computing, held
    const auto start = std::chrono::steady_clock::now();
    const int status = server.stop(std::chrono::seconds(30));
    const double took =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    std::cerr << "SIGTERM during an analysis (" << action << "): the server exited after "
              << took << " s\n";
    EXPECT_EQ(status, 0);  // -1: still running after 30 s
    // The grace, the server's own 0.3 s past it, and 2.5 s for a loaded machine to run the
    // signal's thread and the exit (issue 17 took 4.3 s with --grace 1).
    EXPECT_LT(took, 0.5 + 0.3 + 2.5);
    if (action == "stall") {
      EXPECT_NE(server.process().err().find("not waited for"), std::string::npos)
          << server.process().err();
    }
    while (reader->Read(&message)) {
    }
    const grpc::Status s = reader->Finish();
    EXPECT_EQ(s.error_code(), grpc::StatusCode::CANCELLED)
        << s.error_code() << " " << s.error_message();
  }
}


// --store sqlite:PATH: what was acknowledged survives kill -9. Upload, analyse, deform, scale,
// then SIGKILL; after a restart the hierarchy is listed with its version and name, its levels
// fetch bit for bit as before, a deleted one stays deleted, and ids are not reused.
TEST(ServerProcess, AStoreKeepsEveryAcknowledgedChangeThroughKill9) {
  const auto dir = test::scratch_dir("store");
  const std::vector<std::string> store = {"--store", "sqlite:" + (dir / "mps.db").string()};
  const std::string model = (dir / "m.ply").string();
  write_point_set(model, test::height_field(60, 0.1));
  const auto file = [&](const std::string& name) { return (dir / name).string(); };
  std::string id, gone;
  {
    test::Server server(dir, store, "first");
    test::Client client(server, dir);
    id = client.ok({"upload", model, "--name", "kept"})["id"].str();
    client.ok({"analyze", id, "--levels", "3", "--min-points", "50"});
    client.ok({"deform", id, "--level", "0", "--transform", "1,0,0,0.1,0,1,0,0,0,0,1,0"});
    client.ok({"scale", id, "--factors", "1,2"});
    client.ok({"fetch", id, "--out", file("before.drc"), "--lossless"});
    client.ok({"fetch", id, "--level", "1", "--out", file("before1.drc"), "--lossless"});
    gone = client.ok({"upload", model})["id"].str();
    client.ok({"delete", gone});
    server.process().signal(SIGKILL);
    EXPECT_EQ(server.process().wait(), 128 + SIGKILL);
  }
  test::Server server(dir, store, "second");
  test::Client client(server, dir);
  const test::JsonValue list = client.ok({"list"})["hierarchies"];
  ASSERT_EQ(list.size(), 1u);
  EXPECT_EQ(list[0]["id"].str(), id);
  EXPECT_EQ(list[0]["name"].str(), "kept");
  EXPECT_EQ(list[0]["version"].integer(), 3);
  client.ok({"fetch", id, "--out", file("after.drc"), "--lossless"});
  client.ok({"fetch", id, "--level", "1", "--out", file("after1.drc"), "--lossless"});
  const std::string before = test::slurp(file("before.drc"));
  EXPECT_FALSE(before.empty());
  EXPECT_TRUE(before == test::slurp(file("after.drc")));
  EXPECT_TRUE(test::slurp(file("before1.drc")) == test::slurp(file("after1.drc")));
  const std::string next = client.ok({"upload", model})["id"].str();
  EXPECT_NE(next, id);
  EXPECT_NE(next, gone);
  // And an edit after the restart builds on the restored version.
  EXPECT_EQ(client.ok({"scale", id, "--factors", "1,1"})["version"].integer(), 4);
}

// --- issue 27: kill -9 during an add ---------------------------------------------------------------

// Starts an AddPoints of `scan` to `id` on `calls` and sends all of it (the answer not read).
std::unique_ptr<grpc::ClientWriter<v1::UploadRequest>> start_add(
    test::Calls& calls, grpc::ClientContext& context, const std::string& id, const PointSet& scan,
    v1::PointsChangeResponse* response) {
  calls.deadline(context);
  auto writer = calls.stub().AddPoints(&context, response);
  const std::string payload =
      wire::encode_points(scan, {.precision = wire::Precision::kFloat64});
  v1::UploadRequest message;
  message.mutable_header()->set_add_to(id);
  message.mutable_header()->set_total_bytes(payload.size());
  writer->Write(message);
  for (const std::string_view chunk : wire::split_chunks(payload, std::size_t(1) << 18)) {
    message.set_chunk(chunk.data(), chunk.size());
    writer->Write(message);
  }
  writer->WritesDone();
  return writer;
}

// A patch of points above the height field (whose z stays within +-0.1).
PointSet patch_above(std::size_t n, double z) {
  PointSet out;
  for (std::size_t i = 0; i < n; ++i) {
    for (std::size_t j = 0; j < n; ++j) {
      out.positions.emplace_back(-0.3 + 0.6 * double(i) / double(n - 1),
                                 -0.3 + 0.6 * double(j) / double(n - 1), z);
    }
  }
  return out;
}

// With --store sqlite, an acknowledged add and erase survive kill -9 bit for bit, and a kill -9
// in the middle of an add (held before its install by the fault point change.before_install, so
// the kill lands while it is surely unanswered, whatever the machine's speed) leaves the
// hierarchy as the last acknowledged version, which takes the next add as before.
TEST(ServerProcess, Kill9DuringAnAddLosesNothingAcknowledged) {
  const auto dir = test::scratch_dir("add-kill9");
  const std::vector<std::string> store = {"--store", "sqlite:" + (dir / "mps.db").string()};
  std::string id, acknowledged;
  std::uint64_t version = 0;
  {
    test::Server server(dir, store, "first");
    test::Calls calls(server.address(), 120);
    ASSERT_TRUE(calls.upload(test::height_field(40, 0.1), "room", &id).ok());
    ASSERT_TRUE(calls.analyze(id).ok());
    grpc::ClientContext context;
    v1::PointsChangeResponse added;
    auto writer = start_add(calls, context, id, patch_above(12, 0.5), &added);
    ASSERT_TRUE(writer->Finish().ok());
    v1::ErasePointsRequest erase;
    erase.set_id(id);
    erase.mutable_sphere()->mutable_center()->set_z(0.5);
    erase.mutable_sphere()->set_radius(0.1);
    grpc::ClientContext erase_context;
    calls.deadline(erase_context);
    v1::PointsChangeResponse erased;
    ASSERT_TRUE(calls.stub().ErasePoints(&erase_context, erase, &erased).ok());
    ASSERT_EQ(erased.version(), 3u);
    ASSERT_GT(erased.points_removed(), 0u);
    ASSERT_TRUE(calls.lossless(id, &acknowledged, &version).ok());
    ASSERT_EQ(version, 3u);
    server.process().signal(SIGKILL);  // at once after the acknowledgement
    server.process().wait();
  }
  {
    test::Server server(dir, store, "held", false,
                        {"MPS_FAULT_POINTS=change.before_install=hold"});
    test::Calls calls(server.address(), 120);
    std::string bytes;
    ASSERT_TRUE(calls.lossless(id, &bytes, &version).ok());
    EXPECT_EQ(version, 3u);
    EXPECT_TRUE(bytes == acknowledged) << "the acknowledged erase came back otherwise";
    grpc::ClientContext context;
    v1::PointsChangeResponse never;
    auto writer = start_add(calls, context, id, patch_above(12, -0.5), &never);
    server.process().signal(SIGKILL);  // the add sent, not answered (held before its install)
    server.process().wait();
    EXPECT_FALSE(writer->Finish().ok());
  }
  test::Server server(dir, store, "after");
  test::Calls calls(server.address(), 120);
  std::string bytes;
  ASSERT_TRUE(calls.lossless(id, &bytes, &version).ok());
  EXPECT_EQ(version, 3u);
  EXPECT_TRUE(bytes == acknowledged) << "the unacknowledged add changed the hierarchy";
  grpc::ClientContext context;
  v1::PointsChangeResponse added;
  auto writer = start_add(calls, context, id, patch_above(12, -0.5), &added);
  ASSERT_TRUE(writer->Finish().ok());
  EXPECT_EQ(added.version(), 4u);
}

}  // namespace
}  // namespace mps::server
