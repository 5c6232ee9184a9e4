#include "store.h"
#include "store_records.h"

#include <sqlite3.h>

#include <filesystem>
#include <iostream>
#include <mutex>
#include <string_view>
#include <utility>

#include "auth.h"
#include "mps/error.h"
#include "sealed.h"

namespace mps::server {
std::unique_ptr<AnalysisClaim> Store::claim_analysis(const std::string&,
                                                     const std::function<bool()>&) {
  return std::make_unique<LocalClaim>();
}

std::uint64_t Store::put_input(const StoredEntry& entry, const PointSet& input,
                               const ByteQuota& quota) {
  const std::unique_ptr<InputWriter> writer = begin_input(entry.id);
  for (std::size_t first = 0; first < input.size(); first += kInputChunkPoints) {
    writer->append(input_slice(input, first, kInputChunkPoints));
  }
  return writer->commit(entry, quota);
}

PointSet Store::load_input(const std::string& id) {
  PointSet out;
  read_input(id, [&](PointSet chunk) {
    if (out.empty()) {
      out = std::move(chunk);
      return;
    }
    if (chunk.has_normals() != out.has_normals()) {
      throw StoreError("store: the input of '" + id + "' has chunks with and without normals");
    }
    if (chunk.attributes.size() != out.attributes.size()) {
      throw StoreError("store: the input of '" + id + "' has chunks with different attributes");
    }
    out.positions.insert(out.positions.end(), chunk.positions.begin(), chunk.positions.end());
    out.normals.insert(out.normals.end(), chunk.normals.begin(), chunk.normals.end());
    for (std::size_t k = 0; k < out.attributes.size(); ++k) {
      if (chunk.attributes[k].name != out.attributes[k].name ||
          chunk.attributes[k].components != out.attributes[k].components) {
        throw StoreError("store: the input of '" + id + "' has chunks with different attributes");
      }
      auto& values = out.attributes[k].values;
      values.insert(values.end(), chunk.attributes[k].values.begin(),
                    chunk.attributes[k].values.end());
    }
  });
  return out;
}

namespace {

// --- SQLite ---------------------------------------------------------------------------------

// The error of a failed SQLite call: StoreCorrupt, naming the file and what to do, when the
// database is damaged (every later write would fail the same way), StoreError otherwise.
[[noreturn]] void throw_sqlite_error(sqlite3* db, int rc, std::string why = {}) {
  if (why.empty()) why = sqlite3_errmsg(db);
  const int primary = rc & 0xff;
  if (primary != SQLITE_CORRUPT && primary != SQLITE_NOTADB) throw StoreError("store: " + why);
  const char* name = sqlite3_db_filename(db, "main");
  const std::string file = name != nullptr && *name != '\0' ? name : "the store";
  throw StoreCorrupt("store: the database " + file + " is damaged (" + why +
                     "): stop mps-server and restore the file from a backup, or recover what "
                     "it still holds with `sqlite3 " + file + " .recover | sqlite3 NEW.db` and "
                     "serve NEW.db");
}

class Statement {
 public:
  Statement(sqlite3* db, const char* sql) : db_(db) {
    const int rc = sqlite3_prepare_v2(db, sql, -1, &stmt_, nullptr);
    if (rc != SQLITE_OK) throw_sqlite_error(db, rc);
  }
  ~Statement() { sqlite3_finalize(stmt_); }
  Statement(const Statement&) = delete;
  Statement& operator=(const Statement&) = delete;

  Statement& bind(int i, std::string_view text) {
    check(sqlite3_bind_text(stmt_, i, text.data(), int(text.size()), SQLITE_TRANSIENT));
    return *this;
  }
  /// Without `copy`, `bytes` must outlive the statement's step().
  Statement& blob(int i, std::string_view bytes, bool copy = true) {
    check(sqlite3_bind_blob64(stmt_, i, bytes.data(), bytes.size(),
                              copy ? SQLITE_TRANSIENT : SQLITE_STATIC));
    return *this;
  }
  Statement& null(int i) {
    check(sqlite3_bind_null(stmt_, i));
    return *this;
  }
  Statement& bind(int i, std::uint64_t v) {
    check(sqlite3_bind_int64(stmt_, i, sqlite3_int64(v)));
    return *this;
  }
  /// True while there is a row.
  bool step() {
    const int rc = sqlite3_step(stmt_);
    if (rc == SQLITE_ROW) return true;
    if (rc == SQLITE_DONE) return false;
    throw_sqlite_error(db_, rc);
  }
  std::uint64_t u64(int column) const {
    return std::uint64_t(sqlite3_column_int64(stmt_, column));
  }
  std::string text(int column) const {
    const auto* p = static_cast<const char*>(sqlite3_column_blob(stmt_, column));
    return p ? std::string(p, std::size_t(sqlite3_column_bytes(stmt_, column))) : std::string();
  }
  bool is_null(int column) const { return sqlite3_column_type(stmt_, column) == SQLITE_NULL; }

