#include "store.h"

#include <sqlite3.h>

#include <cstring>
#include <mutex>
#include <string_view>
#include <utility>

#include "mps/error.h"
#include "mps/v1/mps.pb.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "sealed.h"

namespace mps::server {
namespace {

// --- byte forms: length-prefixed sections after a magic word --------------------------------

void put_u64(std::string& out, std::uint64_t v) {
  char b[8];
  std::memcpy(b, &v, 8);
  out.append(b, 8);
}
void put_section(std::string& out, std::string_view bytes) {
  put_u64(out, bytes.size());
  out.append(bytes);
}

class Reader {
 public:
  Reader(std::string_view bytes, std::string_view magic) : bytes_(bytes) {
    if (bytes_.substr(0, magic.size()) != magic) {
      throw StoreError("store: a record is not a " + std::string(magic) + " record");
    }
    at_ = magic.size();
  }
  std::uint64_t u64() {
    need(8);
    std::uint64_t v = 0;
    std::memcpy(&v, bytes_.data() + at_, 8);
    at_ += 8;
    return v;
  }
  std::string_view section() {
    const std::uint64_t n = u64();
    need(n);
    const std::string_view s = bytes_.substr(at_, n);
    at_ += n;
    return s;
  }

 private:
  void need(std::uint64_t n) const {
    if (n > bytes_.size() - at_) throw StoreError("store: a record is truncated");
  }
  std::string_view bytes_;
  std::size_t at_ = 0;
};

constexpr std::string_view kHierarchyMagic = "MPSH1";
constexpr std::string_view kVersionMagic = "MPSV1";

const wire::PointEncoding kLossless{.precision = wire::Precision::kFloat64};

}  // namespace

std::string encode_hierarchy(const Hierarchy& hierarchy, const SynthesisOptions& synthesis) {
  std::string out(kHierarchyMagic);
  v1::SynthesisParameters parameters;
  wire::to_proto(hierarchy, synthesis, &parameters);
  put_section(out, parameters.SerializeAsString());
  put_section(out, wire::encode_points(hierarchy.base, kLossless));
  put_u64(out, hierarchy.details.size());
  for (std::size_t l = 1; l < hierarchy.details.size(); ++l) {
    wire::DetailEncoding encoding;
    encoding.lossless = true;
    encoding.with_delta_tilde = hierarchy.details[l].has_delta_tilde();
    put_section(out, wire::encode_details(hierarchy.details[l], encoding));
  }
  return out;
}

std::shared_ptr<const Hierarchy> decode_hierarchy(const std::string& bytes,
                                                  SynthesisOptions* synthesis) {
  Reader in(bytes, kHierarchyMagic);
  auto hierarchy = std::make_shared<Hierarchy>();
  v1::SynthesisParameters parameters;
  const std::string_view p = in.section();
  if (!parameters.ParseFromArray(p.data(), int(p.size()))) {
    throw StoreError("store: unreadable synthesis parameters");
  }
  wire::from_proto(parameters, hierarchy.get(), synthesis);
  hierarchy->base = wire::decode_points(in.section());
  const std::uint64_t levels = in.u64();
  if (levels < 1 || levels > 64) throw StoreError("store: a hierarchy with a bad level count");
  hierarchy->details.resize(levels);
  std::size_t coarse = hierarchy->base.size();
  for (std::size_t l = 1; l < levels; ++l) {
    hierarchy->details[l] = wire::decode_details(in.section(), coarse);
    coarse = hierarchy->details[l].size();
  }
  return hierarchy;
}

std::string encode_version_state(const Model& model) {
  std::string out(kVersionMagic);
  const std::vector<Scalar>& factors = model.synthesis_options().band_factors;
  put_u64(out, factors.size());
  for (Scalar f : factors) {
    std::uint64_t bits = 0;
    std::memcpy(&bits, &f, 8);
    put_u64(out, bits);
  }
  put_u64(out, std::uint64_t(model.anchor_level()) + 1);
  for (int l = 0; l <= model.anchor_level(); ++l) {
    put_section(out, wire::encode_points(model.level(l), kLossless));
  }
  return out;
}

Model decode_version_state(const std::string& bytes, std::shared_ptr<const Hierarchy> hierarchy,
                           SynthesisOptions synthesis) {
  Reader in(bytes, kVersionMagic);
  const std::uint64_t count = in.u64();
  if (count > 64) throw StoreError("store: a version with a bad band factor count");
  synthesis.band_factors.resize(count);
  for (Scalar& f : synthesis.band_factors) {
    const std::uint64_t bits = in.u64();
    std::memcpy(&f, &bits, 8);
  }
  const std::uint64_t levels = in.u64();
  if (levels < 1 || levels > 64) throw StoreError("store: a version with a bad level count");
  std::vector<PointSet> stored(levels);
  for (PointSet& level : stored) level = wire::decode_points(in.section());
  return Model::restored(std::move(hierarchy), std::move(synthesis), std::move(stored));
}

namespace {

// --- SQLite ---------------------------------------------------------------------------------

class Statement {
 public:
  Statement(sqlite3* db, const char* sql) : db_(db) {
    if (sqlite3_prepare_v2(db, sql, -1, &stmt_, nullptr) != SQLITE_OK) {
      throw StoreError(std::string("store: ") + sqlite3_errmsg(db));
    }
  }
  ~Statement() { sqlite3_finalize(stmt_); }
  Statement(const Statement&) = delete;
  Statement& operator=(const Statement&) = delete;

