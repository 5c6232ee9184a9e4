// The PostgreSQL store: one database shared by every replica.
//
// Why libpq rather than libpqxx: the listener needs the connection's socket, PQconsumeInput and
// PQnotifies in its own poll loop, and the analysis claim an asynchronous query that can be
// cancelled; libpq gives both directly, and its parameters and results in binary format move
// bytea without the hex encoding of the text protocol (which doubles a 100 MiB structure).
// libpqxx would wrap the same calls in a second dependency; the RAII this store needs is
// postgres_session.h.
//
// Why bytea rather than large objects: a row's payloads then live and die with the row, in the
// same transaction (a version deleted by pruning or a hierarchy deleted takes its bytes along;
// large objects need lo_unlink or vacuumlo, or they leak), they are read in one query, and a
// value may reach 1 GB, above anything the upload limits let in. Large objects would only pay for
// reading a payload piecewise, which no caller does (every payload is decoded whole). The
// columns are STORAGE EXTERNAL: out of line but not compressed, since lossless doubles and Draco
// bytes do not compress and pglz would only cost time.
//
// What is serialized where: put_version locks the hierarchy's row (SELECT ... FOR UPDATE) and
// compares its version, so of two replicas committing on the same version one wins and the other
// gets StoreConflict; the transaction also sends NOTIFY mps_changes 'ID VERSION', which each
// replica's listener (its own connection, LISTEN) hands to the registry as soon as the commit is
// visible. An analysis holds a session-level advisory lock on a connection of its own: a replica
// that dies closes that connection, and PostgreSQL releases the claim at once.

#include <libpq-fe.h>
#include <poll.h>
#include <unistd.h>

#include <atomic>
#include <cerrno>
#include <chrono>
#include <condition_variable>
#include <cstring>
#include <iostream>
#include <mutex>
#include <string_view>
#include <thread>
#include <utility>

#include "auth.h"
#include "postgres_session.h"
#include "store.h"
#include "store_records.h"

namespace mps::server {
namespace {

constexpr const char* kChannel = "mps_changes";
/// The first key of the analysis claims' advisory locks (the second is the hierarchy's order).
constexpr int kClaimSpace = 7170342;
/// Connections the store's queries share (the listener and each analysis claim have their own).
constexpr std::size_t kPoolSize = 4;
/// How long a replica waits for PostgreSQL at start.
constexpr std::chrono::seconds kStartupWait{30};

using pg::Connection;
using pg::Params;
using pg::Pool;
using pg::Rows;
using pg::Transaction;
using pg::without_newline;

std::string replica_name() {
  char host[256] = {};
  gethostname(host, sizeof host - 1);
  return std::string(host) + ":" + std::to_string(getpid());
}

// id, name, order, latest version, tenant, summary, stored bytes (octet_length of a TOASTed value
// reads its pointer, not the value).
const std::string kEntrySql =
    "SELECT h.id, h.name, h.ord, h.version, h.tenant, h.summary, (octet_length(h.input) + "
    "COALESCE((SELECT SUM(" + version_bytes_sql("octet_length", "v.") + ") FROM versions v "
    "WHERE v.id = h.id), 0) + COALESCE((SELECT SUM(octet_length(c.data)) FROM input_chunks c "
    "WHERE c.id = h.id), 0))::bigint FROM hierarchies h";

// A row of kEntrySql.
StoredEntry entry_of(const Rows& rows, int row) {
  StoredEntry e{rows.bytes(row, 0), rows.bytes(row, 1), rows.u64(row, 2), rows.u64(row, 3),
                rows.bytes(row, 4)};
  if (!rows.is_null(row, 5)) e.summary = rows.bytes(row, 5);
  e.stored_bytes = rows.u64(row, 6);
  return e;
}

// --- the listener: LISTEN on a connection of its own, in a thread of its own -------------------

class Listener {
 public:
  Listener(std::string url, std::function<void(const StoreChange&)> deliver)
      : url_(std::move(url)), deliver_(std::move(deliver)) {
    if (pipe(wake_) != 0) throw StoreError("store: cannot create the listener's pipe");
    thread_ = std::thread([this] { run(); });
  }
  ~Listener() {
    stop_.store(true);
    const char byte = 0;
    (void)!write(wake_[1], &byte, 1);
    thread_.join();
    close(wake_[0]);
    close(wake_[1]);
  }

