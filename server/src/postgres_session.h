#pragma once
// libpq in RAII for the PostgreSQL store (store_postgres.cpp): a query's rows and parameters in
// binary format, one session, a transaction that rolls back unless committed, and a pool of
// sessions that replaces the ones that broke. Nothing here knows the store's tables.

#include <libpq-fe.h>

#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "store.h"

namespace mps::server::pg {

struct ResultFree {
  void operator()(PGresult* r) const { PQclear(r); }
};
using ResultPtr = std::unique_ptr<PGresult, ResultFree>;

/// A query's rows, in binary format.
class Rows {
 public:
  explicit Rows(ResultPtr result) : result_(std::move(result)) {}
  int count() const { return PQntuples(result_.get()); }
  bool is_null(int row, int column) const { return PQgetisnull(result_.get(), row, column) != 0; }
  std::string bytes(int row, int column) const {
    return {PQgetvalue(result_.get(), row, column),
            std::size_t(PQgetlength(result_.get(), row, column))};
  }
  /// int8, int4 or bool columns (network byte order in binary format).
  std::uint64_t u64(int row, int column) const {
    const auto* p = reinterpret_cast<const unsigned char*>(PQgetvalue(result_.get(), row, column));
    const int n = PQgetlength(result_.get(), row, column);
    std::uint64_t v = 0;
    for (int i = 0; i < n; ++i) v = (v << 8) | p[i];
    return v;
  }

 private:
  ResultPtr result_;
};

/// Query parameters: numbers and text as text, payloads as binary (no escaping, no copy: the
/// bytes must outlive the query).
class Params {
 public:
  Params& text(std::string value) {
    owned_.push_back(std::make_unique<std::string>(std::move(value)));
    values_.push_back(owned_.back()->data());
    lengths_.push_back(int(owned_.back()->size()));
    formats_.push_back(0);
    return *this;
  }
  Params& u64(std::uint64_t value) { return text(std::to_string(value)); }
  Params& bytes(std::string_view value) {
    values_.push_back(value.data());
    lengths_.push_back(int(value.size()));
    formats_.push_back(1);
    return *this;
  }
  int size() const { return int(values_.size()); }
  const char* const* values() const { return values_.data(); }
  const int* lengths() const { return lengths_.data(); }
  const int* formats() const { return formats_.data(); }

 private:
  std::vector<std::unique_ptr<std::string>> owned_;
  std::vector<const char*> values_;
  std::vector<int> lengths_;
  std::vector<int> formats_;
};

inline std::string without_newline(const char* message) {
  std::string s = message != nullptr ? message : "";
  while (!s.empty() && (s.back() == '\n' || s.back() == ' ')) s.pop_back();
  return s;
}

/// One session. Not thread-safe: the pool hands it to one thread at a time.
class Connection {
 public:
  explicit Connection(const std::string& url) {
    // The URL's own parameters first (expand_dbname), then ours on top.
    const char* keys[] = {"dbname", "application_name", "connect_timeout", nullptr};
    const char* values[] = {url.c_str(), "mps-server", "10", nullptr};
    conn_ = PQconnectdbParams(keys, values, 1);
    if (conn_ == nullptr || PQstatus(conn_) != CONNECTION_OK) {
      const std::string why = conn_ ? without_newline(PQerrorMessage(conn_)) : "out of memory";
      PQfinish(conn_);
      conn_ = nullptr;
      throw StoreUnavailable("store: cannot connect to PostgreSQL: " + why);
    }
    PQsetNoticeProcessor(conn_, [](void*, const char*) {}, nullptr);  // "already exists" notes
    // An acknowledged write is committed: COMMIT returns once its WAL is flushed, whatever the
    // server's default.
    exec("SET synchronous_commit TO on");
  }
  ~Connection() { PQfinish(conn_); }
  Connection(const Connection&) = delete;
  Connection& operator=(const Connection&) = delete;

