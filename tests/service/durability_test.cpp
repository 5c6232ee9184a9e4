// The SQLite store under faults (issue 17 §3): kill -9 at random moments of a stream of writes,
// and store files corrupted or truncated on disk. The real mps-server binary on loopback, called
// through the generated stub; the sealed-record checks without a network.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <sqlite3.h>

#include <algorithm>
#include <atomic>
#include <filesystem>
#include <fstream>
#include <map>
#include <mutex>
#include <optional>
#include <random>
#include <shared_mutex>
#include <string>
#include <thread>
#include <vector>

#include "calls.h"
#include "harness.h"
#include "logic.h"
#include "mps/wire/convert.h"
#include "registry.h"
#include "sealed.h"
#include "shapes.h"
#include "store.h"

namespace mps::server {
namespace {

namespace fs = std::filesystem;
using test::Calls;

v1::EditRequest translation(const std::string& id, double dx) {
  v1::EditRequest edit;
  edit.set_id(id);
  edit.mutable_affine()->set_level(0);
  Affine3x4 m = identity_affine();
  m(0, 3) = dx;
  wire::to_proto(m, edit.mutable_affine()->mutable_transform());
  return edit;
}

v1::EditRequest band_scaling(const std::string& id, double factor) {
  v1::EditRequest edit;
  edit.set_id(id);
  edit.mutable_band_scaling()->add_factors(factor);
  edit.mutable_band_scaling()->add_factors(1 / factor);
  return edit;
}

std::string code_name(grpc::StatusCode code) { return std::to_string(int(code)); }

// --- sealed records ------------------------------------------------------------------------------

TEST(SealedRecords, RoundTripAndEveryChangedByteIsCaught) {
  std::mt19937_64 rng(11);
  std::string bytes(1000, '\0');
  for (char& c : bytes) c = char(rng());
  const std::string record = seal(bytes);
  EXPECT_EQ(unseal(record, "r"), bytes);
  EXPECT_EQ(unseal(seal(""), "r"), "");
  for (std::size_t i = 5; i < record.size(); ++i) {
    std::string changed = record;
    changed[i] = char(changed[i] ^ (1 << (i % 8)));
    EXPECT_THROW(unseal(changed, "r"), StoreError) << "byte " << i;
  }
  EXPECT_THROW(unseal(record.substr(0, record.size() - 1), "r"), StoreError);
  EXPECT_THROW(unseal(record.substr(0, 9), "r"), StoreError);
  // Records written before sealing pass as they are (their own magic word is checked later).
  EXPECT_EQ(unseal("MPSH1...", "r"), "MPSH1...");
  try {
    unseal(record.substr(0, 500), "the input of 'h3'");
    ADD_FAILURE() << "a truncated record was read";
  } catch (const StoreError& e) {
    EXPECT_NE(std::string(e.what()).find("the input of 'h3'"), std::string::npos) << e.what();
  }
}

// --- helpers for store files ---------------------------------------------------------------------

// Opens `path` with SQLite, folds the WAL into the file and closes it, so that what the server
// committed is in the main file alone (and the file can be edited or truncated).
void checkpoint(const fs::path& path) {
  sqlite3* db = nullptr;
  ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
  ASSERT_EQ(sqlite3_exec(db, "PRAGMA wal_checkpoint(TRUNCATE)", nullptr, nullptr, nullptr),
            SQLITE_OK);
  sqlite3_close(db);
  fs::remove(path.string() + "-wal");
  fs::remove(path.string() + "-shm");
}

// Overwrites 16 bytes in the middle of one row's blob, or cuts the blob to half its length,
// through SQLite (the file stays a valid database: only the payload changes, as a bad sector, a
// stray write or a torn one would change it).
void corrupt_blob(const fs::path& path, const std::string& table, const std::string& column,
                  const std::string& where, bool shorten = false) {
  sqlite3* db = nullptr;
  ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
  sqlite3_stmt* stmt = nullptr;
  const std::string sql =
      "SELECT rowid, length(" + column + ") FROM " + table + " WHERE " + where;
  ASSERT_EQ(sqlite3_prepare_v2(db, sql.c_str(), -1, &stmt, nullptr), SQLITE_OK) << sql;
  ASSERT_EQ(sqlite3_step(stmt), SQLITE_ROW) << sql;
  const sqlite3_int64 rowid = sqlite3_column_int64(stmt, 0);
  const int length = sqlite3_column_int(stmt, 1);
  sqlite3_finalize(stmt);
  ASSERT_GT(length, 64);
  if (shorten) {
    const std::string update = "UPDATE " + table + " SET " + column + " = substr(" + column +
                               ", 1, " + std::to_string(length / 2) + ") WHERE rowid = " +
                               std::to_string(rowid);
    ASSERT_EQ(sqlite3_exec(db, update.c_str(), nullptr, nullptr, nullptr), SQLITE_OK) << update;
    sqlite3_close(db);
    return;
  }
  sqlite3_blob* blob = nullptr;
  ASSERT_EQ(sqlite3_blob_open(db, "main", table.c_str(), column.c_str(), rowid, 1, &blob),
            SQLITE_OK);
  const std::string garbage(16, '\x5a');
  ASSERT_EQ(sqlite3_blob_write(blob, garbage.data(), int(garbage.size()), length / 2), SQLITE_OK);
  sqlite3_blob_close(blob);
  sqlite3_close(db);
}

// The code and message of a status, for assertions that print both.
std::string describe(const grpc::Status& s) {
  return code_name(s.error_code()) + " " + s.error_message();
}

// --- corrupt and truncated files -----------------------------------------------------------------

// Two analysed hierarchies, the first edited once: "hurt" is h1, "kept" is h2.
struct Stored {
  std::string hurt, kept;
  std::string kept_levels;  // h2's lossless levels
  std::string hurt_levels;
};

Stored make_store(const fs::path& dir, const fs::path& db) {
  Stored out;
  test::Server server(dir, {"--store", "sqlite:" + db.string()}, "make");
  Calls calls(server.address());
  EXPECT_TRUE(calls.upload(test::height_field(40, 0.1), "hurt", &out.hurt).ok());
  EXPECT_TRUE(calls.analyze(out.hurt).ok());
  EXPECT_TRUE(calls.edit(translation(out.hurt, 0.1)).ok());
  EXPECT_TRUE(calls.upload(test::sphere(1500), "kept", &out.kept).ok());
  EXPECT_TRUE(calls.analyze(out.kept).ok());
  EXPECT_TRUE(calls.lossless(out.kept, &out.kept_levels).ok());
  EXPECT_TRUE(calls.lossless(out.hurt, &out.hurt_levels).ok());
  EXPECT_EQ(server.stop(), 0);
  return out;
}

// One row's payload overwritten on disk: that hierarchy answers DATA_LOSS, naming itself and the
// damage, on every call that reads it; List still shows it (so it can be deleted), and every
// other hierarchy serves as before, bit for bit, as do new uploads and analyses.
TEST(CorruptStore, AnOverwrittenPayloadIsDataLossForThatHierarchyAlone) {
  struct Case {
    const char* table;
    const char* column;
    const char* where;
    bool shorten = false;
  };
  const std::vector<Case> cases = {
      {"input_chunks", "data", "id = 'h1' AND seq = 0"},
      {"versions", "structure", "id = 'h1' AND structure IS NOT NULL"},
      {"versions", "state", "id = 'h1' ORDER BY version DESC LIMIT 1"},
      {"versions", "state", "id = 'h1' ORDER BY version DESC LIMIT 1", true},
  };
  const fs::path dir = test::scratch_dir("corrupt");
  const fs::path pristine = dir / "pristine.db";
  const Stored stored = make_store(dir, pristine);
  ASSERT_EQ(stored.hurt, "h1");
  checkpoint(pristine);
  for (const Case& c : cases) {
    const std::string name =
        std::string(c.table) + "." + c.column + (c.shorten ? " cut short" : " overwritten");
    SCOPED_TRACE(name);
    const fs::path db = dir / "mps.db";
    for (const char* suffix : {"", "-wal", "-shm"}) fs::remove(db.string() + suffix);
    fs::copy_file(pristine, db);
    corrupt_blob(db, c.table, c.column, c.where, c.shorten);

    test::Server server(dir, {"--store", "sqlite:" + db.string()}, "after");
    Calls calls(server.address());
    v1::ListResponse list;
    ASSERT_TRUE(calls.list(&list).ok());
    ASSERT_EQ(list.hierarchies_size(), 2);
    EXPECT_EQ(list.hierarchies(0).id(), stored.hurt);

    v1::HierarchyInfo info;
    const grpc::Status s = calls.info(stored.hurt, &info);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::DATA_LOSS) << describe(s);
    EXPECT_NE(s.error_message().find("'h1'"), std::string::npos) << s.error_message();
    EXPECT_NE(s.error_message().find("corrupt"), std::string::npos) << s.error_message();
    std::cerr << name << ": " << s.error_message() << "\n";
    std::string levels;
    EXPECT_EQ(calls.lossless(stored.hurt, &levels).error_code(), grpc::StatusCode::DATA_LOSS);
    EXPECT_EQ(calls.edit(band_scaling(stored.hurt, 2)).error_code(),
              grpc::StatusCode::DATA_LOSS);
    EXPECT_EQ(calls.analyze(stored.hurt).error_code(), grpc::StatusCode::DATA_LOSS);

    ASSERT_TRUE(calls.info(stored.kept, &info).ok());
    EXPECT_EQ(info.version(), 1u);
    ASSERT_TRUE(calls.lossless(stored.kept, &levels).ok());
    EXPECT_TRUE(levels == stored.kept_levels);
    std::string fresh;
    ASSERT_TRUE(calls.upload(test::sphere(1500), "fresh", &fresh).ok());
    EXPECT_TRUE(calls.analyze(fresh).ok());
    // The lost hierarchy can be deleted; the server is still up and answering.
    EXPECT_TRUE(calls.remove(stored.hurt).ok());
    ASSERT_TRUE(calls.list(&list).ok());
    EXPECT_EQ(list.hierarchies_size(), 2);
    EXPECT_EQ(server.stop(), 0);
  }
}

// List answers from the summaries the store keeps beside the records, without reading them. One
// bad record is that hierarchy's problem alone: a damaged summary makes List read the hierarchy
// instead; a hierarchy whose summary and records are both damaged, or whose stored name is over
// the name limit, is listed with the reason in `damage`; every other one is listed in full.
TEST(CorruptStore, ABadRecordIsListedWithItsDamageAndTheOthersAsBefore) {
  const fs::path dir = test::scratch_dir("bad-record");
  const fs::path pristine = dir / "pristine.db";
  const Stored stored = make_store(dir, pristine);
  ASSERT_EQ(stored.hurt, "h1");
  checkpoint(pristine);
  const fs::path db = dir / "mps.db";
  const auto fresh_copy = [&] {
    for (const char* suffix : {"", "-wal", "-shm"}) fs::remove(db.string() + suffix);
    fs::copy_file(pristine, db);
  };
  const auto list = [&](Calls& calls) {
    v1::ListResponse response;
    const grpc::Status s = calls.list(&response);
    EXPECT_TRUE(s.ok()) << describe(s);
    EXPECT_EQ(response.hierarchies_size(), 2);
    return response;
  };
  // The intact one: listed in full from its summary, not read (nothing held in memory).
  const auto kept_in_full = [&](const v1::HierarchyInfo& h) {
    EXPECT_EQ(h.id(), stored.kept);
    EXPECT_EQ(h.name(), "kept");
    EXPECT_EQ(h.input_points(), 1500u);
    EXPECT_EQ(h.levels_size(), 3);
    EXPECT_EQ(h.held_bytes(), 0u);
    EXPECT_GT(h.stored_bytes(), 0u);
    EXPECT_TRUE(h.damage().empty()) << h.damage();
  };
  {
    SCOPED_TRACE("a summary overwritten");
    fresh_copy();
    corrupt_blob(db, "summaries", "summary", "id = 'h1'");
    test::Server server(dir, {"--store", "sqlite:" + db.string()}, "summary");
    Calls calls(server.address());
    const v1::ListResponse response = list(calls);
    ASSERT_EQ(response.hierarchies_size(), 2);
    const v1::HierarchyInfo& hurt = response.hierarchies(0);
    EXPECT_TRUE(hurt.damage().empty()) << hurt.damage();
    EXPECT_EQ(hurt.input_points(), 1600u);  // read from its records instead
    EXPECT_GT(hurt.held_bytes(), 0u);
    EXPECT_EQ(hurt.version(), 2u);
    kept_in_full(response.hierarchies(1));
    std::string levels;
    ASSERT_TRUE(calls.lossless(stored.hurt, &levels).ok());
    EXPECT_TRUE(levels == stored.hurt_levels);
    EXPECT_EQ(server.stop(), 0);
    // ... and List wrote it again: the next start lists it without reading it.
    test::Server again(dir, {"--store", "sqlite:" + db.string()}, "summary-again");
    Calls calls_again(again.address());
    const v1::ListResponse relisted = list(calls_again);
    ASSERT_EQ(relisted.hierarchies_size(), 2);
    EXPECT_EQ(relisted.hierarchies(0).held_bytes(), 0u);
    EXPECT_EQ(relisted.hierarchies(0).input_points(), 1600u);
    EXPECT_EQ(again.stop(), 0);
  }
  {
    SCOPED_TRACE("a summary and the input overwritten");
    fresh_copy();
    corrupt_blob(db, "summaries", "summary", "id = 'h1'");
    corrupt_blob(db, "input_chunks", "data", "id = 'h1' AND seq = 0");
    test::Server server(dir, {"--store", "sqlite:" + db.string()}, "both");
    Calls calls(server.address());
    const v1::ListResponse response = list(calls);
    ASSERT_EQ(response.hierarchies_size(), 2);
    const v1::HierarchyInfo& hurt = response.hierarchies(0);
    EXPECT_EQ(hurt.id(), stored.hurt);
    EXPECT_EQ(hurt.name(), "hurt");
    EXPECT_NE(hurt.damage().find("'h1'"), std::string::npos) << hurt.damage();
    EXPECT_NE(hurt.damage().find("corrupt"), std::string::npos) << hurt.damage();
    std::cerr << "listed with: " << hurt.damage() << "\n";
    kept_in_full(response.hierarchies(1));
    v1::HierarchyInfo info;
    EXPECT_EQ(calls.info(stored.hurt, &info).error_code(), grpc::StatusCode::DATA_LOSS);
    EXPECT_TRUE(calls.info(stored.kept, &info).ok());
    EXPECT_EQ(server.stop(), 0);
  }
  {
    SCOPED_TRACE("a name of 1.2 MB");
    fresh_copy();
    sqlite3* handle = nullptr;
    ASSERT_EQ(sqlite3_open(db.c_str(), &handle), SQLITE_OK);
    ASSERT_EQ(sqlite3_exec(handle,
                           "UPDATE hierarchies SET name = hex(randomblob(600000)) WHERE id = 'h1'",
                           nullptr, nullptr, nullptr),
              SQLITE_OK);
    sqlite3_close(handle);
    test::Server server(dir, {"--store", "sqlite:" + db.string()}, "name");
    Calls calls(server.address());
    const v1::ListResponse response = list(calls);
    ASSERT_EQ(response.hierarchies_size(), 2);
    const v1::HierarchyInfo& hurt = response.hierarchies(0);
    EXPECT_EQ(hurt.name().size(), 256u);
    EXPECT_NE(hurt.damage().find("--max-name-bytes"), std::string::npos) << hurt.damage();
    EXPECT_EQ(hurt.input_points(), 1600u);
    kept_in_full(response.hierarchies(1));
    EXPECT_EQ(server.stop(), 0);
  }
}

// The same in-process, through the registry alone: the DATA_LOSS status carries an ErrorInfo
// naming the hierarchy.
TEST(CorruptStore, TheRegistryAnswersDataLossWithTheHierarchyInItsErrorInfo) {
  const fs::path dir = test::scratch_dir("corrupt-registry");
  const fs::path db = dir / "mps.db";
  {
    const auto store = open_store("sqlite:" + db.string());
    Registry registry(Limits{}, store.get());
    registry.add("a", test::sphere(300));
    registry.add("b", test::sphere(400));
  }
  checkpoint(db);
  corrupt_blob(db, "input_chunks", "data", "id = 'h2' AND seq = 0");
  const auto store = open_store("sqlite:" + db.string());
  Registry registry(Limits{}, store.get());
  EXPECT_EQ(registry.view("h1").input->size(), 300u);
  try {
    registry.view("h2");
    ADD_FAILURE() << "a corrupt input was read";
  } catch (const ServiceError& e) {
    EXPECT_EQ(e.code(), grpc::StatusCode::DATA_LOSS);
    EXPECT_EQ(e.info().id(), "h2");
    EXPECT_EQ(e.info().reason(), v1::ErrorInfo::SERVER_ERROR);
  }
  const std::vector<EntryView> list = registry.list();
  ASSERT_EQ(list.size(), 2u);
  EXPECT_EQ(list[1].input, nullptr);  // listed, unreadable
  v1::HierarchyInfo info;
  fill_info(list[1], &info, false);
  EXPECT_EQ(info.id(), "h2");
}

// A store file cut short. With its write-ahead log gone (a clean stop folds it in), SQLite finds
// the file shorter than its header says and refuses the whole database: mps-server exits 2 naming
// the file. With the log of a killed server beside it, the log's pages read as before and the
// pages cut from the file as corrupt: the hierarchies on them answer DATA_LOSS, the others serve
// bit for bit. The server never crashes, and a started server keeps answering.
TEST(CorruptStore, ATruncatedFileIsRefusedOrLosesTheHierarchiesOnTheLostPages) {
  const fs::path dir = test::scratch_dir("truncated");
  const fs::path pristine = dir / "pristine.db";
  const Stored stored = make_store(dir, pristine);
  checkpoint(pristine);
  const auto size = fs::file_size(pristine);
  const auto cut = [&](const fs::path& db, double keep) {
    fs::resize_file(db, std::uintmax_t(double(size) * keep) / 4096 * 4096);
  };
  const auto copy = [&](const fs::path& from, const fs::path& to) {
    for (const char* suffix : {"", "-wal"}) {
      fs::remove(to.string() + suffix);
      if (fs::exists(from.string() + suffix)) fs::copy_file(from.string() + suffix, to.string() + suffix);
    }
    fs::remove(to.string() + "-shm");
  };
  const std::vector<double> keeps = {0.9, 0.7, 0.5, 0.3, 0.1};

  // No log: refused at start, with the reason.
  for (const double keep : keeps) {
    SCOPED_TRACE("no log, kept " + std::to_string(keep));
    const fs::path db = dir / "cut.db";
    copy(pristine, db);
    cut(db, keep);
    test::Child server({MPS_SERVER_BIN, "--listen", "127.0.0.1:0", "--store", "sqlite:" + db.string()},
                       (dir / "cut.out").string(), (dir / "cut.err").string());
    const int status = server.wait();
    const std::string err = test::slurp((dir / "cut.err").string());
    EXPECT_EQ(status, 2) << err;
    EXPECT_NE(err.find("cut.db"), std::string::npos) << err;
    EXPECT_NE(err.find("malformed"), std::string::npos) << err;
  }

  // A third hierarchy written, then kill -9: its pages and the tables' newest pages are in the log.
  const fs::path crashed = dir / "crashed.db";
  copy(pristine, crashed);
  std::string third, third_levels;
  {
    test::Server server(dir, {"--store", "sqlite:" + crashed.string()}, "third");
    Calls calls(server.address());
    ASSERT_TRUE(calls.upload(test::sphere(1500), "third", &third).ok());
    ASSERT_TRUE(calls.analyze(third).ok());
    ASSERT_TRUE(calls.lossless(third, &third_levels).ok());
    server.process().signal(SIGKILL);
    server.process().wait();
  }
  ASSERT_TRUE(fs::exists(crashed.string() + "-wal"));
  const std::vector<std::pair<std::string, std::string>> references = {
      {stored.hurt, stored.hurt_levels}, {stored.kept, stored.kept_levels}, {third, third_levels}};
  int refused = 0, served = 0, lost = 0, partial = 0;
  for (const double keep : keeps) {
    SCOPED_TRACE("with the log, kept " + std::to_string(keep));
    const fs::path db = dir / "cut.db";
    copy(crashed, db);
    cut(db, keep);
    std::unique_ptr<test::Server> server;
    try {
      server = std::make_unique<test::Server>(
          dir, std::vector<std::string>{"--store", "sqlite:" + db.string()}, "cut");
    } catch (const std::runtime_error& e) {
      // Exited before listening: with a reason, not a signal.
      const std::string why = e.what();
      EXPECT_NE(why.find("cut.db"), std::string::npos) << why;
      ++refused;
      continue;
    }
    Calls calls(server->address());
    v1::ListResponse list;
    const grpc::Status listed = calls.list(&list);
    EXPECT_TRUE(listed.ok()) << describe(listed);
    int here_lost = 0, here_served = 0;
    for (const auto& [id, reference] : references) {
      std::string levels;
      const grpc::Status s = calls.lossless(id, &levels);
      if (s.ok()) {
        EXPECT_TRUE(levels == reference) << id << " served other levels";
        ++here_served;
      } else {
        EXPECT_EQ(s.error_code(), grpc::StatusCode::DATA_LOSS) << id << ": " << describe(s);
        EXPECT_NE(s.error_message().find("'" + id + "'"), std::string::npos) << s.error_message();
        ++here_lost;
      }
    }
    v1::HierarchyInfo info;
    const grpc::Status alive = calls.info(third, &info);
    EXPECT_NE(alive.error_code(), grpc::StatusCode::UNAVAILABLE) << "the server is gone";
    std::cerr << "kept " << keep << " of the file, with the log: " << here_served << " served, "
              << here_lost << " DATA_LOSS\n";
    served += here_served;
    lost += here_lost;
    partial += here_lost > 0 && here_served > 0;
    EXPECT_EQ(server->stop(), 0);
  }
  std::cerr << "truncations with the log: " << refused << " refused at start, " << served
            << " hierarchies served bit for bit, " << lost << " answered DATA_LOSS, " << partial
            << " cuts lost some hierarchies and served the others\n";
  EXPECT_GT(lost, 0);
}

// A file that is no SQLite database at all: mps-server exits 2 before it listens, naming the path
// and the reason.
TEST(CorruptStore, AnUnreadableDatabaseIsAClearStartUpError) {
  const fs::path dir = test::scratch_dir("unreadable");
  const fs::path db = dir / "garbage.db";
  {
    std::mt19937_64 rng(5);
    std::ofstream out(db, std::ios::binary);
    for (int i = 0; i < 8192; ++i) out.put(char(rng()));
  }
  // Also a real store whose first page (the schema) is overwritten after the header.
  const fs::path damaged = dir / "schema.db";
  make_store(dir, damaged);
  checkpoint(damaged);
  {
    std::fstream f(damaged, std::ios::binary | std::ios::in | std::ios::out);
    f.seekp(100);
    for (int i = 100; i < 4096; ++i) f.put('\x5a');
  }
  for (const fs::path& path : {db, damaged, dir / "no-such-folder" / "mps.db"}) {
    SCOPED_TRACE(path.string());
    test::Child server({MPS_SERVER_BIN, "--listen", "127.0.0.1:0", "--store",
                        "sqlite:" + path.string()},
                       (dir / "out").string(), (dir / "err").string());
    const int status = server.wait();
    const std::string err = test::slurp((dir / "err").string());
    EXPECT_TRUE(status == 1 || status == 2) << status << " " << err;
    EXPECT_NE(err.find(path.filename().string()), std::string::npos) << err;
    EXPECT_EQ(test::slurp((dir / "out").string()).find("listening"), std::string::npos);
    std::cerr << path.filename() << ": exit " << status << ", " << err;
  }
}

// Malformed pages under one hierarchy's input (the pointer to the next page of its blob
// overwritten, as a stray write would): its summary still lists it, the first read answers
// DATA_LOSS and from then on List shows why in `damage`; Delete removes it (SQLite cannot free
// the pages, so the store marks it deleted), across a restart too, and the others serve as before.
// Before (issue 23): Delete answered INTERNAL, and List showed damage ''.
TEST(CorruptStore, AHierarchyOnMalformedPagesIsListedDamagedAndCanBeDeleted) {
  const fs::path dir = test::scratch_dir("malformed");
  const fs::path db = dir / "mps.db";
  const Stored stored = make_store(dir, db);
  ASSERT_EQ(stored.hurt, "h1");
  checkpoint(db);
  // Where a slice of h1's input lies in the file: on one of its overflow pages.
  std::string slice;
  {
    sqlite3* handle = nullptr;
    ASSERT_EQ(sqlite3_open(db.c_str(), &handle), SQLITE_OK);
    sqlite3_stmt* stmt = nullptr;
    // (The input's first chunk: inputs are stored in chunks since issue 29.)
    ASSERT_EQ(sqlite3_prepare_v2(handle,
                                 "SELECT data FROM input_chunks WHERE id = 'h1' AND seq = 0", -1,
                                 &stmt, nullptr),
              SQLITE_OK);
    ASSERT_EQ(sqlite3_step(stmt), SQLITE_ROW);
    const auto* blob = static_cast<const char*>(sqlite3_column_blob(stmt, 0));
    const int length = sqlite3_column_bytes(stmt, 0);
    ASSERT_GT(length, 16384);
    slice.assign(blob + length / 2, 48);
    sqlite3_finalize(stmt);
    sqlite3_close(handle);
  }
  std::string file = test::slurp(db.string());
  const std::size_t at = file.find(slice);
  ASSERT_NE(at, std::string::npos);
  const std::size_t page = at / 4096 * 4096;
  ASSERT_GT(page, 0u);
  for (std::size_t i = 0; i < 4; ++i) file[page + i] = '\x7f';  // the next overflow page: far off
  std::ofstream(db, std::ios::binary | std::ios::trunc) << file;

  {
    test::Server server(dir, {"--store", "sqlite:" + db.string()}, "malformed");
    Calls calls(server.address());
    v1::ListResponse list;
    ASSERT_TRUE(calls.list(&list).ok());
    ASSERT_EQ(list.hierarchies_size(), 2);
    v1::HierarchyInfo info;
    const grpc::Status read = calls.info(stored.hurt, &info);
    EXPECT_EQ(read.error_code(), grpc::StatusCode::DATA_LOSS) << describe(read);
    std::cerr << "read: " << read.error_message() << "\n";
    ASSERT_TRUE(calls.list(&list).ok());
    ASSERT_EQ(list.hierarchies_size(), 2);
    EXPECT_EQ(list.hierarchies(0).id(), stored.hurt);
    EXPECT_NE(list.hierarchies(0).damage().find("'h1'"), std::string::npos)
        << "damage '" << list.hierarchies(0).damage() << "'";
    EXPECT_TRUE(list.hierarchies(1).damage().empty()) << list.hierarchies(1).damage();
    const grpc::Status removed = calls.remove(stored.hurt);
    EXPECT_TRUE(removed.ok()) << describe(removed);
    ASSERT_TRUE(calls.list(&list).ok());
    ASSERT_EQ(list.hierarchies_size(), 1);
    EXPECT_EQ(list.hierarchies(0).id(), stored.kept);
    std::string levels;
    ASSERT_TRUE(calls.lossless(stored.kept, &levels).ok());
    EXPECT_TRUE(levels == stored.kept_levels);
    std::string fresh;
    const grpc::Status uploaded = calls.upload(test::sphere(1500), "fresh", &fresh);
    ASSERT_TRUE(uploaded.ok()) << describe(uploaded);
    EXPECT_EQ(fresh, "h3");
    EXPECT_EQ(server.stop(), 0);
  }
  test::Server again(dir, {"--store", "sqlite:" + db.string()}, "malformed-again");
  Calls calls(again.address());
  v1::ListResponse list;
  ASSERT_TRUE(calls.list(&list).ok());
  ASSERT_EQ(list.hierarchies_size(), 2);
  EXPECT_EQ(list.hierarchies(0).id(), stored.kept);
  EXPECT_EQ(list.hierarchies(1).id(), "h3");
  v1::HierarchyInfo info;
  EXPECT_EQ(calls.info(stored.hurt, &info).error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_EQ(again.stop(), 0);
}

// Random bytes over the store's second page (a table every write touches): the server starts
// (the schema page is intact) or refuses to, but a write never answers INTERNAL: DATA_LOSS,
// naming the file and what to do (restore a backup, or sqlite3's .recover).
TEST(CorruptStore, RandomBytesInPageTwoAnswerDataLossNamingTheFileAndTheWayOut) {
  const fs::path dir = test::scratch_dir("page-two");
  const fs::path db = dir / "mps.db";
  make_store(dir, db);
  checkpoint(db);
  {
    std::mt19937_64 rng(23);
    std::fstream f(db, std::ios::binary | std::ios::in | std::ios::out);
    f.seekp(4096);
    for (int i = 0; i < 4096; ++i) f.put(char(rng()));
  }
  std::unique_ptr<test::Server> server;
  try {
    server = std::make_unique<test::Server>(
        dir, std::vector<std::string>{"--store", "sqlite:" + db.string()}, "page-two");
  } catch (const std::runtime_error& e) {
    const std::string why = e.what();
    EXPECT_NE(why.find(db.string()), std::string::npos) << why;
    std::cerr << "refused at start: " << why << "\n";
    return;
  }
  Calls calls(server->address());
  std::string id;
  const grpc::Status s = calls.upload(test::sphere(1500), "after", &id);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::DATA_LOSS) << describe(s);
  EXPECT_NE(s.error_message().find(db.string()), std::string::npos) << s.error_message();
  EXPECT_NE(s.error_message().find(".recover"), std::string::npos) << s.error_message();
  EXPECT_NE(s.error_message().find("backup"), std::string::npos) << s.error_message();
  std::cerr << "upload: " << s.error_message() << "\n";
  // Still up, and saying the same.
  EXPECT_EQ(calls.upload(test::sphere(1500), "again", &id).error_code(),
            grpc::StatusCode::DATA_LOSS);
  EXPECT_EQ(server->stop(), 0);
}

// A 0-byte database file is not a store (SQLite would take it for a new one, and ids would start
// at h1 again): mps-server exits 2 naming it, whether given as --store or found in --data-dir.
TEST(CorruptStore, AnEmptyDatabaseFileIsRefused) {
  const fs::path dir = test::scratch_dir("empty-file");
  fs::create_directories(dir / "data");
  std::ofstream(dir / "empty.db").close();
  std::ofstream(dir / "data" / "mps.db").close();
  for (const auto& args : std::vector<std::vector<std::string>>{
           {"--store", "sqlite:" + (dir / "empty.db").string()},
           {"--data-dir", (dir / "data").string()}}) {
    SCOPED_TRACE(args[0]);
    std::vector<std::string> argv = {MPS_SERVER_BIN, "--listen", "127.0.0.1:0"};
    argv.insert(argv.end(), args.begin(), args.end());
    test::Child server(argv, (dir / "out").string(), (dir / "err").string());
    const int status = server.wait();
    const std::string err = test::slurp((dir / "err").string());
    EXPECT_EQ(status, 2) << err;
    EXPECT_NE(err.find(".db"), std::string::npos) << err;
    EXPECT_NE(err.find("empty"), std::string::npos) << err;
    EXPECT_EQ(test::slurp((dir / "out").string()).find("listening"), std::string::npos);
    std::cerr << err;
  }
  EXPECT_EQ(fs::file_size(dir / "empty.db"), 0u);  // left as it was
}

// --- the data directory (issue 23) -------------------------------------------------------------

// mps-server with `args` and the environment `env` (name, value; an empty value unsets it).
using Environment = std::vector<std::pair<std::string, std::string>>;

std::unique_ptr<test::Server> start_with_env(const fs::path& dir,
                                             const std::vector<std::string>& args,
                                             const Environment& env, const std::string& tag) {
  std::vector<std::pair<std::string, std::optional<std::string>>> saved;
  for (const auto& [name, value] : env) {
    const char* old = std::getenv(name.c_str());
    saved.emplace_back(name, old ? std::optional<std::string>(old) : std::nullopt);
    if (value.empty()) {
      unsetenv(name.c_str());
    } else {
      setenv(name.c_str(), value.c_str(), 1);
    }
  }
  std::unique_ptr<test::Server> server;
  std::string failure;
  try {
    server = std::make_unique<test::Server>(dir, args, tag, /*default_store=*/true);
  } catch (const std::exception& e) {
    failure = e.what();
  }
  for (const auto& [name, value] : saved) {
    if (value) {
      setenv(name.c_str(), value->c_str(), 1);
    } else {
      unsetenv(name.c_str());
    }
  }
  if (!server) throw std::runtime_error(failure);
  return server;
}

// Started with nothing but --data-dir (or nothing at all: $MPS_SERVER_DATA_DIR, else
// $XDG_DATA_HOME/mps, else $HOME/.local/share/mps), the server keeps an upload across a restart,
// in DIR/mps.db, DIR made with mode 0700.
TEST(DataDir, AServerStartedWithADataDirKeepsAnUploadAcrossARestart) {
  const fs::path dir = test::scratch_dir("data-dir");
  struct Case {
    std::string what;
    std::vector<std::string> args;
    std::vector<std::pair<std::string, std::string>> env;
    fs::path expected;
  };
  const std::vector<Case> cases = {
      {"--data-dir", {"--data-dir", (dir / "given").string()}, {}, dir / "given"},
      {"$MPS_SERVER_DATA_DIR", {}, {{"MPS_SERVER_DATA_DIR", (dir / "env").string()}}, dir / "env"},
      {"$XDG_DATA_HOME",
       {},
       {{"MPS_SERVER_DATA_DIR", ""}, {"XDG_DATA_HOME", (dir / "xdg").string()}},
       dir / "xdg" / "mps"},
      {"$HOME",
       {},
       {{"MPS_SERVER_DATA_DIR", ""}, {"XDG_DATA_HOME", ""}, {"HOME", (dir / "home").string()}},
       dir / "home" / ".local" / "share" / "mps"},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.what);
    std::string id;
    {
      auto server = start_with_env(dir, c.args, c.env, "first");
      Calls calls(server->address());
      ASSERT_TRUE(calls.upload(test::sphere(1500), "kept", &id).ok());
      EXPECT_EQ(server->stop(), 0);
    }
    ASSERT_TRUE(fs::exists(c.expected / "mps.db"));
    EXPECT_EQ(fs::status(c.expected).permissions() & fs::perms::all, fs::perms::owner_all);
    auto server = start_with_env(dir, c.args, c.env, "second");
    Calls calls(server->address());
    v1::ListResponse list;
    ASSERT_TRUE(calls.list(&list).ok());
    ASSERT_EQ(list.hierarchies_size(), 1);
    EXPECT_EQ(list.hierarchies(0).id(), id);
    EXPECT_EQ(list.hierarchies(0).input_points(), 1500u);
    EXPECT_EQ(server->stop(), 0);
  }
}