 private:
  void check(int rc) const {
    if (rc != SQLITE_OK) throw_sqlite_error(db_, rc);
  }
  sqlite3* db_;
  sqlite3_stmt* stmt_ = nullptr;
};

class SqliteStore final : public Store {
 public:
  explicit SqliteStore(const std::string& path) {
    refuse_empty_file(path);
    if (sqlite3_open_v2(path.c_str(), &db_,
                        SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE | SQLITE_OPEN_FULLMUTEX,
                        nullptr) != SQLITE_OK) {
      const std::string why = db_ ? sqlite3_errmsg(db_) : "out of memory";
      sqlite3_close(db_);
      throw StoreError("store: cannot open " + path + ": " + why);
    }
    sqlite3_busy_timeout(db_, 5000);
    try {
      create_tables(path);
    } catch (const StoreError& e) {
      // "file is not a database", "database disk image is malformed": say which file.
      sqlite3_close(db_);
      throw StoreError("store: cannot open " + path + ": " + reason_of(e));
    }
  }
  // SQLite takes a 0-byte file for a new database: an empty file this server did not create (a
  // truncated copy, a botched restore) would start as an empty store, with ids from h1 again.
  // A brand-new store has no file yet; one with its log beside it holds what the log holds.
  static void refuse_empty_file(const std::string& path) {
    std::error_code error;
    if (!std::filesystem::is_regular_file(path, error)) return;
    if (std::filesystem::file_size(path, error) != 0 || error) return;
    const std::string wal = path + "-wal";
    if (std::filesystem::exists(wal, error) && std::filesystem::file_size(wal, error) > 0) return;
    throw StoreError("store: cannot open " + path +
                     ": the file is empty (0 bytes), which no store this server made is: "
                     "restore it from a backup, or remove it to start an empty store");
  }
  void create_tables(const std::string& path) {
    // WAL: a commit is one append to the log; synchronous=FULL: fsync'd before COMMIT returns,
    // so an acknowledged change survives kill -9 and power loss.
    exec("PRAGMA journal_mode=WAL");
    exec("PRAGMA synchronous=FULL");
    migrate(path);
    remove_orphan_chunks();
  }
  // Chunks with no hierarchy row are an upload a crash cut short (one server opens a file,
  // --data-dir's lock): they go. On malformed pages they cannot, and stay, unlisted and
  // uncounted (the store serves the rest).
  void remove_orphan_chunks() {
    try {
      Transaction t(*this);
      exec("DELETE FROM input_chunks WHERE id NOT IN (SELECT id FROM hierarchies)");
      t.commit();
    } catch (const StoreCorrupt& e) {
      std::cerr << "mps-server: " << e.what() << "; the chunks of uploads cut short stay\n";
    }
  }
  ~SqliteStore() override { sqlite3_close(db_); }

  std::vector<StoredEntry> list() override {
    std::lock_guard lock(mutex_);
    try {
      Statement s(db_, (kEntrySql + " GROUP BY h.id ORDER BY h.ord").c_str());
      std::vector<StoredEntry> out;
      while (s.step()) out.push_back(entry_of(s));
      return out;
    } catch (const StoreCorrupt& e) {
      std::cerr << "mps-server: " << e.what() << "; listing the hierarchies one by one\n";
    }
    // Malformed pages under some rows (the owner is stored after the input, so reading it walks
    // the input's pages): the listing index names every hierarchy without reading its row, and
    // each row that cannot be read is listed with its damage (every call that reads it answers
    // DATA_LOSS; Delete removes it).
    Statement s(db_,
                "SELECT id, ord, name, tenant FROM hierarchies INDEXED BY hierarchies_listing "
                "WHERE NOT EXISTS(SELECT 1 FROM counters c WHERE c.name = 'deleted:' || id) "
                "ORDER BY ord");
    std::vector<StoredEntry> out;
    while (s.step()) {
      StoredEntry listed{s.text(0), s.text(2), s.u64(1), 0, s.text(3)};
      try {
        if (std::optional<StoredEntry> found = find_locked(listed.id)) listed = std::move(*found);
      } catch (const StoreCorrupt& e) {
        listed.damage = reason_of(e);
      }
      out.push_back(std::move(listed));
    }
    return out;
  }

