#pragma once
// Uploads stored as they arrive (issue 29), on each store backend: a binary PLY upload is written
// in chunks and listed once committed, as is an ascii one with attributes; a failure in the
// middle of its chunks, a client's cancel while they are written, and one just before the commit
// leave no hierarchy and no chunk; an input stored whole by an older server still loads.
// upload_test instantiates it on SQLite, cluster_test on its PostgreSQL (set
// stored_upload_postgres_url there). Every moment is a fault point the test arms, never the
// machine's speed.

#include <gtest/gtest.h>
#include <sqlite3.h>
#include <unistd.h>

#include <filesystem>
#include <functional>
#include <future>
#include <memory>
#include <string>

#include "fault_points.h"
#include "mps/io.h"
#include "postgres_session.h"
#include "sealed.h"
#include "shapes.h"
#include "store.h"
#include "store_records.h"
#include "upload_server.h"

namespace mps::server {

/// The PostgreSQL store's URL (cluster_test sets it); unset, the "postgresql" cases skip.
inline std::function<std::string()> stored_upload_postgres_url;

class StoredUploads : public ::testing::TestWithParam<std::string> {
 protected:
  void SetUp() override {
    if (GetParam() == "postgresql") {
      if (!stored_upload_postgres_url) GTEST_SKIP() << "no PostgreSQL (see cluster_test)";
      url_ = stored_upload_postgres_url();
      store_ = open_store(url_);
    } else {
      static int made = 0;
      dir_ = std::filesystem::temp_directory_path() /
             ("mps-stored-uploads-" + std::to_string(getpid()) + "-" + std::to_string(++made));
      std::filesystem::remove_all(dir_);
      std::filesystem::create_directories(dir_);
      path_ = (dir_ / "mps.db").string();
      store_ = open_store("sqlite:" + path_);
    }
    chunks_before_ = store_->input_chunk_rows();
  }
  void TearDown() override {
    store_.reset();
    if (!dir_.empty()) std::filesystem::remove_all(dir_);
  }

  static Limits limits() {
    Limits l;
    l.upload_idle_timeout = 60s;
    l.upload_min_rate = 0;
    l.upload_chunk_points = 1000;  // 5 chunks of the 5,000 points below
    return l;
  }
  // 5,000 points with normals as binary float64 PLY, and what core's reader reads of it.
  static std::string payload() {
    return encode_ply(test::sphere(5000), {.binary = true, .double_precision = true});
  }
  // Hierarchies of alice the store holds.
  std::size_t stored_for_alice() {
    std::size_t n = 0;
    for (const StoredEntry& e : store_->list()) n += e.tenant == "alice";
    return n;
  }
  std::uint64_t chunks_added() { return store_->input_chunk_rows() - chunks_before_; }

  // Inserts a hierarchy row as a server before chunks (schema 3) wrote it: the input whole.
  void insert_whole_input(const std::string& id, const PointSet& points) {
    const std::string record = encode_input(points);
    if (GetParam() == "postgresql") {
      pg::Connection c(url_);
      c.exec("INSERT INTO hierarchies(id, ord, name, input, tenant) VALUES($1, "
             "nextval('hierarchy_order'), 'old', $2, 'alice')",
             pg::Params().text(id).bytes(record));
      return;
    }
    store_.reset();  // the file as an older server left it, then opened again
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(path_.c_str(), &db), SQLITE_OK);
    sqlite3_stmt* stmt = nullptr;
    ASSERT_EQ(sqlite3_prepare_v2(db,
                                 "INSERT INTO hierarchies(id, ord, name, input, tenant) "
                                 "VALUES(?, 900, 'old', ?, 'alice')",
                                 -1, &stmt, nullptr),
              SQLITE_OK);
    const std::string sealed = seal(record);
    sqlite3_bind_text(stmt, 1, id.c_str(), -1, SQLITE_TRANSIENT);
    sqlite3_bind_blob(stmt, 2, sealed.data(), int(sealed.size()), SQLITE_TRANSIENT);
    EXPECT_EQ(sqlite3_step(stmt), SQLITE_DONE);
    sqlite3_finalize(stmt);
    sqlite3_close(db);
    store_ = open_store("sqlite:" + path_);
  }

  std::string url_;
  std::filesystem::path dir_;
  std::string path_;
  std::unique_ptr<Store> store_;
  std::uint64_t chunks_before_ = 0;
};

// Small messages (7,000 bytes), so that vertices are cut between messages.
constexpr std::size_t kSmallMessages = 7000;

TEST_P(StoredUploads, ABinaryPlyIsStoredInChunksAndListedOnceCommitted) {
  Uploads server(limits(), store_.get());
  const std::string ply = payload();
  std::string id;
  const grpc::Status status =
      server.send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, &id, nullptr, kSmallMessages);
  ASSERT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(server.listed(), 1);
  EXPECT_EQ(chunks_added(), 5u);
  // Read back chunk by chunk, it is what core's reader reads of the payload, bit for bit.
  const PointSet expected = read_point_set(std::string_view(ply), FileFormat::kPly);
  int chunks = 0;
  store_->read_input(id, [&](PointSet chunk) {
    EXPECT_EQ(chunk.size(), 1000u);
    ++chunks;
  });
  EXPECT_EQ(chunks, 5);
  const PointSet loaded = store_->load_input(id);
  ASSERT_EQ(loaded.size(), expected.size());
  EXPECT_TRUE(loaded.positions == expected.positions);
  EXPECT_TRUE(loaded.normals == expected.normals);
  // Info, from the summary written at the commit and then from the input read on first use.
  const EntryView view = server.registry().view(id);
  ASSERT_TRUE(view.input);
  EXPECT_EQ(view.input->size(), 5000u);
  EXPECT_EQ(view.stored_bytes, store_->find(id)->stored_bytes);
  server.registry().remove(id);
  EXPECT_EQ(chunks_added(), 0u);
}