 private:
  // Waits up to `ms` for the wake pipe; true when asked to stop.
  bool pause(int ms) {
    pollfd fd{wake_[0], POLLIN, 0};
    poll(&fd, 1, ms);
    return stop_.load();
  }

  void run() {
    bool connected_before = false;
    while (!stop_.load()) {
      std::unique_ptr<Connection> c;
      try {
        c = std::make_unique<Connection>(url_);
        c->exec((std::string("LISTEN ") + kChannel).c_str());
      } catch (const StoreError& e) {
        std::cerr << "mps-server: store listener: " << e.what() << "; retrying\n";
        if (pause(500)) return;
        continue;
      }
      // Changes committed while no connection listened were missed: check everything again.
      if (connected_before) deliver_(StoreChange{});
      connected_before = true;
      while (!stop_.load()) {
        pollfd fds[2] = {{PQsocket(c->raw()), POLLIN, 0}, {wake_[0], POLLIN, 0}};
        if (poll(fds, 2, -1) < 0 && errno != EINTR) break;
        if (stop_.load()) return;
        if (fds[0].revents == 0) continue;
        if (PQconsumeInput(c->raw()) == 0) break;  // the connection is gone: reconnect
        while (PGnotify* n = PQnotifies(c->raw())) {
          deliver_(parse(n->extra));
          PQfreemem(n);
        }
      }
      std::cerr << "mps-server: store listener lost its connection; reconnecting\n";
      if (pause(100)) return;
    }
  }

  // "ID VERSION" or "ID deleted".
  static StoreChange parse(const char* payload) {
    StoreChange change;
    const std::string_view text(payload);
    const auto space = text.find(' ');
    change.id = std::string(text.substr(0, space));
    const std::string_view rest = space == std::string_view::npos ? "" : text.substr(space + 1);
    if (rest == "deleted") {
      change.deleted = true;
    } else {
      for (char ch : rest) {
        if (ch < '0' || ch > '9') break;
        change.version = change.version * 10 + std::uint64_t(ch - '0');
      }
    }
    return change;
  }

  const std::string url_;
  const std::function<void(const StoreChange&)> deliver_;
  int wake_[2] = {-1, -1};
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

// --- the analysis claim -----------------------------------------------------------------------

class PostgresClaim final : public AnalysisClaim {
 public:
  PostgresClaim(std::unique_ptr<Connection> c, std::string id)
      : c_(std::move(c)), id_(std::move(id)) {}
  // Closing the session releases the advisory lock.
  ~PostgresClaim() override = default;

  void finish(const std::string& outcome) override {
    try {
      c_->exec("UPDATE analysis_jobs SET state = $2, finished = now() WHERE id = $1",
               Params().text(id_).text(outcome));
    } catch (const StoreError& e) {
      // The record is for people; the lock goes with the connection whatever happens here.
      std::cerr << "mps-server: cannot record the end of the analysis of '" << id_
                << "': " << e.what() << "\n";
    }
  }

 private:
  std::unique_ptr<Connection> c_;
  std::string id_;
};

// --- an input as it arrives -------------------------------------------------------------------

// One transaction on a connection of its own (a slow upload must not hold one of the pool's) for
// the whole upload: its chunks, then the hierarchy's row. Nothing is visible to another session
// before the commit, and a writer abandoned, or a replica that dies, rolls it all back.
class Writer final : public InputWriter {
 public:
  Writer(const std::string& url, std::string id)
      : c_(std::make_unique<Connection>(url)), t_(*c_), id_(std::move(id)) {}

  void append(const PointSet& chunk) override {
    const std::string bytes = encode_input(chunk);
    c_->exec("INSERT INTO input_chunks(id, seq, data) VALUES($1, $2, $3)",
             Params().text(id_).u64(next_).bytes(bytes));
    ++next_;
  }

  std::uint64_t commit(const StoredEntry& entry, const ByteQuota& quota) override;