// A tiled analysis's tiles are kept with its summary: after a restart, GetInfo lists the same
// tiles, with the name of the server that analysed them (--name).
TEST(DataDir, TheTilesOfATiledAnalysisSurviveARestart) {
  const fs::path dir = test::scratch_dir("tiles-kept");
  const std::vector<std::string> args = {"--data-dir", (dir / "data").string(), "--name",
                                         "replica-a"};
  std::string id;
  v1::AnalysisSummary analysed;
  {
    auto server = start_with_env(dir, args, {}, "first");
    Calls calls(server->address());
    ASSERT_TRUE(calls.upload(test::sphere(8000), "tiled", &id).ok());
    v1::AnalyzeRequest request;
    request.set_id(id);
    request.mutable_options()->set_tile_points(1500);
    request.mutable_options()->set_coarsest_points(500);
    ASSERT_TRUE(calls.analyze(request, &analysed).ok());
    EXPECT_EQ(server->stop(), 0);
  }
  ASSERT_GT(analysed.tiles_size(), 4);
  for (const v1::TileSummary& t : analysed.tiles()) EXPECT_EQ(t.analysed_by(), "replica-a");
  auto server = start_with_env(dir, args, {}, "second");
  Calls calls(server->address());
  v1::HierarchyInfo info;
  ASSERT_TRUE(calls.info(id, &info).ok());
  ASSERT_EQ(info.analysis().tiles_size(), analysed.tiles_size());
  for (int i = 0; i < analysed.tiles_size(); ++i) {
    const v1::TileSummary& a = analysed.tiles(i);
    const v1::TileSummary& b = info.analysis().tiles(i);
    EXPECT_EQ(b.analysed_by(), "replica-a");
    EXPECT_EQ(std::vector<std::uint64_t>(b.points().begin(), b.points().end()),
              std::vector<std::uint64_t>(a.points().begin(), a.points().end()));
    EXPECT_EQ(b.depth(), a.depth());
    EXPECT_EQ(b.box().max().x(), a.box().max().x());
  }
  EXPECT_EQ(info.analysis().tile_points(), 1500u);
  EXPECT_EQ(server->stop(), 0);
}