  std::uint64_t last_order() override {
    std::lock_guard lock(mutex_);
    Statement s(db_, "SELECT value FROM counters WHERE name = 'last_order'");
    return s.step() ? s.u64(0) : 0;
  }

  std::uint64_t next_order() override {
    std::lock_guard lock(mutex_);
    Transaction t(*this);
    Statement(db_,
              "INSERT INTO counters(name, value) VALUES('last_order', 1) "
              "ON CONFLICT(name) DO UPDATE SET value = value + 1")
        .step();
    Statement s(db_, "SELECT value FROM counters WHERE name = 'last_order'");
    s.step();
    const std::uint64_t order = s.u64(0);
    t.commit();
    return order;
  }

  std::optional<StoredEntry> find(const std::string& id) override {
    std::lock_guard lock(mutex_);
    return find_locked(id);
  }

  std::unique_ptr<InputWriter> begin_input(const std::string& id) override {
    return std::make_unique<Writer>(*this, id);
  }
  std::uint64_t put_version(const std::string& id, std::uint64_t version, const Model& model,
                            bool analysed, const AnalysisStats* analysis,
                            std::uint64_t keep_versions, const std::string& summary,
                            const ByteQuota& quota) override {
    const VersionRecord record = encode_version_record(model, analysed, analysis);
    std::lock_guard lock(mutex_);
    Transaction t(*this);
    const std::uint64_t before = quota.max_bytes > 0 ? tenant_bytes(quota.tenant) : 0;
    // The compare-and-set (BEGIN IMMEDIATE holds the database's write lock).
    {
      Statement held(db_,
                     "SELECT COALESCE((SELECT MAX(version) FROM versions WHERE id = ?1), 0), "
                     "EXISTS(SELECT 1 FROM hierarchies WHERE id = ?1)");
      held.bind(1, id).step();
      check_next_version(id, held.u64(1) != 0, held.u64(0), version);
    }
    insert_version(id, version, record);
    write_summary(id, summary);
    // Keep the newest keep_versions, and the row whose structure the oldest of them reads (its
    // own state is no longer listed: versions() starts at the oldest kept).
    if (prunes_versions(version, keep_versions)) {
      const std::uint64_t oldest = oldest_kept_version(version, keep_versions);
      Statement(db_,
                "DELETE FROM versions WHERE id = ?1 AND version < ?2 AND version IS NOT "
                "(SELECT MAX(version) FROM versions WHERE id = ?1 AND version <= ?2 AND "
                "structure IS NOT NULL)")
          .bind(1, id)
          .bind(2, oldest)
          .step();
      Statement(db_,
                "INSERT INTO counters(name, value) VALUES('oldest:' || ?1, ?2) "
                "ON CONFLICT(name) DO UPDATE SET value = MAX(value, excluded.value)")
          .bind(1, id)
          .bind(2, oldest)
          .step();
    }
    // After the pruning: a version that replaces one of the same size adds nothing.
    check_quota(quota, before, [&] { return tenant_bytes(quota.tenant); });
    const std::uint64_t stored = hierarchy_bytes(id);
    t.commit();
    return stored;
  }

  void put_summary(const std::string& id, std::uint64_t version,
                   const std::string& summary) override {
    std::lock_guard lock(mutex_);
    Transaction t(*this);
    const std::optional<StoredEntry> now = find_locked(id);
    if (now && now->version == version) write_summary(id, summary);
    t.commit();
  }