  PGconn* raw() { return conn_; }
  /// Still connected, as far as can be told without waiting: reads what the server sent while
  /// the connection was idle (a server that shut down sends an error and closes it).
  bool alive() {
    // Twice: the first read may take the server's farewell message, the second its EOF.
    for (int i = 0; i < 2 && PQstatus(conn_) == CONNECTION_OK; ++i) PQconsumeInput(conn_);
    return PQstatus(conn_) == CONNECTION_OK;
  }
  /// Usable for the next query: connected, and not inside a transaction left open.
  bool healthy() const {
    return PQstatus(conn_) == CONNECTION_OK && PQtransactionStatus(conn_) == PQTRANS_IDLE;
  }

  Rows exec(const char* sql, const Params& params = {}) {
    ResultPtr r(PQexecParams(conn_, sql, params.size(), nullptr, params.values(),
                             params.lengths(), params.formats(), 1));
    check(r.get());
    return Rows(std::move(r));
  }

  void check(PGresult* r) {
    const ExecStatusType status = PQresultStatus(r);
    if (status == PGRES_COMMAND_OK || status == PGRES_TUPLES_OK) return;
    const std::string why = without_newline(r ? PQresultErrorMessage(r) : PQerrorMessage(conn_));
    if (PQstatus(conn_) != CONNECTION_OK) {
      throw StoreUnavailable("store: lost the connection to PostgreSQL: " + why);
    }
    throw StoreError("store: " + why);
  }

 private:
  PGconn* conn_ = nullptr;
};

/// BEGIN .. COMMIT; rolled back if not committed.
class Transaction {
 public:
  explicit Transaction(Connection& c, const char* begin = "BEGIN") : c_(c) { c_.exec(begin); }
  ~Transaction() {
    if (!done_) PQclear(PQexec(c_.raw(), "ROLLBACK"));
  }
  void commit() {
    c_.exec("COMMIT");
    done_ = true;
  }

 private:
  Connection& c_;
  bool done_ = false;
};

/// Up to `size` connections, opened on demand; one that broke is dropped and replaced.
class Pool {
 public:
  Pool(std::string url, std::size_t size) : url_(std::move(url)), size_(size) {}

  class Lease {
   public:
    Lease(Pool& pool, std::unique_ptr<Connection> c) : pool_(pool), c_(std::move(c)) {}
    Lease(const Lease&) = delete;
    Lease& operator=(const Lease&) = delete;
    ~Lease() { pool_.give_back(std::move(c_)); }
    Connection& operator*() { return *c_; }
    Connection* operator->() { return c_.get(); }

   private:
    Pool& pool_;
    std::unique_ptr<Connection> c_;
  };

  Lease acquire() {
    std::unique_lock lock(mutex_);
    available_.wait(lock, [&] { return !idle_.empty() || open_ < size_; });
    while (!idle_.empty()) {
      std::unique_ptr<Connection> c = std::move(idle_.back());
      idle_.pop_back();
      if (c->alive()) return Lease(*this, std::move(c));
      --open_;  // closed by the server meanwhile (a restart): replaced below
    }
    ++open_;
    lock.unlock();
    try {
      return Lease(*this, std::make_unique<Connection>(url_));
    } catch (...) {
      lock.lock();
      --open_;
      available_.notify_one();
      throw;
    }
  }

 private:
  void give_back(std::unique_ptr<Connection> c) {
    std::lock_guard lock(mutex_);
    if (c && c->healthy()) {
      idle_.push_back(std::move(c));
    } else {
      // Dropped; the next acquire opens a fresh one. A lost connection most often means the
      // server restarted: the idle ones are gone too.
      --open_;
      if (c && PQstatus(c->raw()) != CONNECTION_OK) {
        open_ -= idle_.size();
        idle_.clear();
      }
    }
    available_.notify_all();
  }

  const std::string url_;
  const std::size_t size_;
  std::mutex mutex_;
  std::condition_variable available_;
  std::vector<std::unique_ptr<Connection>> idle_;
  std::size_t open_ = 0;
};

}  // namespace mps::server::pg