 private:
  std::unique_ptr<Connection> c_;
  Transaction t_;
  const std::string id_;
  std::uint64_t next_ = 0;
  bool committed_ = false;
};

// --- the store --------------------------------------------------------------------------------

class PostgresStore final : public Store {
  friend class Writer;  // its commit writes the hierarchy's row as put_input did

 public:
  explicit PostgresStore(std::string url) : url_(std::move(url)), pool_(url_, kPoolSize) {
    // A replica may start before its database (compose, an orchestrator): it waits a while.
    const auto give_up = std::chrono::steady_clock::now() + kStartupWait;
    for (bool said = false;;) {
      try {
        create_schema();
        return;
      } catch (const StoreUnavailable& e) {
        if (std::chrono::steady_clock::now() > give_up) throw;
        if (!said) {
          std::cerr << "mps-server: waiting up to " << kStartupWait.count()
                    << " s for PostgreSQL (" << e.what() << ")\n";
          said = true;
        }
        std::this_thread::sleep_for(std::chrono::milliseconds(500));
      }
    }
  }

  ~PostgresStore() override { watch({}); }

 private:
  void create_schema() {
    auto c = pool_.acquire();
    Transaction t(*c);
    // Replicas that start together create the schema one at a time.
    c->exec("SELECT pg_advisory_xact_lock(7170341)");
    // The owner's column, as the SQLite store keeps it: hierarchies stored before owners (none
    // here yet) belong to the default tenant.
    const std::string tenant_column =
        std::string("tenant text NOT NULL DEFAULT '") + std::string(kDefaultTenant) + "'";
    const std::string create_hierarchies =
        "CREATE TABLE IF NOT EXISTS hierarchies(id text PRIMARY KEY, ord bigint NOT NULL UNIQUE, "
        "name text NOT NULL, input bytea NOT NULL, version bigint NOT NULL DEFAULT 0, oldest "
        "bigint NOT NULL DEFAULT 0, " + tenant_column + ")";
    const std::string add_tenant =
        "ALTER TABLE hierarchies ADD COLUMN IF NOT EXISTS " + tenant_column;
    // Added after the first release of this schema, as the SQLite store's schema 3: what List
    // shows of the latest version, and the statistics beside each analysis (NULL in older rows).
    for (const char* sql : {
             "CREATE SEQUENCE IF NOT EXISTS hierarchy_order",
             // `version` is the latest version (the compare-and-set's), `oldest` the oldest one
             // listed (0 until pruning starts): SQLite keeps the latter as 'oldest:ID' counters.
             create_hierarchies.c_str(),
             add_tenant.c_str(),
             "ALTER TABLE hierarchies ALTER COLUMN input SET STORAGE EXTERNAL",
             // One row per version; `structure` (the analysed hierarchy) only on versions an
             // analysis made, an edit's row holds its own state.
             "CREATE TABLE IF NOT EXISTS versions(id text NOT NULL REFERENCES hierarchies(id) ON "
             "DELETE CASCADE, version bigint NOT NULL, structure bytea, state bytea NOT NULL, "
             "PRIMARY KEY(id, version))",
             "ALTER TABLE versions ALTER COLUMN structure SET STORAGE EXTERNAL, ALTER COLUMN "
             "state SET STORAGE EXTERNAL",
             "ALTER TABLE hierarchies ADD COLUMN IF NOT EXISTS summary bytea",
             // An input's chunks, numbered from 0 (kInputChunkPoints points each); a chunked
             // input's hierarchies.input is empty, one stored before chunks keeps its record
             // there. The key is checked at commit: an upload writes its chunks first.
             "CREATE TABLE IF NOT EXISTS input_chunks(id text NOT NULL REFERENCES "
             "hierarchies(id) ON DELETE CASCADE DEFERRABLE INITIALLY DEFERRED, seq bigint NOT "
             "NULL, data bytea NOT NULL, PRIMARY KEY(id, seq))",
             "ALTER TABLE input_chunks ALTER COLUMN data SET STORAGE EXTERNAL",
             "ALTER TABLE versions ADD COLUMN IF NOT EXISTS analysis bytea",
             // The last analysis of each hierarchy: who ran it and how it ended ('running' while
             // the replica holds its claim).
             "CREATE TABLE IF NOT EXISTS analysis_jobs(id text PRIMARY KEY REFERENCES "
             "hierarchies(id) ON DELETE CASCADE, ord bigint NOT NULL, replica text NOT NULL, "
             "state text NOT NULL, started timestamptz NOT NULL, finished timestamptz)",
             // What a person reads: a 'running' job whose claim nobody holds any more is
             // 'abandoned' (its replica died), never stuck.
             "CREATE OR REPLACE VIEW analysis_job_states AS SELECT j.id, j.replica, j.started, "
             "j.finished, CASE WHEN j.state <> 'running' THEN j.state WHEN EXISTS (SELECT 1 "
             "FROM pg_locks l WHERE l.locktype = 'advisory' AND l.granted AND l.classid = "
             "7170342::oid AND l.objid = (j.ord & 2147483647)::oid AND l.objsubid = 2) THEN "
             "'running' ELSE 'abandoned' END AS state FROM analysis_jobs j",
         }) {
      c->exec(sql);
    }
    t.commit();
  }