  Statement& bind(int i, std::string_view text) {
    check(sqlite3_bind_text(stmt_, i, text.data(), int(text.size()), SQLITE_TRANSIENT));
    return *this;
  }
  Statement& blob(int i, std::string_view bytes) {
    check(sqlite3_bind_blob64(stmt_, i, bytes.data(), bytes.size(), SQLITE_TRANSIENT));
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
    throw StoreError(std::string("store: ") + sqlite3_errmsg(db_));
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
    if (rc != SQLITE_OK) throw StoreError(std::string("store: ") + sqlite3_errmsg(db_));
  }
  sqlite3* db_;
  sqlite3_stmt* stmt_ = nullptr;
};

class SqliteStore final : public Store {
 public:
  explicit SqliteStore(const std::string& path) {
    if (sqlite3_open_v2(path.c_str(), &db_,
                        SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE | SQLITE_OPEN_FULLMUTEX,
                        nullptr) != SQLITE_OK) {
      const std::string why = db_ ? sqlite3_errmsg(db_) : "out of memory";
      sqlite3_close(db_);
      throw StoreError("store: cannot open " + path + ": " + why);
    }
    sqlite3_busy_timeout(db_, 5000);
    try {
      create_tables();
    } catch (const StoreError& e) {
      // "file is not a database", "database disk image is malformed": say which file.
      sqlite3_close(db_);
      std::string why = e.what();
      if (why.rfind("store: ", 0) == 0) why.erase(0, 7);
      throw StoreError("store: cannot open " + path + ": " + why);
    }
  }
  void create_tables() {
    // WAL: a commit is one append to the log; synchronous=FULL: fsync'd before COMMIT returns,
    // so an acknowledged change survives kill -9 and power loss.
    exec("PRAGMA journal_mode=WAL");
    exec("PRAGMA synchronous=FULL");
    exec("CREATE TABLE IF NOT EXISTS counters(name TEXT PRIMARY KEY, value INTEGER NOT NULL)");
    exec("CREATE TABLE IF NOT EXISTS hierarchies(id TEXT PRIMARY KEY, ord INTEGER NOT NULL, "
         "name TEXT NOT NULL, input BLOB NOT NULL)");
    // One row per version; `structure` (the analysed hierarchy) only on versions an analysis
    // made, an edit's row holds its own state.
    exec("CREATE TABLE IF NOT EXISTS versions(id TEXT NOT NULL, version INTEGER NOT NULL, "
         "structure BLOB, state BLOB NOT NULL, PRIMARY KEY(id, version))");
  }
  ~SqliteStore() override { sqlite3_close(db_); }

  std::vector<StoredEntry> list() override {
    std::lock_guard lock(mutex_);
    Statement s(db_,
                "SELECT h.id, h.name, h.ord, COALESCE(MAX(v.version), 0) FROM hierarchies h "
                "LEFT JOIN versions v ON v.id = h.id GROUP BY h.id ORDER BY h.ord");
    std::vector<StoredEntry> out;
    while (s.step()) out.push_back({s.text(0), s.text(1), s.u64(2), s.u64(3)});
    return out;
  }