  void remove(const std::string& id) override {
    std::lock_guard lock(mutex_);
    try {
      Transaction t(*this);
      Statement(db_, "DELETE FROM versions WHERE id = ?").bind(1, id).step();
      Statement(db_, "DELETE FROM input_chunks WHERE id = ?").bind(1, id).step();
      Statement(db_, "DELETE FROM hierarchies WHERE id = ?").bind(1, id).step();
      Statement(db_, "DELETE FROM counters WHERE name = 'oldest:' || ?").bind(1, id).step();
      Statement(db_, "DELETE FROM summaries WHERE id = ?").bind(1, id).step();
      t.commit();
      return;
    } catch (const StoreCorrupt& e) {
      // Its rows sit on malformed pages that SQLite cannot free: the hierarchy is marked deleted
      // instead (a row of its own, on other pages), and list() and find() no longer see it.
      std::cerr << "mps-server: " << e.what() << "; '" << id << "' is marked deleted instead\n";
    }
    Transaction t(*this);
    Statement(db_,
              "INSERT INTO counters(name, value) VALUES('deleted:' || ?, 1) "
              "ON CONFLICT(name) DO NOTHING")
        .bind(1, id)
        .step();
    t.commit();
  }

  void read_input(const std::string& id,
                  const std::function<void(PointSet chunk)>& chunk) override {
    std::uint64_t chunks = 0;
    std::string whole;
    {
      std::lock_guard lock(mutex_);
      Statement s(db_,
                  "SELECT input, (SELECT COUNT(*) FROM input_chunks c WHERE c.id = h.id) FROM "
                  "hierarchies h WHERE id = ?");
      s.bind(1, id);
      if (!s.step()) throw StoreError("store: no hierarchy '" + id + "'");
      whole = s.text(0);
      chunks = s.u64(1);
    }
    // An input stored before chunks (schema 3) is its one record; a chunked one's is empty.
    if (!whole.empty()) {
      chunk(decode_input(std::string(unseal(whole, "the input of '" + id + "'"))));
      return;
    }
    // One chunk at a time, each under the lock for its read only.
    for (std::uint64_t seq = 0; seq < chunks; ++seq) {
      std::string record;
      {
        std::lock_guard lock(mutex_);
        Statement s(db_, "SELECT data FROM input_chunks WHERE id = ? AND seq = ?");
        s.bind(1, id).bind(2, seq);
        if (!s.step()) throw StoreError("store: the input of '" + id + "' was deleted");
        record = s.text(0);
      }
      const std::string what =
          "chunk " + std::to_string(seq) + " of the input of '" + id + "'";
      chunk(decode_input(std::string(unseal(record, what))));
    }
  }

  std::uint64_t input_chunk_rows() override {
    std::lock_guard lock(mutex_);
    Statement s(db_, "SELECT COUNT(*) FROM input_chunks");
    s.step();
    return s.u64(0);
  }

  std::vector<std::uint64_t> versions(const std::string& id) override {
    std::lock_guard lock(mutex_);
    const std::uint64_t oldest = oldest_held(id);
    Statement s(db_, "SELECT version FROM versions WHERE id = ? AND version >= ? ORDER BY version");
    s.bind(1, id).bind(2, oldest);
    std::vector<std::uint64_t> out;
    while (s.step()) out.push_back(s.u64(0));
    return out;
  }

  std::optional<StoredVersion> load_version(const std::string& id, std::uint64_t version,
                                            const StoredVersion* known) override {
    std::string state, structure, stats;
    std::uint64_t found = 0, analysis_version = 0;
    {
      std::lock_guard lock(mutex_);
      Statement row(db_,
                    version == 0
                        ? "SELECT version, state FROM versions WHERE id = ?1 AND version >= ?2 "
                          "ORDER BY version DESC LIMIT 1"
                        : "SELECT version, state FROM versions WHERE id = ?1 AND version >= ?2 "
                          "AND version = ?3");
      row.bind(1, id).bind(2, oldest_held(id));
      if (version != 0) row.bind(3, version);
      if (!row.step()) return std::nullopt;
      found = row.u64(0);
      state = std::string(unseal(row.text(1), "version " + std::to_string(found) + " of '" + id + "'"));
      Statement analysed(db_,
                         "SELECT version FROM versions WHERE id = ? AND version <= ? AND "
                         "structure IS NOT NULL ORDER BY version DESC LIMIT 1");
      analysed.bind(1, id).bind(2, found);
      if (!analysed.step()) throw StoreError("store: '" + id + "' has no analysed version");
      analysis_version = analysed.u64(0);
      const bool decode = needs_structure(known, analysis_version);
      Statement blob(db_, decode ? "SELECT analysis, structure FROM versions WHERE id = ? AND "
                                   "version = ?"
                                 : "SELECT analysis FROM versions WHERE id = ? AND version = ?");
      blob.bind(1, id).bind(2, analysis_version);
      if (!blob.step()) throw StoreError("store: '" + id + "' lost its analysis");
      if (!blob.is_null(0)) stats = blob.text(0);
      if (decode) structure = std::string(unseal(blob.text(1), "the analysis of '" + id + "'"));
    }
    StoredVersion out = assemble_version(found, analysis_version, state, structure, known);
    out.analysis = read_analysis(stats, id, [](std::string_view record, const std::string& what) {
      return std::string(unseal(record, what));
    });
    return out;
  }