 public:
  std::vector<StoredEntry> list() override {
    auto c = pool_.acquire();
    const Rows rows = c->exec((kEntrySql + " ORDER BY h.ord").c_str());
    std::vector<StoredEntry> out;
    for (int r = 0; r < rows.count(); ++r) out.push_back(entry_of(rows, r));
    return out;
  }

  std::uint64_t last_order() override {
    auto c = pool_.acquire();
    return c->exec("SELECT CASE WHEN is_called THEN last_value ELSE 0 END FROM hierarchy_order")
        .u64(0, 0);
  }

  std::uint64_t next_order() override {
    auto c = pool_.acquire();
    return c->exec("SELECT nextval('hierarchy_order')").u64(0, 0);
  }

  std::optional<StoredEntry> find(const std::string& id) override {
    auto c = pool_.acquire();
    const Rows rows =
        c->exec((kEntrySql + " WHERE h.id = $1").c_str(), Params().text(id));
    if (rows.count() == 0) return std::nullopt;
    return entry_of(rows, 0);
  }

  std::uint64_t put_version(const std::string& id, std::uint64_t version, const Model& model,
                            bool analysed, const AnalysisStats* analysis,
                            std::uint64_t keep_versions, const std::string& summary,
                            const ByteQuota& quota) override {
    const VersionRecord record = encode_version_record(model, analysed, analysis);
    auto c = pool_.acquire();
    Transaction t(*c);
    const std::uint64_t before = tenant_bytes(*c, quota);
    // The compare-and-set: the row lock makes a second writer wait for the first's commit, and
    // then read the version it committed.
    const Rows held =
        c->exec("SELECT version FROM hierarchies WHERE id = $1 FOR UPDATE", Params().text(id));
    check_next_version(id, held.count() != 0, held.count() != 0 ? held.u64(0, 0) : 0, version);
    insert_version(*c, id, version, record);
    // Keep the newest keep_versions, and the row whose structure the oldest of them reads (as
    // the SQLite store does).
    std::uint64_t oldest = 0;
    if (prunes_versions(version, keep_versions)) {
      oldest = oldest_kept_version(version, keep_versions);
      c->exec("DELETE FROM versions WHERE id = $1 AND version < $2 AND version IS DISTINCT FROM "
              "(SELECT MAX(version) FROM versions WHERE id = $1 AND version <= $2 AND "
              "structure IS NOT NULL)",
              Params().text(id).u64(oldest));
    }
    c->exec(
        "UPDATE hierarchies SET version = $2, oldest = GREATEST(oldest, $3), summary = $4 "
        "WHERE id = $1",
        Params().text(id).u64(version).u64(oldest).bytes(summary));
    // After the pruning, as the SQLite store.
    check_quota(quota, before, [&] { return tenant_bytes(*c, quota); });
    const std::uint64_t stored = hierarchy_bytes(*c, id);
    notify(*c, id + " " + std::to_string(version));
    t.commit();
    return stored;
  }