// One server at a time on a data directory: a second exits 2 naming the directory and the pid
// of the first, and starts once the first has stopped.
TEST(DataDir, ASecondServerOnTheSameDataDirExits2) {
  const fs::path dir = test::scratch_dir("data-dir-lock");
  const std::string data = (dir / "data").string();
  auto first = std::make_unique<test::Server>(dir, std::vector<std::string>{"--data-dir", data},
                                              "first");
  test::Child second({MPS_SERVER_BIN, "--listen", "127.0.0.1:0", "--data-dir", data},
                     (dir / "second.out").string(), (dir / "second.err").string());
  const int status = second.wait();
  const std::string err = test::slurp((dir / "second.err").string());
  EXPECT_EQ(status, 2) << err;
  EXPECT_NE(err.find(data), std::string::npos) << err;
  EXPECT_NE(err.find("in use by another mps-server (pid "), std::string::npos) << err;
  EXPECT_EQ(test::slurp((dir / "second.out").string()).find("listening"), std::string::npos);
  std::cerr << err;
  EXPECT_EQ(first->stop(), 0);
  first.reset();
  test::Server third(dir, {"--data-dir", data}, "third");
  EXPECT_EQ(third.stop(), 0);
}

// --store memory keeps nothing across a restart and writes nothing (not in the default data
// directory either).
TEST(DataDir, StoreMemoryKeepsNothingAndWritesNothing) {
  const fs::path dir = test::scratch_dir("store-memory");
  const fs::path data = dir / "data";
  const std::vector<std::pair<std::string, std::string>> env = {
      {"MPS_SERVER_DATA_DIR", data.string()}, {"HOME", (dir / "home").string()}};
  for (const char* tag : {"first", "second"}) {
    auto server = start_with_env(dir, {"--store", "memory"}, env, tag);
    Calls calls(server->address());
    v1::ListResponse list;
    ASSERT_TRUE(calls.list(&list).ok());
    EXPECT_EQ(list.hierarchies_size(), 0);
    std::string id;
    ASSERT_TRUE(calls.upload(test::sphere(1500), "gone", &id).ok());
    EXPECT_EQ(server->stop(), 0);
    EXPECT_NE(server->process().err().find("--store memory"), std::string::npos);
  }
  EXPECT_FALSE(fs::exists(data));
  EXPECT_FALSE(fs::exists(dir / "home"));
}