 private:
  // id, name, order, latest version, tenant, summary, stored bytes. length() of a blob reads the
  // record's header, not the blob; the summaries have a table of their own, since reading a
  // column after a blob of megabytes walks the blob's overflow pages.
  static inline const std::string kEntrySql =
      "SELECT h.id, h.name, h.ord, COALESCE(MAX(v.version), 0), h.tenant, s.summary, "
      "length(h.input) + COALESCE(SUM(" + version_bytes_sql("length", "v.") + "), 0) + "
      "(SELECT COALESCE(SUM(length(c.data)), 0) FROM input_chunks c WHERE c.id = h.id) FROM "
      "hierarchies h LEFT JOIN versions v ON v.id = h.id LEFT JOIN summaries s ON s.id = h.id "
      "WHERE NOT EXISTS(SELECT 1 FROM counters c WHERE c.name = 'deleted:' || h.id)";

  // A row of kEntrySql; a damaged summary is left out, with the reason (List reads the
  // hierarchy itself instead).
  static StoredEntry entry_of(const Statement& s) {
    StoredEntry e{s.text(0), s.text(1), s.u64(2), s.u64(3), s.text(4)};
    if (!s.is_null(5)) {
      try {
        e.summary = std::string(unseal(s.text(5), "the summary of '" + e.id + "'"));
      } catch (const StoreError& error) {
        e.damage = reason_of(error);
      }
    }
    e.stored_bytes = s.u64(6);
    return e;
  }

  std::optional<StoredEntry> find_locked(const std::string& id) {
    Statement s(db_, (kEntrySql + " AND h.id = ? GROUP BY h.id").c_str());
    s.bind(1, id);
    if (!s.step()) return std::nullopt;
    return entry_of(s);
  }

  void write_summary(const std::string& id, const std::string& summary) {
    Statement(db_,
              "INSERT INTO summaries(id, summary) VALUES(?, ?) ON CONFLICT(id) DO UPDATE SET "
              "summary = excluded.summary")
        .bind(1, id)
        .blob(2, seal(summary))
        .step();
  }

  // Bytes of every record of `tenant`'s hierarchies (requires mutex_).
  std::uint64_t tenant_bytes(const std::string& tenant) {
    // The owners from the listing index: reading a row's tenant walks its input's pages, which
    // for one row on malformed pages would fail every write of the tenant.
    static const std::string sql =
        "WITH owned AS (SELECT id FROM hierarchies INDEXED BY hierarchies_listing WHERE tenant = "
        "?1 AND NOT EXISTS(SELECT 1 FROM counters c WHERE c.name = 'deleted:' || id)) SELECT "
        "COALESCE((SELECT SUM(length(input)) FROM hierarchies WHERE id IN owned), 0) + "
        "COALESCE((SELECT SUM(" + version_bytes_sql("length", "") + ") FROM versions WHERE id IN "
        "owned), 0) + COALESCE((SELECT SUM(length(data)) FROM input_chunks WHERE id IN owned), "
        "0)";
    Statement s(db_, sql.c_str());
    s.bind(1, tenant).step();
    return s.u64(0);
  }

  std::uint64_t hierarchy_bytes(const std::string& id) {
    const std::optional<StoredEntry> e = find_locked(id);
    return e ? e->stored_bytes : 0;
  }

  // Every record sealed; NULL for a structure an edit does not store and for statistics a
  // revert does not have.
  void insert_version(const std::string& id, std::uint64_t version, const VersionRecord& record) {
    Statement s(db_,
                "INSERT INTO versions(id, version, structure, state, analysis) "
                "VALUES(?, ?, ?, ?, ?)");
    s.bind(1, id).bind(2, version);
    if (record.analysed) {
      s.blob(3, seal(record.structure));
    } else {
      s.null(3);
    }
    s.blob(4, seal(record.state));
    if (record.has_analysis) {
      s.blob(5, seal(record.analysis));
    } else {
      s.null(5);
    }
    s.step();
  }