  void put_summary(const std::string& id, std::uint64_t version,
                   const std::string& summary) override {
    auto c = pool_.acquire();
    c->exec("UPDATE hierarchies SET summary = $3 WHERE id = $1 AND version = $2",
            Params().text(id).u64(version).bytes(summary));
  }

  void remove(const std::string& id) override {
    auto c = pool_.acquire();
    Transaction t(*c);
    c->exec("DELETE FROM hierarchies WHERE id = $1", Params().text(id));  // versions cascade
    notify(*c, id + " deleted");
    t.commit();
  }

  void read_input(const std::string& id,
                  const std::function<void(PointSet chunk)>& chunk) override {
    std::string whole;
    std::uint64_t chunks = 0;
    {
      auto c = pool_.acquire();
      const Rows rows = c->exec(
          "SELECT input, (SELECT COUNT(*) FROM input_chunks c WHERE c.id = h.id) FROM "
          "hierarchies h WHERE id = $1",
          Params().text(id));
      if (rows.count() == 0) throw StoreError("store: no hierarchy '" + id + "'");
      whole = rows.bytes(0, 0);
      chunks = rows.u64(0, 1);
    }
    // An input stored before chunks is its one record; a chunked one's is empty.
    if (!whole.empty()) {
      chunk(decode_input(whole));
      return;
    }
    // Committed chunks never change (they go with their hierarchy): one query, and one pooled
    // connection, per chunk, none held while the caller works on a chunk.
    for (std::uint64_t seq = 0; seq < chunks; ++seq) {
      std::string bytes;
      {
        auto c = pool_.acquire();
        const Rows rows = c->exec("SELECT data FROM input_chunks WHERE id = $1 AND seq = $2",
                                  Params().text(id).u64(seq));
        if (rows.count() == 0) throw StoreError("store: the input of '" + id + "' was deleted");
        bytes = rows.bytes(0, 0);
      }
      chunk(decode_input(bytes));
    }
  }

  std::uint64_t input_chunk_rows() override {
    auto c = pool_.acquire();
    return c->exec("SELECT COUNT(*) FROM input_chunks").u64(0, 0);
  }

  std::unique_ptr<InputWriter> begin_input(const std::string& id) override {
    return std::make_unique<Writer>(url_, id);
  }

  std::vector<std::uint64_t> versions(const std::string& id) override {
    auto c = pool_.acquire();
    const Rows rows = c->exec(
        "SELECT v.version FROM versions v JOIN hierarchies h ON h.id = v.id WHERE v.id = $1 AND "
        "v.version >= h.oldest ORDER BY v.version",
        Params().text(id));
    std::vector<std::uint64_t> out;
    for (int r = 0; r < rows.count(); ++r) out.push_back(rows.u64(r, 0));
    return out;
  }

  std::optional<StoredVersion> load_version(const std::string& id, std::uint64_t version,
                                            const StoredVersion* known) override {
    std::string state, structure, stats;
    std::uint64_t found = 0, analysis_version = 0;
    {
      auto c = pool_.acquire();
      // One snapshot for the three reads, so that a pruning commit between them cannot remove
      // the analysis the version reads.
      Transaction t(*c, "BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY");
      Params p;
      p.text(id);
      if (version != 0) p.u64(version);
      const Rows row = c->exec(
          version == 0 ? "SELECT v.version, v.state FROM versions v JOIN hierarchies h ON h.id = "
                         "v.id WHERE v.id = $1 AND v.version >= h.oldest ORDER BY v.version "
                         "DESC LIMIT 1"
                       : "SELECT v.version, v.state FROM versions v JOIN hierarchies h ON h.id = "
                         "v.id WHERE v.id = $1 AND v.version >= h.oldest AND v.version = $2",
          p);
      if (row.count() == 0) return std::nullopt;
      found = row.u64(0, 0);
      state = row.bytes(0, 1);
      const Rows analysed = c->exec(
          "SELECT MAX(version) FROM versions WHERE id = $1 AND version <= $2 AND structure IS "
          "NOT NULL",
          Params().text(id).u64(found));
      if (analysed.is_null(0, 0)) throw StoreError("store: '" + id + "' has no analysed version");
      analysis_version = analysed.u64(0, 0);
      const bool decode = needs_structure(known, analysis_version);
      const Rows blob = c->exec(decode ? "SELECT analysis, structure FROM versions WHERE id = $1 "
                                         "AND version = $2"
                                       : "SELECT analysis FROM versions WHERE id = $1 AND "
                                         "version = $2",
                                Params().text(id).u64(analysis_version));
      if (blob.count() == 0) throw StoreError("store: '" + id + "' lost its analysis");
      if (!blob.is_null(0, 0)) stats = blob.bytes(0, 0);
      if (decode) structure = blob.bytes(0, 1);
      t.commit();
    }
    StoredVersion out = assemble_version(found, analysis_version, state, structure, known);
    out.analysis = read_analysis(stats, id, [](std::string_view record, const std::string&) {
      return std::string(record);
    });
    return out;
  }