// An ascii PLY with attributes (colour and intensity) is stored as it arrives too (issue 29):
// its chunks carry the channels, and it reads back as core's reader reads the whole payload.
TEST_P(StoredUploads, AnAsciiPlyWithAttributesIsStoredInChunks) {
  Uploads server(limits(), store_.get());
  PointSet points = test::sphere(3000);
  test::add_test_attributes(points);
  const std::string ply = encode_ply(points, {.binary = false});
  std::string id;
  const grpc::Status status =
      server.send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, &id, nullptr, kSmallMessages);
  ASSERT_TRUE(status.ok()) << status.error_message();
  EXPECT_EQ(chunks_added(), 3u);
  const PointSet expected = read_point_set(std::string_view(ply), FileFormat::kPly);
  const PointSet loaded = store_->load_input(id);
  EXPECT_TRUE(loaded.positions == expected.positions);
  EXPECT_TRUE(loaded.normals == expected.normals);
  ASSERT_EQ(loaded.attributes.size(), 2u);
  for (std::size_t k = 0; k < 2; ++k) {
    EXPECT_EQ(loaded.attributes[k].name, expected.attributes[k].name);
    EXPECT_TRUE(loaded.attributes[k].values == expected.attributes[k].values);
  }
  server.registry().remove(id);
  EXPECT_EQ(chunks_added(), 0u);
}

TEST_P(StoredUploads, AFailureInTheMiddleOfTheChunksLeavesNoHierarchyAndNoChunk) {
  Uploads server(limits(), store_.get());
  const std::size_t before = stored_for_alice();
  // Fails once the first chunk is stored, with four to go.
  const fault::Armed armed("upload.chunk_stored=error");
  const grpc::Status status =
      server.send(payload(), v1::PAYLOAD_FORMAT_PLY, kAlice, nullptr, nullptr, kSmallMessages);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::INTERNAL) << status.error_message();
  EXPECT_EQ(fault::hits("upload.chunk_stored"), 1u);
  ASSERT_TRUE(server.wait_for_uploads("alice", 0));
  EXPECT_EQ(server.listed(), 0);
  EXPECT_EQ(stored_for_alice(), before);
  EXPECT_EQ(chunks_added(), 0u);
}

TEST_P(StoredUploads, AClientCancelWhileChunksAreStoredLeavesNothing) {
  Uploads server(limits(), store_.get());
  const std::size_t before = stored_for_alice();
  fault::Armed armed("upload.chunk_stored=hold");  // after the first chunk
  grpc::ClientContext context;
  Uploads::prepare(context, kAlice);
  const std::string ply = payload();
  auto done = std::async(std::launch::async, [&] {
    return server.send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, nullptr, &context, kSmallMessages);
  });
  ASSERT_TRUE(fault::wait_for_hits("upload.chunk_stored", 1, 60s));
  // SQLite has committed the chunk (under an id with no row); PostgreSQL holds it in the
  // upload's transaction. Neither lists it.
  if (GetParam() == "sqlite") {
    EXPECT_EQ(chunks_added(), 1u);
  }
  EXPECT_EQ(stored_for_alice(), before);
  context.TryCancel();
  EXPECT_EQ(done.get().error_code(), grpc::StatusCode::CANCELLED);
  ASSERT_TRUE(server.wait_for_uploads("alice", 0));
  EXPECT_EQ(server.listed(), 0);
  EXPECT_EQ(stored_for_alice(), before);
  EXPECT_EQ(chunks_added(), 0u);
}

TEST_P(StoredUploads, AClientCancelJustBeforeTheCommitLeavesNothing) {
  Uploads server(limits(), store_.get());
  const std::size_t before = stored_for_alice();
  fault::Armed armed("upload.before_commit=hold");
  grpc::ClientContext context;
  Uploads::prepare(context, kAlice);
  const std::string ply = payload();
  auto done = std::async(std::launch::async, [&] {
    return server.send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, nullptr, &context, kSmallMessages);
  });
  ASSERT_TRUE(fault::wait_for_hits("upload.before_commit", 1, 60s));
  if (GetParam() == "sqlite") {
    EXPECT_EQ(chunks_added(), 5u);
  }
  context.TryCancel();
  EXPECT_EQ(done.get().error_code(), grpc::StatusCode::CANCELLED);
  ASSERT_TRUE(server.wait_for_uploads("alice", 0));
  EXPECT_EQ(stored_for_alice(), before);
  EXPECT_EQ(chunks_added(), 0u);
}

TEST_P(StoredUploads, AnInputStoredWholeBeforeChunksStillLoads) {
  const PointSet points = test::sphere(3000);
  const std::string id = "hold" + std::to_string(getpid());
  insert_whole_input(id, points);
  int chunks = 0;
  store_->read_input(id, [&](PointSet chunk) {
    EXPECT_EQ(chunk.size(), points.size());
    ++chunks;
  });
  EXPECT_EQ(chunks, 1);
  const PointSet loaded = store_->load_input(id);
  EXPECT_TRUE(loaded.positions == points.positions);
  EXPECT_TRUE(loaded.normals == points.normals);
  store_->remove(id);
  EXPECT_FALSE(store_->find(id));
}

}  // namespace mps::server