  // The schema's version, in SQLite's user_version: 0 (files of servers before owners, and new
  // files), 2 with hierarchies.tenant, 3 with the summaries List reads and the analysis
  // statistics beside each analysis, 4 with inputs in chunks (input_chunks; an input stored
  // before keeps its one record in hierarchies.input, a chunked one has an empty record there).
  // An older file is upgraded in place, in one transaction: its hierarchies belong to the default
  // tenant, and have no statistics and no summaries (List reads each once and writes its
  // summary). A newer one is refused, not guessed at.
  static constexpr std::uint64_t kSchemaVersion = 4;

  void migrate(const std::string& path) {
    std::uint64_t found = 0;
    {
      Statement s(db_, "PRAGMA user_version");
      if (s.step()) found = s.u64(0);
    }
    if (found > kSchemaVersion) {
      throw StoreError("store: " + path + " has schema version " + std::to_string(found) +
                       ", newer than this mps-server's " + std::to_string(kSchemaVersion));
    }
    Transaction t(*this);
    exec("CREATE TABLE IF NOT EXISTS counters(name TEXT PRIMARY KEY, value INTEGER NOT NULL)");
    // Appended, not "'" + ...: GCC 12's -Wrestrict false positive (bug 105329).
    std::string default_tenant = "'";
    default_tenant += kDefaultTenant;
    default_tenant += "'";
    std::string create = "CREATE TABLE IF NOT EXISTS hierarchies(id TEXT PRIMARY KEY, "
                         "ord INTEGER NOT NULL, name TEXT NOT NULL, input BLOB NOT NULL, "
                         "tenant TEXT NOT NULL DEFAULT ";
    create += default_tenant;
    create += ")";
    exec(create.c_str());
    // One row per version; `structure` (the analysed hierarchy) only on versions an analysis
    // made, an edit's row holds its own state.
    exec(
        "CREATE TABLE IF NOT EXISTS versions(id TEXT NOT NULL, version INTEGER NOT NULL, "
        "structure BLOB, state BLOB NOT NULL, analysis BLOB, PRIMARY KEY(id, version))");
    exec("CREATE TABLE IF NOT EXISTS summaries(id TEXT PRIMARY KEY, summary BLOB NOT NULL)");
    // An input's chunks, numbered from 0 (kInputChunkPoints points each, sealed). An upload
    // writes them before its hierarchy's row (InputWriter): chunks without a row are an upload
    // under way or one cut short by a crash. One server opens a file (--data-dir's lock), so at
    // its open they are the latter, and go.
    exec("CREATE TABLE IF NOT EXISTS input_chunks(id TEXT NOT NULL, seq INTEGER NOT NULL, "
         "data BLOB NOT NULL, PRIMARY KEY(id, seq))");
    bool has_tenant = false;
    {
      Statement columns(db_, "SELECT 1 FROM pragma_table_info('hierarchies') "
                             "WHERE name = 'tenant'");
      has_tenant = columns.step();
    }
    if (!has_tenant) {
      std::string add = "ALTER TABLE hierarchies ADD COLUMN tenant TEXT NOT NULL DEFAULT ";
      add += default_tenant;
      exec(add.c_str());
    }
    bool has_analysis = false;
    {
      Statement columns(db_,
                        "SELECT 1 FROM pragma_table_info('versions') "
                        "WHERE name = 'analysis'");
      has_analysis = columns.step();
    }
    if (!has_analysis) exec("ALTER TABLE versions ADD COLUMN analysis BLOB");
    // What list() reads of a hierarchy whose row sits on malformed pages (a covering index: the
    // owner without the row); built from the rows when a file without it is opened.
    exec("CREATE INDEX IF NOT EXISTS hierarchies_listing ON hierarchies(id, ord, name, tenant)");
    std::string version = "PRAGMA user_version = ";
    version += std::to_string(kSchemaVersion);
    exec(version.c_str());
    t.commit();
  }