  bool shared() const override { return true; }

  void watch(std::function<void(const StoreChange&)> on_change) override {
    std::lock_guard lock(watch_mutex_);
    listener_.reset();  // joins its thread: no call runs once this returns
    if (on_change) listener_ = std::make_unique<Listener>(url_, std::move(on_change));
  }

  std::unique_ptr<AnalysisClaim> claim_analysis(const std::string& id,
                                                const std::function<bool()>& give_up) override {
    // A session of its own: the advisory lock lives as long as it, and no longer.
    auto c = std::make_unique<Connection>(url_);
    const Rows ord = c->exec("SELECT ord FROM hierarchies WHERE id = $1", Params().text(id));
    if (ord.count() == 0) throw StoreConflict("store: '" + id + "' was deleted", 0, true);
    const std::uint64_t order = ord.u64(0, 0);
    if (!wait_for_lock(*c, order, give_up)) return nullptr;
    const Rows previous = c->exec(
        "SELECT replica, state, started::text FROM analysis_jobs WHERE id = $1", Params().text(id));
    if (previous.count() > 0 && previous.bytes(0, 1) == "running") {
      // Its replica died holding the claim (the lock went with its connection).
      std::cerr << "mps-server: the analysis of '" << id << "' that " << previous.bytes(0, 0)
                << " started at " << previous.bytes(0, 2)
                << " was abandoned (its replica is gone); running it here\n";
    }
    c->exec("INSERT INTO analysis_jobs(id, ord, replica, state, started) VALUES($1, $2, $3, "
            "'running', now()) ON CONFLICT (id) DO UPDATE SET ord = excluded.ord, replica = "
            "excluded.replica, state = 'running', started = now(), finished = NULL",
            Params().text(id).u64(order).text(replica_));
    return std::make_unique<PostgresClaim>(std::move(c), id);
  }

 private:
  // Bytes of every record of the quota's tenant, inside the write's transaction; with a quota,
  // the tenant's writes are serialized first (a transaction-level advisory lock), so that two
  // replicas cannot both pass the check (0 without a quota).
  static std::uint64_t tenant_bytes(Connection& c, const ByteQuota& quota) {
    if (quota.max_bytes == 0) return 0;
    c.exec("SELECT pg_advisory_xact_lock(7170343, hashtext($1))", Params().text(quota.tenant));
    static const std::string sql =
        "SELECT (COALESCE((SELECT SUM(octet_length(input)) FROM hierarchies WHERE tenant = $1), "
        "0) + COALESCE((SELECT SUM(" + version_bytes_sql("octet_length", "v.") + ") FROM "
        "versions v JOIN hierarchies h ON h.id = v.id WHERE h.tenant = $1), 0) + "
        "COALESCE((SELECT SUM(octet_length(c.data)) FROM input_chunks c JOIN hierarchies h ON "
        "h.id = c.id WHERE h.tenant = $1), 0))::bigint";
    return c.exec(sql.c_str(), Params().text(quota.tenant)).u64(0, 0);
  }