// --- kill -9 at random moments ------------------------------------------------------------------

// What one writer was told (acknowledged) about one hierarchy.
struct Held {
  std::string id;
  std::string name;
  std::size_t points = 0;
  std::uint64_t version = 0;  // last acknowledged version (0: not analysed)
  std::string levels;         // its lossless levels, fetched right after the acknowledgement
  bool levels_known = false;
  bool deleted = false;       // a Delete was acknowledged
  // A call in flight when the server died: its change may or may not have happened.
  enum class Pending { kNone, kWrite, kDelete } pending = Pending::kNone;
};

struct Ledger {
  std::vector<Held> held;
  // Uploads in flight at the kill (name -> points): they may have become hierarchies.
  std::map<std::string, std::size_t> pending_uploads;
  std::uint64_t acked_uploads = 0, acked_analyses = 0, acked_edits = 0, acked_deletes = 0;
  std::uint64_t landed_unacked = 0;  // writes in flight at a kill found done after the restart
  std::uint64_t references_missed = 0;  // acknowledged just before a kill, levels not fetched
};

// How far the writers have come: acknowledged writes, and how long the last one took, so that the
// killer lands in the middle of the writes whatever this build's speed (ASan: about 5x slower).
struct Pace {
  std::atomic<int> acks{0};
  std::atomic<int> changes{0};  ///< acknowledged analyses and edits that made a version
  std::atomic<long> last_us{100'000};
  void acked(std::chrono::steady_clock::time_point start) {
    last_us.store(long(std::chrono::duration_cast<std::chrono::microseconds>(
                           std::chrono::steady_clock::now() - start)
                           .count()));
    acks.fetch_add(1);
  }
};

// One writer: uploads, analyses, edits and deletes its own hierarchies until the server dies.
// `window` is held (shared) from an acknowledgement until its levels are fetched, so that the
// killer (exclusive) never lands between the two; it lands anywhere else, mid-write included.
class Writer {
 public:
  Writer(int index, std::uint64_t seed) : index_(index), rng_(seed) {}

