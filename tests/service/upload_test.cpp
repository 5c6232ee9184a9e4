// Uploads (issue 23): the rule of what times an upload (the payload's arrival, not the server's
// work after it), an upload cancelled before its reply leaving nothing behind, the bound on a
// tenant's uploads in flight and on slow ones, and what an upload holds of the memory budget.
// An in-process server, called through the generated stub; every case is made to happen by the
// test (a hook that holds the handler, writes the test paces), not by the machine's speed.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <sqlite3.h>
#include <unistd.h>

#include <algorithm>
#include <filesystem>
#include <atomic>
#include <cstring>
#include <optional>
#include <chrono>
#include <future>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "calls.h"
#include "fault_points.h"
#include "logic.h"
#include "mps/error.h"
#include "mps/io.h"
#include "ply_stream.h"
#include "mps/v1/mps.grpc.pb.h"
#include "registry.h"
#include "service.h"
#include "store.h"
#include "shapes.h"
#include "upload_server.h"
#include "upload_store_suite.h"

namespace mps::server {
namespace {

using namespace std::chrono_literals;

Limits quick_limits() {
  Limits limits;
  limits.upload_idle_timeout = 200ms;
  limits.upload_min_rate = 0;
  return limits;
}

// --- the upload rule ---------------------------------------------------------------------------

// The timeouts hold while the payload arrives: the server's own work after the last chunk (held
// here for five idle timeouts, as a slow store or a large decode would) is not the client's to be
// timed, and the upload is acknowledged. Before, the watchdog went on and cancelled the call while
// the handler stored the hierarchy: CANCELLED, yet kept.
TEST(UploadRule, TheServersWorkAfterTheLastChunkIsNotTimed) {
  Uploads server(quick_limits());
  // Five idle timeouts (5 x 200 ms) after the upload is stored, before the reply.
  const fault::Armed armed("upload.stored=pause(1000)");
  std::string id;
  const grpc::Status status = server.upload(test::sphere(2000), kAlice, &id);
  EXPECT_TRUE(status.ok()) << status.error_code() << " " << status.error_message();
  EXPECT_EQ(fault::hits("upload.stored"), 1u);
  EXPECT_FALSE(id.empty());
  EXPECT_EQ(server.listed(), 1);
}

// A client that gives up before the reply (cancels, or its deadline passes) while the server
// stores its upload: it sees an error, and the hierarchy it will never learn the id of is removed.
TEST(UploadRule, AnUploadCancelledBeforeItsReplyLeavesNothingBehind) {
  Uploads server(quick_limits());
  // Held after the store, until the client's cancellation reaches the server.
  fault::Armed armed("upload.stored=hold");
  grpc::ClientContext context;
  Uploads::prepare(context, kAlice);
  auto done = std::async(std::launch::async, [&] {
    return server.upload(test::sphere(2000), kAlice, nullptr, &context);
  });
  ASSERT_TRUE(fault::wait_for_hits("upload.stored", 1, 60s));
  EXPECT_EQ(server.registry().list("alice").size(), 1u);  // stored, not acknowledged yet
  context.TryCancel();
  const grpc::Status status = done.get();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::CANCELLED) << status.error_message();
  // The handler removes it once it sees the cancellation (it may still be doing so).
  ASSERT_TRUE(server.wait_for_uploads("alice", 0));  // the handler has returned
  EXPECT_EQ(server.listed(), 0);
  // The next upload is stored as usual.
  fault::arm("");
  EXPECT_TRUE(server.upload(test::sphere(2000)).ok());
  EXPECT_EQ(server.listed(), 1);
}

// The same with a deadline that passes while the handler is held: DEADLINE_EXCEEDED, and nothing
// kept. The deadline is 3 s for a payload of 96 KB on loopback, so the point is reached (the test
// checks that it was): the case is the hold, not the machine's speed.
TEST(UploadRule, AnUploadWhoseDeadlinePassesBeforeItsReplyLeavesNothingBehind) {
  Uploads server(quick_limits());
  const fault::Armed armed("upload.stored=hold");
  grpc::ClientContext context;
  Uploads::prepare(context, kAlice, 3s);
  const grpc::Status status = server.upload(test::sphere(2000), kAlice, nullptr, &context);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED) << status.error_message();
  ASSERT_TRUE(server.wait_for_uploads("alice", 0));  // the handler has returned
  EXPECT_EQ(fault::hits("upload.stored"), 1u);
  EXPECT_EQ(server.listed(), 0);
}

