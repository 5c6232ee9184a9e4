#pragma once
// Durable hierarchies: what the registry writes before it acknowledges a change, and reads back
// after a restart. A small interface with two backends, SQLite (one server) and PostgreSQL
// (several replicas sharing one store); open_store() picks one by the --store URL's scheme.

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "mps/editing.h"
#include "mps/stats.h"

namespace mps::server {

/// A store failed (disk full, corrupt file): the change it was asked to keep did not happen.
class StoreError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// The store's database is damaged (SQLite found malformed pages, or a file that is no
/// database): the change did not happen, and retrying will not help (DATA_LOSS to clients). The
/// message names the file and what to do about it.
class StoreCorrupt : public StoreError {
 public:
  using StoreError::StoreError;
};

/// The store cannot be reached (a lost connection): the change did not happen, and a retry may
/// succeed (UNAVAILABLE to clients).
class StoreUnavailable : public StoreError {
 public:
  using StoreError::StoreError;
};

/// put_version's compare-and-set failed: another writer (a replica sharing the store) committed
/// `current` first, or deleted the hierarchy. Nothing was written.
class StoreConflict : public StoreError {
 public:
  StoreConflict(const std::string& what, std::uint64_t current, bool deleted)
      : StoreError(what), current_(current), deleted_(deleted) {}
  std::uint64_t current() const { return current_; }
  bool deleted() const { return deleted_; }

 private:
  std::uint64_t current_;
  bool deleted_;
};

/// A write would take its tenant's stored bytes over ByteQuota::max_bytes: nothing was written.
class QuotaExceeded : public StoreError {
 public:
  QuotaExceeded(std::uint64_t stored, std::uint64_t after)
      : StoreError("store: over the tenant's byte quota"), stored_(stored), after_(after) {}
  std::uint64_t stored() const { return stored_; }  ///< the tenant's bytes before the write
  std::uint64_t after() const { return after_; }    ///< and what they would have been after it

 private:
  std::uint64_t stored_;
  std::uint64_t after_;
};

/// The most bytes one tenant's hierarchies may take in the store (StoredEntry::stored_bytes
/// summed over them), checked inside the transaction of each write that adds bytes.
struct ByteQuota {
  std::string tenant;
  std::uint64_t max_bytes = 0;  ///< 0: no quota
};

/// One hierarchy as a store lists it at start (its data is read later, on first use).
struct StoredEntry {
  StoredEntry() = default;
  StoredEntry(std::string id, std::string name, std::uint64_t order, std::uint64_t version,
              std::string tenant)
      : id(std::move(id)),
        name(std::move(name)),
        order(order),
        version(version),
        tenant(std::move(tenant)) {}

  std::string id;
  std::string name;
  std::uint64_t order = 0;    ///< creation order; ids are "h" + order
  std::uint64_t version = 0;  ///< latest stored version (0: not analysed)
  std::string tenant;         ///< the owner (kDefaultTenant for hierarchies stored before owners)
  /// What List shows of the latest version, written with it by the registry (a serialized
  /// v1::HierarchyInfo; the store does not read it). Empty when the hierarchy was stored before
  /// summaries (schema 3), or when its record is damaged (then `damage` says why).
  std::string summary;
  std::string damage;
  /// Bytes of its records in the store: the input and every version row kept (structure, state
  /// and analysis statistics). Set by list() and find(); ignored by put_input().
  std::uint64_t stored_bytes = 0;
};

/// A stored version: the hierarchy it reads (its analysis) and its own state.
struct StoredVersion {
  StoredVersion() = default;
  StoredVersion(std::uint64_t version, std::shared_ptr<const Model> model,
                std::uint64_t analysis_version)
      : version(version), model(std::move(model)), analysis_version(analysis_version) {}

  std::uint64_t version = 0;
  std::shared_ptr<const Model> model;
  /// The version whose analysis `model` reads (the row that holds its structure): two versions
  /// with the same one share a hierarchy.
  std::uint64_t analysis_version = 0;
  /// The statistics of that analysis, when it was stored with them (an analysis stores them, a
  /// revert past one does not, nor did servers before schema 3).
  std::optional<AnalysisStats> analysis;
};

/// A change some writer committed to a shared store (see Store::watch).
struct StoreChange {
  /// Empty: changes may have been missed (the store's connection was lost and is back); every
  /// hierarchy must be checked again.
  std::string id;
  std::uint64_t version = 0;  ///< the new latest version (0: created, not analysed)
  bool deleted = false;
};

/// This process's claim on the analysis of one hierarchy (Store::claim_analysis), held until it is
/// destroyed; a process that dies releases it with its connection.
class AnalysisClaim {
 public:
  virtual ~AnalysisClaim() = default;
  /// Records how the analysis ended ("done", "failed: ...", "cancelled") before the claim goes.
  virtual void finish(const std::string& outcome) = 0;
};

/// A claim no one contends for (no store, or one shared by no one: the registry's writer lock
/// already serializes the analyses of one hierarchy).
class LocalClaim final : public AnalysisClaim {
 public:
  void finish(const std::string&) override {}
};

/// Points per chunk of a stored input (Store::begin_input): 3 MiB with normals in the lossless
/// encoding (48 bytes a point), so that writing or reading an input holds one chunk, never the
/// whole model.
inline constexpr std::size_t kInputChunkPoints = 65536;

/// An input being written chunk by chunk (Store::begin_input). Nothing of it is visible, or
/// counts, until commit(); destroying the writer before then removes what it wrote (a process
/// that dies meanwhile leaves rows that only the next open of the store can see, and removes:
/// SQLite, or that were never committed: PostgreSQL).
class InputWriter {
 public:
  virtual ~InputWriter() = default;
  /// Writes the next chunk of the input (points in order, at most kInputChunkPoints of them).
  virtual void append(const PointSet& chunk) = 0;
  /// Makes the hierarchy `entry` of the chunks written, in one transaction, as put_input does:
  /// QuotaExceeded (nothing stored) over the quota; the hierarchy's stored_bytes. Once only.
  virtual std::uint64_t commit(const StoredEntry& entry, const ByteQuota& quota) = 0;
};

class Store {
 public:
  virtual ~Store() = default;