  std::uint64_t last_order() override {
    std::lock_guard lock(mutex_);
    Statement s(db_, "SELECT value FROM counters WHERE name = 'last_order'");
    return s.step() ? s.u64(0) : 0;
  }

  void put_input(const StoredEntry& entry, const PointSet& input) override {
    const std::string bytes = wire::encode_points(input, kLossless);
    std::lock_guard lock(mutex_);
    Transaction t(*this);
    Statement(db_, "INSERT INTO hierarchies(id, ord, name, input) VALUES(?, ?, ?, ?)")
        .bind(1, entry.id)
        .bind(2, entry.order)
        .bind(3, entry.name)
        .blob(4, seal(bytes))
        .step();
    Statement(db_,
              "INSERT INTO counters(name, value) VALUES('last_order', ?) "
              "ON CONFLICT(name) DO UPDATE SET value = MAX(value, excluded.value)")
        .bind(1, entry.order)
        .step();
    t.commit();
  }

  void put_version(const std::string& id, std::uint64_t version, const Model& model,
                   bool analysed) override {
    const std::string state = encode_version_state(model);
    const std::string structure =
        analysed ? encode_hierarchy(model.hierarchy(), model.synthesis_options()) : std::string();
    std::lock_guard lock(mutex_);
    Transaction t(*this);
    Statement s(db_, "INSERT INTO versions(id, version, structure, state) VALUES(?, ?, ?, ?)");
    s.bind(1, id).bind(2, version);
    if (analysed) {
      s.blob(3, seal(structure));
    } else {
      s.null(3);
    }
    s.blob(4, seal(state)).step();
    t.commit();
  }

  void remove(const std::string& id) override {
    std::lock_guard lock(mutex_);
    Transaction t(*this);
    Statement(db_, "DELETE FROM versions WHERE id = ?").bind(1, id).step();
    Statement(db_, "DELETE FROM hierarchies WHERE id = ?").bind(1, id).step();
    t.commit();
  }

  PointSet load_input(const std::string& id) override {
    std::lock_guard lock(mutex_);
    Statement s(db_, "SELECT input FROM hierarchies WHERE id = ?");
    s.bind(1, id);
    if (!s.step()) throw StoreError("store: no hierarchy '" + id + "'");
    return wire::decode_points(unseal(s.text(0), "the input of '" + id + "'"));
  }

  std::optional<StoredVersion> load_latest(const std::string& id) override {
    std::string state, structure;
    std::uint64_t version = 0;
    {
      std::lock_guard lock(mutex_);
      Statement latest(db_,
                       "SELECT version, state FROM versions WHERE id = ? ORDER BY version DESC "
                       "LIMIT 1");
      latest.bind(1, id);
      if (!latest.step()) return std::nullopt;
      version = latest.u64(0);
      state = latest.text(1);
      Statement analysed(db_,
                         "SELECT structure FROM versions WHERE id = ? AND version <= ? AND "
                         "structure IS NOT NULL ORDER BY version DESC LIMIT 1");
      analysed.bind(1, id).bind(2, version);
      if (!analysed.step()) throw StoreError("store: '" + id + "' has no analysed version");
      structure = analysed.text(0);
    }
    SynthesisOptions synthesis;
    auto hierarchy = decode_hierarchy(
        std::string(unseal(structure, "the analysis of '" + id + "'")), &synthesis);
    StoredVersion out;
    out.version = version;
    out.model = std::make_shared<const Model>(
        decode_version_state(std::string(unseal(state, "version " + std::to_string(version) +
                                                            " of '" + id + "'")),
                             std::move(hierarchy), std::move(synthesis)));
    return out;
  }

 private:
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

  void exec(const char* sql) {
    char* error = nullptr;
    if (sqlite3_exec(db_, sql, nullptr, nullptr, &error) != SQLITE_OK) {
      const std::string why = error ? error : "unknown error";
      sqlite3_free(error);
      throw StoreError(std::string("store: ") + why);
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
  throw std::invalid_argument("--store needs sqlite:PATH, got '" + url + "'");
}

}  // namespace mps::server
