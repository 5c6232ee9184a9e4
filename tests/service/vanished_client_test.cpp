// Clients that vanish (issue 17 §3): a client process killed mid-upload, mid-analysis or
// mid-stream releases what its call held, its stream slot and its memory budget reservations, so
// that the next client is admitted. The server runs in this process (its budget is read
// directly); the vanishing client is a process of its own (vanishing_client.cpp), killed with
// SIGKILL, so that its connection closes as a crashed client's does.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <chrono>
#include <filesystem>
#include <functional>
#include <memory>
#include <string>
#include <thread>

#include "analysed.h"
#include "calls.h"
#include "fault_points.h"
#include "harness.h"
#include "logic.h"
#include "registry.h"
#include "service.h"
#include "shapes.h"

namespace mps::server {
namespace {

using Clock = std::chrono::steady_clock;

// Polls `done` every 20 ms for up to `seconds`.
bool eventually(const std::function<bool()>& done, double seconds) {
  const auto end = Clock::now() + std::chrono::milliseconds(std::llround(seconds * 1000));
  while (Clock::now() < end) {
    if (done()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  return done();
}

class VanishedClient : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    const test::AnalysedModel& shared = test::analysed_height_field(120);
    input_ = &shared.input;
    outcome_ = &shared.outcome;
  }

  void SetUp() override {
    Limits limits;
    limits.max_concurrent_streams = 1;  // a vanished stream that kept its slot shuts out the next
    limits.max_follow_streams = 1;
    registry_ = std::make_unique<Registry>(limits);
    service_ = std::make_unique<MpsService>(*registry_);
    grpc::ServerBuilder builder;
    int port = 0;
    builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    builder.RegisterService(service_.get());
    server_ = builder.BuildAndStart();
    ASSERT_NE(port, 0);
    address_ = "127.0.0.1:" + std::to_string(port);
    calls_ = std::make_unique<test::Calls>(address_, 10);
    dir_ = test::scratch_dir(::testing::UnitTest::GetInstance()->current_test_info()->name());
  }
  void TearDown() override {
    registry_->shutdown();
    server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(1));
    server_->Wait();
    EXPECT_TRUE(service_->wait_for_analyses(Clock::now() + std::chrono::seconds(60)));
  }

  // The analysed model, installed as version 1.
  std::string analysed() {
    const std::string id = registry_->add("model", *input_);
    registry_->install(id, 0, outcome_->model);
    return id;
  }

  // Starts a vanishing client and waits until its call is under way.
  std::unique_ptr<test::Child> vanishing(const std::vector<std::string>& args) {
    std::vector<std::string> argv = {MPS_VANISHING_CLIENT_BIN, address_};
    argv.insert(argv.end(), args.begin(), args.end());
    const std::string stem = (dir_ / ("client-" + args[0])).string();
    auto child = std::make_unique<test::Child>(argv, stem + ".out", stem + ".err");
    const bool started = eventually(
        [&] { return child->out().find("ready") != std::string::npos || child->wait_for(
                  std::chrono::milliseconds(0)) >= 0; },
        60);
    EXPECT_TRUE(started && child->out().find("ready") != std::string::npos)
        << "the vanishing client did not get its call under way: " << child->err();
    return child;
  }

  // A stream of `id` from this process: admitted, or RESOURCE_EXHAUSTED while the slot is held.
  grpc::Status stream(const std::string& id) {
    std::string levels;
    return calls_->lossless(id, &levels);
  }

  static const PointSet* input_;
  static const AnalysisOutcome* outcome_;
  std::unique_ptr<Registry> registry_;
  std::unique_ptr<MpsService> service_;
  std::unique_ptr<grpc::Server> server_;
  std::string address_;
  std::unique_ptr<test::Calls> calls_;
  std::filesystem::path dir_;
};
const PointSet* VanishedClient::input_ = nullptr;
const AnalysisOutcome* VanishedClient::outcome_ = nullptr;

TEST_F(VanishedClient, MidUploadReleasesTheUploadsReservation) {
  const std::size_t before = registry_->budget().used();
  auto client = vanishing({"upload"});
  // Held once the server has read what the client wrote ("ready" comes when the client's writes
  // were handed to its transport, not when the server read them): at least the 1 MiB sent.
  EXPECT_TRUE(eventually(
      [&] { return registry_->budget().used() >= before + (std::size_t(1) << 20); }, 60))
      << registry_->budget().used() << " bytes held, " << before << " before";
  client->signal(SIGKILL);
  client->wait();
  EXPECT_TRUE(eventually([&] { return registry_->budget().used() == before; }, 10))
      << registry_->budget().used() << " bytes held, " << before << " before";
  EXPECT_TRUE(registry_->list().empty());
  std::string id;
  EXPECT_TRUE(calls_->upload(test::sphere(500), "next", &id).ok());
}

TEST_F(VanishedClient, MidAnalysisStopsItAndReleasesItsMemoryAndTheWriterLock) {
  // Killed after its first progress message, while the server holds the analysis there (fault
  // point analysis.progress, released when the call is abandoned): the analysis cannot end and
  // install before the server learns the client is gone, however fast the machine.
  const PointSet big = test::height_field(100, 0.1);
  std::string id;
  ASSERT_TRUE(calls_->upload(big, "big", &id).ok());
  const std::size_t before = registry_->budget().used();
  fault::Armed held("analysis.progress=hold");
  auto client = vanishing({"analyze", id});
  EXPECT_GE(registry_->budget().used(), before + estimated_analysis_bytes(big));
  client->signal(SIGKILL);
  client->wait();
  const auto killed = Clock::now();
  // The call is abandoned at once; the analysis stops at the core's next progress report.
  EXPECT_TRUE(eventually([&] { return registry_->budget().used() == before; }, 60))
      << registry_->budget().used() << " bytes held, " << before << " before";
  std::cerr << "memory released "
            << std::chrono::duration<double>(Clock::now() - killed).count()
            << " s after the client was killed\n";
  // Nothing was installed, and the writer lock is free: an edit answers (not analysed).
  EXPECT_EQ(registry_->view(id).snapshot.version, 0u);
  v1::EditRequest edit;
  edit.set_id(id);
  edit.mutable_band_scaling()->add_factors(2);
  test::Calls quick(address_, 30);  // a writer lock still held would make it wait it out
  EXPECT_EQ(quick.edit(edit).error_code(), grpc::StatusCode::FAILED_PRECONDITION);
}

TEST_F(VanishedClient, MidStreamReleasesTheSlotAndTheEncodingsReservation) {
  const std::string id = analysed();
  const std::size_t before = registry_->budget().used();
  auto client = vanishing({"stream", id});
  // Its receive window is full: the stream holds the only slot.
  EXPECT_EQ(stream(id).error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_GT(registry_->budget().used(), before);
  client->signal(SIGKILL);
  client->wait();
  EXPECT_TRUE(eventually([&] { return stream(id).ok(); }, 10)) << "the slot stayed taken";
  EXPECT_TRUE(eventually([&] { return registry_->budget().used() == before; }, 10));
}

TEST_F(VanishedClient, AVanishedFollowerReleasesItsSlot) {
  const std::string id = analysed();
  auto client = vanishing({"follow", id});
  EXPECT_EQ(stream(id).error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  client->signal(SIGKILL);
  client->wait();
  EXPECT_TRUE(eventually([&] { return stream(id).ok(); }, 10)) << "the slot stayed taken";
}

}  // namespace
}  // namespace mps::server