  /// Every hierarchy held, in creation order.
  virtual std::vector<StoredEntry> list() = 0;
  /// The highest order ever handed out (deleted ones included), so ids are never reused.
  virtual std::uint64_t last_order() = 0;
  /// Hands out the next creation order (durably: never twice, to any process sharing the store).
  virtual std::uint64_t next_order() = 0;
  /// One hierarchy as the store holds it now; nullopt if it does not (deleted, or never was).
  virtual std::optional<StoredEntry> find(const std::string& id) = 0;

  /// Each write is durable when it returns (it throws StoreError otherwise, having changed
  /// nothing). Those that add bytes throw QuotaExceeded, writing nothing, when the tenant of
  /// `quota` would hold more than its max_bytes after them; they return the hierarchy's
  /// stored_bytes after the write. `entry.summary` is stored beside the input.
  /// The input is stored in chunks (begin_input), whatever its size.
  std::uint64_t put_input(const StoredEntry& entry, const PointSet& input,
                          const ByteQuota& quota);
  /// An input written as it arrives, for hierarchy `id` (an id next_order() handed out): see
  /// InputWriter.
  virtual std::unique_ptr<InputWriter> begin_input(const std::string& id) = 0;
  /// `analysed` says whether `model`'s hierarchy is new (an analysis, or a revert to an older
  /// analysis) rather than the previous version's (an edit), so that an edit stores only its own
  /// state; `analysis`, the statistics of an analysis, is stored with it. `summary` replaces the
  /// hierarchy's (StoredEntry::summary). Versions older than the newest `keep_versions` are
  /// dropped in the same transaction (the structure they share with a kept version stays). A
  /// compare-and-set: unless the latest stored version is `version - 1`, StoreConflict (another
  /// writer was first) and nothing is written.
  virtual std::uint64_t put_version(const std::string& id, std::uint64_t version,
                                    const Model& model, bool analysed,
                                    const AnalysisStats* analysis, std::uint64_t keep_versions,
                                    const std::string& summary, const ByteQuota& quota) = 0;
  /// Replaces the summary of `id` as of `version` (for hierarchies stored before summaries); a
  /// no-op when the hierarchy is gone or at another version.
  virtual void put_summary(const std::string& id, std::uint64_t version,
                           const std::string& summary) = 0;
  virtual void remove(const std::string& id) = 0;

  /// The input of `id`, whole (read_input's chunks in one point set).
  PointSet load_input(const std::string& id);
  /// Calls `chunk` with each chunk of the input of `id`, in order, one held at a time. An input
  /// stored whole (before chunks, schema 3) is one chunk. StoreError if the hierarchy is not
  /// stored, or is deleted while it is read.
  virtual void read_input(const std::string& id,
                          const std::function<void(PointSet chunk)>& chunk) = 0;
  /// Rows of input chunks held, committed or not (what a failed or cancelled upload must not
  /// leave behind; for tests).
  virtual std::uint64_t input_chunk_rows() = 0;
  /// The versions held, oldest first (empty before analysis).
  virtual std::vector<std::uint64_t> versions(const std::string& id) = 0;
  /// One held version (0: the latest), or nullopt when it is not held. With `known` (a version
  /// already in memory), a version of the same analysis shares its hierarchy instead of decoding
  /// another copy.
  virtual std::optional<StoredVersion> load_version(const std::string& id,
                                                    std::uint64_t version,
                                                    const StoredVersion* known = nullptr) = 0;

  /// True when other processes write to this store too (PostgreSQL): what a registry holds in
  /// memory may then be stale, and it checks it against the store (find, watch).
  virtual bool shared() const { return false; }
  /// Calls `on_change`, from a thread of the store's, soon after any process commits a version,
  /// creates or deletes a hierarchy (a shared store; others never call it). One watcher at a
  /// time (a store serves one registry): a new function replaces the last, an empty one stops
  /// the calls, and when watch() returns none of the previous function's is running.
  virtual void watch(std::function<void(const StoreChange&)> on_change) { (void)on_change; }
  /// Waits until this process holds the claim on analysing `id` (one process at a time per
  /// hierarchy), or returns null once `give_up` answers true (polled every 20 ms). A store shared
  /// by no one grants it at once.
  virtual std::unique_ptr<AnalysisClaim> claim_analysis(const std::string& id,
                                                        const std::function<bool()>& give_up);
};

/// "sqlite:PATH": an embedded SQLite database (WAL, synchronous=FULL), created if absent; an
/// empty file there (0 bytes, no log beside it) is refused with StoreError: a store this server
/// did not create, or one whose creation was cut short, is not taken for an empty store.
/// "postgresql://USER@HOST:PORT/DB" (any libpq connection URI): a PostgreSQL database shared by
/// replicas, its tables created if absent (synchronous_commit on).
/// Throws std::invalid_argument for an unknown scheme, StoreError if it cannot open.
std::unique_ptr<Store> open_store(const std::string& url);
/// The PostgreSQL backend (store_postgres.cpp); `url` is a libpq connection URI.
std::unique_ptr<Store> open_postgres_store(const std::string& url);

}  // namespace mps::server