  // An input as it arrives: each chunk committed on its own (a transaction held for the whole
  // upload would hold the database's write lock as long as a slow client sends), under the id
  // of a hierarchy whose row does not exist yet, so that nothing lists or counts it; commit()
  // writes the row. Abandoned, it deletes its chunks (or the next open does, after a crash).
  class Writer final : public InputWriter {
   public:
    Writer(SqliteStore& store, std::string id) : store_(store), id_(std::move(id)) {}
    ~Writer() override {
      if (committed_ || next_ == 0) return;
      try {
        std::lock_guard lock(store_.mutex_);
        Transaction t(store_);
        Statement(store_.db_, "DELETE FROM input_chunks WHERE id = ?").bind(1, id_).step();
        t.commit();
      } catch (const std::exception& e) {
        std::cerr << "mps-server: cannot remove the chunks of the abandoned upload '" << id_
                  << "' (the next start removes them): " << e.what() << "\n";
      }
    }

    void append(const PointSet& chunk) override {
      const std::string record = seal(encode_input(chunk));
      std::lock_guard lock(store_.mutex_);
      Transaction t(store_);
      Statement(store_.db_, "INSERT INTO input_chunks(id, seq, data) VALUES(?, ?, ?)")
          .bind(1, id_)
          .bind(2, next_)
          .blob(3, record, /*copy=*/false)
          .step();
      t.commit();
      ++next_;
    }

    std::uint64_t commit(const StoredEntry& entry, const ByteQuota& quota) override {
      if (entry.id != id_ || committed_) throw StoreError("store: a misused input writer");
      std::lock_guard lock(store_.mutex_);
      Transaction t(store_);
      const std::uint64_t before = quota.max_bytes > 0 ? store_.tenant_bytes(quota.tenant) : 0;
      Statement(store_.db_,
                "INSERT INTO hierarchies(id, ord, name, input, tenant) VALUES(?, ?, ?, ?, ?)")
          .bind(1, entry.id)
          .bind(2, entry.order)
          .bind(3, entry.name)
          .blob(4, std::string_view("", 0))  // not null: a null pointer binds NULL
          .bind(5, entry.tenant)
          .step();
      store_.write_summary(entry.id, entry.summary);
      check_quota(quota, before, [&] { return store_.tenant_bytes(quota.tenant); });
      Statement(store_.db_,
                "INSERT INTO counters(name, value) VALUES('last_order', ?) "
                "ON CONFLICT(name) DO UPDATE SET value = MAX(value, excluded.value)")
          .bind(1, entry.order)
          .step();
      const std::uint64_t stored = store_.hierarchy_bytes(entry.id);
      t.commit();
      committed_ = true;
      return stored;
    }

   private:
    SqliteStore& store_;
    const std::string id_;
    std::uint64_t next_ = 0;
    bool committed_ = false;
  };

  // BEGIN IMMEDIATE .. COMMIT; rolled back if not committed.
  class Transaction {
   public:
    explicit Transaction(SqliteStore& store) : store_(store) { store_.exec("BEGIN IMMEDIATE"); }
    ~Transaction() {
      if (!done_) sqlite3_exec(store_.db_, "ROLLBACK", nullptr, nullptr, nullptr);
    }
    void commit() {
      store_.exec("COMMIT");
      done_ = true;
    }

   private:
    SqliteStore& store_;
    bool done_ = false;
  };

  // The oldest version still listed (requires mutex_): put_version's pruning moves it up.
  std::uint64_t oldest_held(const std::string& id) {
    Statement s(db_, "SELECT value FROM counters WHERE name = 'oldest:' || ?");
    s.bind(1, id);
    return s.step() ? s.u64(0) : 0;
  }

  void exec(const char* sql) {
    char* error = nullptr;
    const int rc = sqlite3_exec(db_, sql, nullptr, nullptr, &error);
    if (rc != SQLITE_OK) {
      const std::string why = error ? error : "unknown error";
      sqlite3_free(error);
      throw_sqlite_error(db_, rc, why);
    }
  }

  sqlite3* db_ = nullptr;
  std::mutex mutex_;
};

}  // namespace

std::unique_ptr<Store> open_store(const std::string& url) {
  constexpr std::string_view kSqlite = "sqlite:";
  if (url.rfind(kSqlite, 0) == 0 && url.size() > kSqlite.size()) {
    return std::make_unique<SqliteStore>(url.substr(kSqlite.size()));
  }
  for (const std::string_view scheme : {"postgresql://", "postgres://"}) {
    if (url.rfind(scheme, 0) == 0) return open_postgres_store(url);
  }
  throw std::invalid_argument(
      "--store needs sqlite:PATH or postgresql://USER@HOST:PORT/DB, got '" + url + "'");
}

}  // namespace mps::server