  void run(const std::string& address, std::shared_mutex& window, const std::atomic<bool>& killed,
           Pace& pace, std::vector<std::string>* faults) {
    Calls calls(address, 120);  // a loaded machine is no fault: only the kill ends calls
    for (;;) {
      std::vector<std::size_t> live;
      for (std::size_t i = 0; i < ledger_.held.size(); ++i) {
        if (!ledger_.held[i].deleted) live.push_back(i);
      }
      const auto failed = [&](const grpc::Status& s, const std::string& what) {
        if (!killed.load()) faults->push_back(what + " failed while the server ran: " + describe(s));
      };
      const unsigned r = unsigned(rng_() % 10);
      const auto start = std::chrono::steady_clock::now();
      if (live.size() < 2 || (r < 2 && live.size() < 4)) {
        Held h;
        h.name = "w" + std::to_string(index_) + "-" + std::to_string(uploads_++);
        const PointSet points = test::height_field(40 + rng_() % 10, 0.1, 3, rng_());
        h.points = points.size();
        ledger_.pending_uploads[h.name] = h.points;
        const grpc::Status s = calls.upload(points, h.name, &h.id);
        if (!s.ok()) return failed(s, "upload " + h.name);
        std::shared_lock lock(window);
        ledger_.pending_uploads.erase(h.name);
        ledger_.held.push_back(h);
        ++ledger_.acked_uploads;
        pace.acked(start);
        continue;
      }
      Held& h = ledger_.held[live[rng_() % live.size()]];
      if (r == 9 && live.size() > 2) {
        h.pending = Held::Pending::kDelete;
        const grpc::Status s = calls.remove(h.id);
        if (!s.ok()) return failed(s, "delete " + h.id);
        h.deleted = true;
        h.pending = Held::Pending::kNone;
        ++ledger_.acked_deletes;
        pace.acked(start);
        continue;
      }
      const bool analysis = h.version == 0 || r < 4;
      std::uint64_t version = 0;
      h.pending = Held::Pending::kWrite;
      const grpc::Status s =
          analysis ? calls.analyze(h.id, &version)
                   : calls.edit(r % 2 == 0 ? translation(h.id, 0.01 * double(1 + rng_() % 9))
                                           : band_scaling(h.id, 1.1 + 0.1 * double(rng_() % 9)),
                                &version);
      if (!s.ok()) return failed(s, (analysis ? "analysis of " : "edit of ") + h.id);
      std::shared_lock lock(window);
      pace.acked(start);
      h.pending = Held::Pending::kNone;
      if (version == h.version) continue;  // an edit that moved nothing
      if (version != h.version + 1) {
        faults->push_back(h.id + ": acknowledged version " + std::to_string(version) +
                          " after " + std::to_string(h.version));
      }
      h.version = version;
      h.levels_known = false;
      ++(analysis ? ledger_.acked_analyses : ledger_.acked_edits);
      pace.changes.fetch_add(1);
      if (killed.load()) {
        // The kill came between the answer and this lock: acknowledged, levels not fetched (the
        // restart's levels become the reference, the version is still checked).
        ++ledger_.references_missed;
        return;
      }
      const grpc::Status fetched = calls.lossless(h.id, &h.levels);
      if (!fetched.ok()) return failed(fetched, "the levels of " + h.id);
      h.levels_known = true;
    }
  }