// --- the header --------------------------------------------------------------------------------

// A name with a control character is refused as soon as the header is read, with Registry::add's
// own INVALID_ARGUMENT and message: the client has sent its header only and holds the stream
// open, so the answer cannot come from the end of the upload (before the fix this call waited for
// a payload, the idle timeout of an hour, until its deadline: DEADLINE_EXCEEDED).
TEST(UploadHeader, AControlCharacterInTheNameIsRefusedBeforeAnyChunk) {
  Limits limits;
  limits.upload_idle_timeout = 3600s;
  limits.upload_timeout = 3600s;
  limits.upload_min_rate = 0;
  Uploads server(limits);
  const std::string name = "evil\x1b[2J";
  grpc::Status expected;
  try {
    check_name_characters(name);
  } catch (...) {
    expected = to_status(std::current_exception());
  }
  ASSERT_EQ(expected.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  grpc::ClientContext context;
  Uploads::prepare(context, kAlice, 30s);
  v1::UploadResponse response;
  auto writer = server.stub().Upload(&context, &response);
  v1::UploadRequest header;
  header.mutable_header()->set_name(name);
  header.mutable_header()->set_total_bytes(1 << 20);
  writer->Write(header);
  // No chunk and no WritesDone: only a refusal of the header itself ends this call.
  const grpc::Status status = writer->Finish();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << status.error_message();
  EXPECT_EQ(status.error_message(), expected.error_message());
  EXPECT_NE(status.error_message().find("control character"), std::string::npos);
  EXPECT_EQ(server.listed(), 0);
}

// --- slow uploads --------------------------------------------------------------------------------

// Each upload holds a thread while it arrives: a tenant may have max_tenant_uploads in flight, the
// next answers RESOURCE_EXHAUSTED naming the limit, and another tenant uploads meanwhile. Before,
// 255 dripping uploads of one tenant took every thread from every other tenant.
TEST(UploadLimits, ATenantHasAtMostMaxTenantUploadsInFlight) {
  Limits limits;
  limits.max_tenant_uploads = 2;
  limits.upload_min_rate = 0;
  Uploads server(limits);
  std::vector<std::unique_ptr<OpenUpload>> open;
  for (int i = 0; i < 2; ++i) {
    open.push_back(std::make_unique<OpenUpload>(server.stub(), kAlice, 1000));
  }
  ASSERT_TRUE(server.wait_for_uploads("alice", 2));
  const grpc::Status refused = server.upload(test::sphere(500), kAlice);
  EXPECT_EQ(refused.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << refused.error_message();
  EXPECT_EQ(info_of(refused).reason(), v1::ErrorInfo::LIMIT_EXCEEDED);
  EXPECT_EQ(info_of(refused).limit(), "max-tenant-uploads");
  EXPECT_EQ(info_of(refused).limit_value(), 2u);
  std::cerr << "refused: " << refused.error_message() << "\n";
  // Another tenant is not held up.
  EXPECT_TRUE(server.upload(test::sphere(500), kBob).ok());
  // The open ones end (an empty payload is refused, and frees the slot all the same).
  for (auto& upload : open) {
    EXPECT_EQ(upload->finish().error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  }
  ASSERT_TRUE(server.wait_for_uploads("alice", 0));
  EXPECT_TRUE(server.upload(test::sphere(500), kAlice).ok());
}

// An upload that trickles in, never idle for the idle timeout but under the minimum rate over a
// window of it, is cancelled then, not after --upload-timeout.
TEST(UploadLimits, AnUploadUnderTheMinimumRateIsCancelled) {
  Limits limits;
  limits.upload_idle_timeout = 1s;
  limits.upload_min_rate = 1 << 10;
  Uploads server(limits);
  OpenUpload upload(server.stub(), kAlice, 1 << 20);
  const auto start = std::chrono::steady_clock::now();
  // 10 bytes every 20 ms: 500 bytes a second, never idle for 1 s.
  const std::string drip(10, 'x');
  while (std::chrono::steady_clock::now() - start < 60s && upload.send(drip)) {
    std::this_thread::sleep_for(20ms);
  }
  const grpc::Status status = upload.finish();
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  // The watchdog cancels the call (the only way to end a blocked Read): the client sees
  // CANCELLED, the server's log says why. Never idle for 1 s, it was the rate that ended it.
  EXPECT_EQ(status.error_code(), grpc::StatusCode::CANCELLED) << status.error_message();
  EXPECT_LT(seconds, 60);
  EXPECT_TRUE(server.wait_for_uploads("alice", 0));
  std::cerr << "cancelled after " << seconds << " s: " << status.error_message() << "\n";
  // An upload at a normal pace meets the minimum.
  EXPECT_TRUE(server.upload(test::sphere(20000)).ok());
}

// --- the memory budget ---------------------------------------------------------------------------

// Uploads that claim 512 MiB and send a few bytes hold those bytes of the budget, not what they
// claim (before: 16 MiB each from the first byte), and a legitimate upload fits meanwhile.
TEST(UploadBudget, UploadsThatClaimMuchAndSendLittleHoldWhatTheySent) {
  Limits limits;
  limits.memory_budget_bytes = std::size_t(40) << 20;
  limits.upload_min_rate = 0;
  limits.max_tenant_uploads = 8;
  Uploads server(limits);
  const std::size_t before = server.registry().budget().used();
  std::vector<std::unique_ptr<OpenUpload>> open;
  for (int i = 0; i < 3; ++i) {
    open.push_back(std::make_unique<OpenUpload>(server.stub(), kAlice, std::size_t(512) << 20));
    open.back()->send(std::string(100, 'x'));
  }
  // Every chunk has been read (and reserved) on the server.
  const auto end = std::chrono::steady_clock::now() + 30s;
  while (server.registry().budget().used() < before + 300 &&
         std::chrono::steady_clock::now() < end) {
    std::this_thread::sleep_for(5ms);
  }
  const std::size_t held = server.registry().budget().used() - before;
  std::cerr << "3 uploads claiming 512 MiB, 100 bytes sent each, hold " << held << " bytes\n";
  EXPECT_GE(held, 300u);
  EXPECT_LE(held, 3u * 1024);
  // A real upload of 4.8 MB (about 20 MiB at its peak) fits beside them.
  EXPECT_TRUE(server.upload(test::sphere(100000), kBob).ok());
  for (auto& upload : open) upload->context.TryCancel();
}

// What an upload holds at its peak (payload, the decoder's copy and the points it makes) is
// reserved before the decoding: an upload whose peak would not fit is refused, holding nothing
// after, rather than taking the server past its budget; the same upload fits a larger budget.
TEST(UploadBudget, AnUploadWhosePeakWouldNotFitIsRefused) {
  const PointSet points = test::sphere(200000);  // 9.6 MB of float64 Draco
  for (const std::size_t budget_mb : {28, 64}) {
    SCOPED_TRACE(std::to_string(budget_mb) + " MiB");
    Limits limits;
    limits.memory_budget_bytes = budget_mb << 20;
    Uploads server(limits);
    const grpc::Status status = server.upload(points);
    if (budget_mb == 28) {
      EXPECT_EQ(status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED)
          << status.error_message();
      EXPECT_EQ(info_of(status).limit(), "memory-budget-mb");
      std::cerr << "refused: " << status.error_message() << "\n";
      EXPECT_EQ(server.listed(), 0);
    } else {
      EXPECT_TRUE(status.ok()) << status.error_message();
      EXPECT_EQ(server.listed(), 1);
    }
    ASSERT_TRUE(server.wait_for_uploads("alice", 0));
    // Nothing of the upload itself is held after it (only the stored input, if it was stored).
    const std::size_t input = status.ok() ? points.size() * 2 * sizeof(Vec3) : 0;
    EXPECT_EQ(server.registry().budget().used(), input);
  }
}

// --- uploads stored as they arrive ----------------------------------------------------------------

INSTANTIATE_TEST_SUITE_P(Sqlite, StoredUploads, ::testing::Values("sqlite"),
                         [](const auto& info) { return info.param; });

// A binary PLY with a list element before its vertices and faces after them, big endian; with
// `red`, a vertex property beyond positions and normals (an attribute core's reader keeps).
std::string ply_with_other_elements(const PointSet& points, bool red = false) {
  std::string out =
      "ply\nformat binary_big_endian 1.0\ncomment made by upload_test\nelement meta 2\n"
      "property list uchar int idx\nelement vertex " + std::to_string(points.size()) +
      "\nproperty double x\nproperty double y\nproperty double z\n" +
      std::string(red ? "property uchar red\n" : "") +
      "property double nx\nproperty double ny\nproperty double nz\nelement face 1\n"
      "property list uchar int vertex_indices\nend_header\n";
  const auto put = [&](auto v) {
    char raw[sizeof v];
    std::memcpy(raw, &v, sizeof v);
    std::reverse(raw, raw + sizeof v);  // big endian (the test machine is little endian)
    out.append(raw, sizeof v);
  };
  for (std::uint8_t n : {std::uint8_t(3), std::uint8_t(0)}) {
    put(n);
    for (int i = 0; i < n; ++i) put(std::int32_t(i));
  }
  for (std::size_t i = 0; i < points.size(); ++i) {
    for (int c = 0; c < 3; ++c) put(double(points.positions[i][c]));
    if (red) put(std::uint8_t(7));
    for (int c = 0; c < 3; ++c) put(double(points.normals[i][c]));
  }
  put(std::uint8_t(3));
  for (std::int32_t v : {0, 1, 2}) put(v);
  return out;
}

// The stream reads what core's reader reads, bit for bit, however the payload is cut into
// messages (one byte at a time included), in batches of the size asked for.
TEST(PlyStream, ReadsWhatCoresReaderReadsWhereverTheMessagesEnd) {
  const PointSet points = test::sphere(300);
  const std::string ply = ply_with_other_elements(points);
  const PointSet expected = read_point_set(std::string_view(ply), FileFormat::kPly);
  ASSERT_EQ(expected.size(), 300u);
  for (const std::size_t cut : {std::size_t(1), std::size_t(5), std::size_t(61), ply.size()}) {
    bool complete = false;
    std::optional<PlyLayout> layout = read_ply_layout(ply, &complete);
    ASSERT_TRUE(complete);
    ASSERT_TRUE(layout);
    const std::size_t body = layout->body_offset;
    PointSet read;
    std::vector<std::size_t> batches;
    PlyStream stream(std::move(*layout), 64, [&](PointSet& batch) {
      batches.push_back(batch.size());
      read.positions.insert(read.positions.end(), batch.positions.begin(), batch.positions.end());
      read.normals.insert(read.normals.end(), batch.normals.begin(), batch.normals.end());
    });
    for (std::size_t at = body; at < ply.size(); at += cut) {
      stream.feed(std::string_view(ply).substr(at, cut));
    }
    stream.finish();
    EXPECT_EQ(batches, (std::vector<std::size_t>{64, 64, 64, 64, 44})) << cut;
    EXPECT_TRUE(read.positions == expected.positions) << cut;
    // Core's reader normalizes normals; the upload's checks do too (not the stream).
    ASSERT_EQ(read.normals.size(), expected.normals.size());
  }
}

// A truncated body is refused at the end, as core's reader refuses it; a header the stream does
// not take is left to core's reader.
TEST(PlyStream, ATruncatedBodyIsRefusedAndOtherHeadersAreLeftToCoresReader) {
  const std::string ply = ply_with_other_elements(test::sphere(100));
  bool complete = false;
  std::optional<PlyLayout> layout = read_ply_layout(ply, &complete);
  ASSERT_TRUE(layout);
  const std::size_t body = layout->body_offset;
  PlyStream stream(std::move(*layout), 64, [](PointSet&) {});
  stream.feed(std::string_view(ply).substr(body, ply.size() - body - 3));
  EXPECT_THROW(stream.finish(), InvalidInput);

  EXPECT_FALSE(read_ply_layout("ply\nformat binary_little_endian 1.0\nelem", &complete));
  EXPECT_FALSE(complete);
  // A vertex property beyond x y z nx ny nz is an attribute (issue 26), and ascii is read too:
  // both are streamed now (streamed_upload_test compares them with core's reader).
  EXPECT_TRUE(read_ply_layout(ply_with_other_elements(test::sphere(10), true), &complete));
  EXPECT_TRUE(complete);
  const std::string ascii = encode_ply(test::sphere(20), {.binary = false});
  EXPECT_TRUE(read_ply_layout(ascii, &complete));
  EXPECT_TRUE(complete);
  EXPECT_FALSE(read_ply_layout("ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
                               "property float x\nproperty float y\nend_header\n",
                               &complete));
  EXPECT_TRUE(complete);
  // "end_header" inside a comment is not the header's end: core's reader reads that one.
  EXPECT_FALSE(read_ply_layout("ply\nformat binary_little_endian 1.0\ncomment no end_header\n"
                               "element vertex 3\nproperty float x\nproperty float y\n"
                               "property float z\nend_header\n",
                               &complete));
}

// Chunks a crashed SQLite server left (an upload under way: no hierarchy row) are removed when the
// store is opened again; a committed hierarchy's stay.
TEST(StoredUploadsAfterACrash, OrphanChunksGoWhenTheSqliteStoreOpens) {
  const std::filesystem::path dir = std::filesystem::temp_directory_path() /
                                    ("mps-orphan-chunks-" + std::to_string(getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string path = (dir / "mps.db").string();
  {
    const std::unique_ptr<Store> store = open_store("sqlite:" + path);
    store->put_input({"h1", "kept", 1, 0, "alice"}, test::sphere(100), {});
  }
  sqlite3* db = nullptr;
  ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
  ASSERT_EQ(sqlite3_exec(db, "INSERT INTO input_chunks(id, seq, data) VALUES('h2', 0, x'00'), "
                             "('h2', 1, x'00')",
                         nullptr, nullptr, nullptr),
            SQLITE_OK);
  sqlite3_close(db);
  const std::unique_ptr<Store> store = open_store("sqlite:" + path);
  EXPECT_EQ(store->input_chunk_rows(), 1u);  // h1's one chunk
  EXPECT_EQ(store->load_input("h1").size(), 100u);
  std::filesystem::remove_all(dir);
}

// Without a store, and for Draco, the payload is read whole as before.
TEST(StoredUploadsNotTaken, APlyUploadWithoutAStoreIsAddedAsBefore) {
  Uploads server(quick_limits());
  const std::string ply = encode_ply(test::sphere(2000), {.binary = true});
  std::string id;
  ASSERT_TRUE(server.send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, &id).ok());
  EXPECT_EQ(server.registry().view(id).input->size(), 2000u);
}

}  // namespace
}  // namespace mps::server