  // NULL for a structure an edit does not store and for statistics a revert does not have.
  static void insert_version(Connection& c, const std::string& id, std::uint64_t version,
                             const VersionRecord& record) {
    Params row;
    row.text(id).u64(version).bytes(record.state);
    if (record.analysed) row.bytes(record.structure);
    if (record.has_analysis) row.bytes(record.analysis);
    const std::string insert =
        std::string(
            "INSERT INTO versions(id, version, state, structure, analysis) VALUES($1, $2, "
            "$3, ") +
        (record.analysed ? "$4" : "NULL") + ", " +
        (record.has_analysis ? (record.analysed ? "$5" : "$4") : "NULL") + ")";
    c.exec(insert.c_str(), row);
  }

  static std::uint64_t hierarchy_bytes(Connection& c, const std::string& id) {
    const Rows rows =
        c.exec((kEntrySql + " WHERE h.id = $1").c_str(), Params().text(id));
    return rows.count() > 0 ? rows.u64(0, 6) : 0;
  }

  static void notify(Connection& c, const std::string& payload) {
    c.exec("SELECT pg_notify($1, $2)", Params().text(kChannel).text(payload));
  }

  // pg_advisory_lock, sent asynchronously so that a call that gives up can cancel the wait; true
  // once held.
  static bool wait_for_lock(Connection& c, std::uint64_t order,
                            const std::function<bool()>& give_up) {
    const std::string key = std::to_string(order & 0x7fffffff);
    const char* values[] = {key.c_str()};
    const std::string sql =
        "SELECT pg_advisory_lock(" + std::to_string(kClaimSpace) + ", $1::int4)";
    if (PQsendQueryParams(c.raw(), sql.c_str(), 1, nullptr, values, nullptr, nullptr, 1) == 0) {
      throw StoreUnavailable("store: " + without_newline(PQerrorMessage(c.raw())));
    }
    for (;;) {
      pollfd fd{PQsocket(c.raw()), POLLIN, 0};
      poll(&fd, 1, 20);
      if (fd.revents != 0 && PQconsumeInput(c.raw()) == 0) {
        throw StoreUnavailable("store: " + without_newline(PQerrorMessage(c.raw())));
      }
      if (PQisBusy(c.raw()) == 0) break;
      if (give_up && give_up()) {
        if (PGcancel* cancel = PQgetCancel(c.raw())) {
          char error[256];
          PQcancel(cancel, error, sizeof error);
          PQfreeCancel(cancel);
        }
        while (PGresult* r = PQgetResult(c.raw())) PQclear(r);
        return false;
      }
    }
    bool ok = true;
    while (PGresult* r = PQgetResult(c.raw())) {
      if (PQresultStatus(r) != PGRES_TUPLES_OK) ok = false;
      PQclear(r);
    }
    if (!ok) throw StoreError("store: cannot claim the analysis: " +
                              without_newline(PQerrorMessage(c.raw())));
    return true;
  }

  const std::string url_;
  const std::string replica_ = replica_name();
  Pool pool_;
  std::mutex watch_mutex_;
  std::unique_ptr<Listener> listener_;
};

std::uint64_t Writer::commit(const StoredEntry& entry, const ByteQuota& quota) {
  if (entry.id != id_ || committed_) throw StoreError("store: a misused input writer");
  const std::uint64_t before = PostgresStore::tenant_bytes(*c_, quota);
  c_->exec(
      "INSERT INTO hierarchies(id, ord, name, input, tenant, summary) VALUES($1, $2, $3, "
      "''::bytea, $4, $5)",
      Params()
          .text(entry.id)
          .u64(entry.order)
          .text(entry.name)
          .text(entry.tenant)
          .bytes(entry.summary));
  check_quota(quota, before, [&] { return PostgresStore::tenant_bytes(*c_, quota); });
  const std::uint64_t stored = PostgresStore::hierarchy_bytes(*c_, entry.id);
  PostgresStore::notify(*c_, entry.id + " 0");
  t_.commit();
  committed_ = true;
  return stored;
}

}  // namespace

std::unique_ptr<Store> open_postgres_store(const std::string& url) {
  return std::make_unique<PostgresStore>(url);
}

}  // namespace mps::server