  Ledger& ledger() { return ledger_; }

 private:
  int index_;
  std::mt19937_64 rng_;
  Ledger ledger_;
  int uploads_ = 0;
};

// After a restart: everything acknowledged is there, bit for bit; what was in flight is there
// whole or not at all. Adopts what landed, so that the next round holds it to the same rule.
void verify(Calls& calls, std::vector<Writer>& writers, std::vector<std::string>* faults) {
  v1::ListResponse list;
  const grpc::Status listed = calls.list(&list);
  if (!listed.ok()) return faults->push_back("List failed: " + describe(listed));
  std::map<std::string, const v1::HierarchyInfo*> present;
  for (const v1::HierarchyInfo& h : list.hierarchies()) present[h.id()] = &h;
  std::map<std::string, bool> claimed;
  for (Writer& writer : writers) {
    Ledger& ledger = writer.ledger();
    for (Held& h : ledger.held) {
      if (h.deleted) {
        if (present.count(h.id)) faults->push_back(h.id + ": deleted, back after the restart");
        continue;
      }
      claimed[h.id] = true;
      const bool in_flight = h.pending != Held::Pending::kNone;
      const auto it = present.find(h.id);
      if (it == present.end()) {
        if (h.pending == Held::Pending::kDelete) {
          h.deleted = true;  // the delete landed
          ++ledger.landed_unacked;
        } else {
          faults->push_back(h.id + ": acknowledged, missing after the restart");
        }
        h.pending = Held::Pending::kNone;
        continue;
      }
      const v1::HierarchyInfo& info = *it->second;
      if (info.name() != h.name || info.input_points() != h.points) {
        faults->push_back(h.id + ": restored with another name or input");
      }
      const std::uint64_t version = info.version();
      const bool landed = h.pending == Held::Pending::kWrite && version == h.version + 1;
      if (version != h.version && !landed) {
        faults->push_back(h.id + ": version " + std::to_string(version) + " after the restart, " +
                          std::to_string(h.version) + " acknowledged" +
                          (in_flight ? " (a write in flight)" : ""));
      }
      h.pending = Held::Pending::kNone;
      if (version == 0) continue;
      std::string levels;
      std::uint64_t streamed = 0;
      const grpc::Status s = calls.lossless(h.id, &levels, &streamed);
      if (!s.ok()) {
        faults->push_back(h.id + ": version " + std::to_string(version) +
                          " unreadable after the restart: " + describe(s));
        continue;
      }
      if (landed) {
        h.version = version;
        h.levels = levels;
        h.levels_known = true;
        ++ledger.landed_unacked;
      } else if (h.levels_known && levels != h.levels) {
        faults->push_back(h.id + ": version " + std::to_string(version) +
                          " streams other bytes than when it was acknowledged");
      } else if (!h.levels_known) {
        h.levels = levels;
        h.levels_known = true;
      }
    }
  }
  // Hierarchies nobody was told of: uploads in flight at the kill, whole (their name and size).
  for (const auto& [id, info] : present) {
    if (claimed.count(id)) continue;
    bool adopted = false;
    for (Writer& writer : writers) {
      Ledger& ledger = writer.ledger();
      const auto it = ledger.pending_uploads.find(info->name());
      if (it == ledger.pending_uploads.end()) continue;
      if (info->input_points() != it->second || info->version() != 0) {
        faults->push_back(id + ": an upload in flight restored half (" +
                          std::to_string(info->input_points()) + " points, version " +
                          std::to_string(info->version()) + ")");
      }
      Held h;
      h.id = id;
      h.name = info->name();
      h.points = it->second;
      ledger.held.push_back(h);
      ledger.pending_uploads.erase(it);
      ++ledger.landed_unacked;
      adopted = true;
      break;
    }
    if (!adopted) faults->push_back(id + " (" + info->name() + "): nobody uploaded it");
  }
  for (Writer& writer : writers) writer.ledger().pending_uploads.clear();
}

// Uploads, analyses, edits and deletes from two writers against `mps-server --store sqlite:PATH`,
// kill -9 at a random moment (fixed seed: after 1..5 acknowledged analyses or edits, 0..1.5 times
// the last write's time), restart on the same file, check, 25 times.
TEST(CrashLoop, EveryAcknowledgedWriteSurvivesKill9AndNothingIsHalfWritten) {
  constexpr int kKills = 25;
  const fs::path dir = test::scratch_dir("crash-loop");
  const std::vector<std::string> flags = {"--store", "sqlite:" + (dir / "mps.db").string(),
                                          "--grace", "0.2"};
  std::mt19937_64 rng(2026);
  std::vector<Writer> writers;
  for (int w = 0; w < 2; ++w) writers.emplace_back(w, 100 + std::uint64_t(w));
  std::vector<std::string> faults;
  std::map<std::string, std::string> names;  // every id ever handed out -> its upload's name
  int survived = 0;
  int waited_for = 0;  // versions the killer waited for, in all
  Pace pace;
  const auto start = std::chrono::steady_clock::now();
  for (int round = 0; round <= kKills; ++round) {
    test::Server server(dir, flags, "round-" + std::to_string(round));
    Calls calls(server.address());
    const std::size_t before = faults.size();
    verify(calls, writers, &faults);
    // Ids are never handed out twice, across restarts too.
    for (Writer& w : writers) {
      for (const Held& h : w.ledger().held) {
        const auto [it, added] = names.emplace(h.id, h.name);
        if (!added && it->second != h.name) faults.push_back(h.id + ": handed out twice");
      }
    }
    if (round > 0 && faults.size() == before) ++survived;
    if (round == kKills) break;
    std::shared_mutex window;
    std::atomic<bool> killed{false};
    std::vector<std::vector<std::string>> writer_faults(writers.size());
    std::vector<std::thread> threads;
    for (std::size_t w = 0; w < writers.size(); ++w) {
      threads.emplace_back([&, w] {
        writers[w].run(server.address(), window, killed, pace, &writer_faults[w]);
      });
    }
    // After 1..5 acknowledged analyses or edits (each made a version; uploads and deletes come
    // between), a random fraction (0..1.5) of the last write's time. Counted in versions made,
    // so that what the writers have done by the end is the same on any machine.
    const int target = 1 + int(rng() % 5);
    waited_for += target;
    const int changes = pace.changes.load() + target;
    const auto give_up = std::chrono::steady_clock::now() + std::chrono::seconds(120);
    while (pace.changes.load() < changes && std::chrono::steady_clock::now() < give_up) {
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
    EXPECT_GE(pace.changes.load(), changes) << "round " << round << ": the writers stalled";
    std::uniform_real_distribution<double> fraction(0, 1.5);
    std::this_thread::sleep_for(
        std::chrono::microseconds(std::llround(fraction(rng) * double(pace.last_us.load()))));
    {
      std::unique_lock lock(window);
      killed.store(true);
      server.process().signal(SIGKILL);
    }
    for (std::thread& t : threads) t.join();
    EXPECT_EQ(server.process().wait(), 128 + SIGKILL);
    for (const auto& f : writer_faults) faults.insert(faults.end(), f.begin(), f.end());
  }
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  Ledger total;
  std::size_t live = 0;
  for (Writer& w : writers) {
    const Ledger& l = w.ledger();
    total.acked_uploads += l.acked_uploads;
    total.acked_analyses += l.acked_analyses;
    total.acked_edits += l.acked_edits;
    total.acked_deletes += l.acked_deletes;
    total.landed_unacked += l.landed_unacked;
    total.references_missed += l.references_missed;
    for (const Held& h : l.held) live += !h.deleted;
  }
  std::cerr << "crash loop: " << survived << " of " << kKills << " kills survived in " << seconds
            << " s; acknowledged " << total.acked_uploads << " uploads, " << total.acked_analyses
            << " analyses, " << total.acked_edits << " edits, " << total.acked_deletes
            << " deletes; " << total.landed_unacked
            << " writes in flight at a kill were found done; " << total.references_missed
            << " acknowledged just before a kill; " << live
            << " hierarchies held at the end\n";
  for (const std::string& f : faults) ADD_FAILURE() << f;
  EXPECT_EQ(survived, kKills);
  EXPECT_GE(total.acked_analyses + total.acked_edits, std::uint64_t(waited_for));
  EXPECT_GT(waited_for, kKills);
}

}  // namespace
}  // namespace mps::server
