#pragma once
// The hierarchies a server holds: id -> (name, input, current version as an immutable
// mps::Model snapshot). A reader grabs the snapshot's shared_ptr and keeps reading that version
// however many edits land meanwhile; a writer (analysis, edit) builds the next Model outside the
// lock and installs it.

#include <grpcpp/support/status.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "auth.h"
#include "mps/editing.h"
#include "mps/stats.h"
#include "mps/v1/mps.pb.h"
#include "payload_cache.h"
#include "store.h"

namespace mps::server {

/// An error that carries its gRPC status code (not-found, limits, version conflicts) and the
/// ErrorInfo a client reads from the status details (a REASON_UNSPECIFIED one gets the code's
/// usual reason in to_status).
class ServiceError : public std::runtime_error {
 public:
  ServiceError(grpc::StatusCode code, const std::string& message, v1::ErrorInfo info = {})
      : std::runtime_error(message), code_(code), info_(std::move(info)) {}
  grpc::StatusCode code() const { return code_; }
  const v1::ErrorInfo& info() const { return info_; }

 private:
  grpc::StatusCode code_;
  v1::ErrorInfo info_;
};

/// A caller's input as an error message or ErrorInfo echoes it: at most its first `keep` bytes
/// (cut at a UTF-8 character boundary), then "..." and its length. A 3 MiB id echoed whole into
/// the message and the ErrorInfo made 6 MiB of trailers, which the client refused as
/// RESOURCE_EXHAUSTED instead of reading NOT_FOUND.
inline std::string echoed(std::string_view input, std::size_t keep = 64) {
  if (input.size() <= keep) return std::string(input);
  std::size_t cut = keep;
  while (cut > 0 && (static_cast<unsigned char>(input[cut]) & 0xC0) == 0x80) --cut;
  return std::string(input.substr(0, cut)) + "... (" + std::to_string(input.size()) + " bytes)";
}

/// INVALID_ARGUMENT (mps::InvalidInput) unless `name` is free of control characters (C0, DEL
/// and C1): a name with ESC or BEL would drive the terminal of whoever lists it.
void check_name_characters(std::string_view name);

/// ErrorInfo of a reason, with the hierarchy and its current version when they matter.
inline v1::ErrorInfo error_info(v1::ErrorInfo::Reason reason, const std::string& id = {},
                                std::uint64_t current_version = 0) {
  v1::ErrorInfo info;
  info.set_reason(reason);
  info.set_id(echoed(id));
  info.set_current_version(current_version);
  return info;
}

/// ErrorInfo of an exceeded limit: its mps-server option and value.
inline v1::ErrorInfo limit_info(const std::string& option, std::uint64_t value) {
  v1::ErrorInfo info;
  info.set_reason(v1::ErrorInfo::LIMIT_EXCEEDED);
  info.set_limit(option);
  info.set_limit_value(value);
  return info;
}

/// ErrorInfo of a name over --max-name-bytes (INVALID_ARGUMENT: the request is wrong, not the
/// server full), naming the limit all the same.
inline v1::ErrorInfo name_limit_info(std::size_t max_name_bytes) {
  v1::ErrorInfo info = limit_info("max-name-bytes", max_name_bytes);
  info.set_reason(v1::ErrorInfo::INVALID_REQUEST);
  return info;
}

/// Every count below (hierarchies, streams, followers) and the byte quota hold per tenant: without
/// --tokens there is one tenant, so they bound the server; with tokens, one tenant cannot take
/// another's share. The memory budget and the sizes are the server's.
struct Limits {
  /// Largest upload payload; also gRPC's receive limit is max_message_bytes per message.
  std::size_t max_upload_bytes = std::size_t(512) << 20;
  std::size_t max_upload_points = 5'000'000;
  std::size_t max_hierarchies = 64;  ///< per tenant
  /// Per tenant: the most bytes its hierarchies may keep, EntryView::stored_bytes summed (with a
  /// store, what its records take there; without, what they hold in memory). An upload, analysis,
  /// edit or revert that would go over it answers RESOURCE_EXHAUSTED and changes nothing.
  std::size_t max_tenant_bytes = std::size_t(16384) << 20;
  /// Bytes everything may hold at once: stored inputs and models, uploads in flight, the working
  /// memory of analyses and edits, and stream encodings, each reserved before the work starts.
  std::size_t memory_budget_bytes = std::size_t(4) << 30;
  /// Most concurrent StreamLevels calls of one tenant, followers included.
  int max_concurrent_streams = 64;
  /// Most of those that follow (stay open for new versions); at most max_concurrent_streams, so
  /// followers cannot take every slot.
  int max_follow_streams = 16;
  /// Largest single gRPC message either way.
  std::size_t max_message_bytes = std::size_t(4) << 20;
  /// Longest hierarchy name, bytes.
  std::size_t max_name_bytes = 256;
  /// While its payload arrives (header to last chunk), an upload that receives nothing for
  /// upload_idle_timeout, less than upload_min_rate bytes a second averaged over each period of
  /// upload_idle_timeout, or is not complete after upload_timeout, is cancelled and its memory
  /// released. Once the last chunk is in, none of them applies (the server decodes and stores).
  std::chrono::milliseconds upload_idle_timeout{10'000};
  std::chrono::milliseconds upload_timeout{600'000};
  std::size_t upload_min_rate = std::size_t(16) << 10;  ///< bytes a second; 0: none
  /// Most uploads of one tenant in flight at once (each holds a thread while it arrives).
  int max_tenant_uploads = 4;
  /// Versions of each hierarchy held for reading and revert: the newest keep_versions (in the
  /// store with --store, in memory as each version's own levels otherwise).
  std::size_t keep_versions = 8;
};

/// A bound on the bytes one hierarchy adds to List's reply beside its name (up to 16 levels with
/// their outcomes, the box and band factors take under 2 KiB).
inline constexpr std::size_t kListEntryBytes = 4096;

/// Throws std::invalid_argument, with a sentence naming the setting, unless `limits` are usable:
/// every count and size at least 1, max_message_bytes within gRPC's int, followers within the
/// streams, timeouts positive. (List's pages are bounded by the message limit, not by how many
/// hierarchies a tenant may hold.)
void validate(const Limits& limits);

/// Reservations of bytes against one limit, made before the work they cover starts (admission)
/// and released when it ends (RAII). The only admission point is reserve(); a reservation may be
/// resized to what the work turned out to hold without a check (an estimate was corrected).
class MemoryBudget {
  struct State {
    std::mutex mutex;
    std::size_t limit = 0;
    std::size_t used = 0;
    /// Called (outside `mutex`) before every checked growth by `extra` bytes: what holds memory
    /// outside the reservations (the payload cache) gives way first.
    std::function<void(std::size_t extra)> make_room;
  };

 public:
  explicit MemoryBudget(std::size_t limit) : state_(std::make_shared<State>()) {
    state_->limit = limit;
  }

  class Reservation {
   public:
    Reservation() = default;
    Reservation(Reservation&& o) noexcept
        : state_(std::move(o.state_)), bytes_(std::exchange(o.bytes_, 0)) {}
    Reservation& operator=(Reservation&& o) noexcept {
      if (this != &o) {
        release();
        state_ = std::move(o.state_);
        bytes_ = std::exchange(o.bytes_, 0);
      }
      return *this;
    }
    Reservation(const Reservation&) = delete;
    Reservation& operator=(const Reservation&) = delete;
    ~Reservation() { release(); }

    std::size_t bytes() const { return bytes_; }
    /// Grows by `extra` bytes if they fit: RESOURCE_EXHAUSTED otherwise (naming `what`).
    void grow(std::size_t extra, const std::string& what);
    /// Sets the reservation to `bytes` without a check.
    void resize(std::size_t bytes);
    void release();

   private:
    friend class MemoryBudget;
    std::shared_ptr<State> state_;
    std::size_t bytes_ = 0;
  };

  /// Reserves `bytes` for `what` ("an analysis of 137000 points"), or RESOURCE_EXHAUSTED.
  Reservation reserve(std::size_t bytes, const std::string& what);
  /// A reservation of `bytes` made without a check (for what is already held).
  Reservation adopt(std::size_t bytes);

  std::size_t used() const;
  std::size_t limit() const { return state_->limit; }
  /// Sets the hook every reserve()/grow() calls first (see State::make_room); set it once, before
  /// any reservation.
  void set_make_room(std::function<void(std::size_t extra)> hook) {
    state_->make_room = std::move(hook);
  }

 private:
  std::shared_ptr<State> state_;
};

/// Bytes a Model holds: every level's positions and normals as double, the stored structure, and
/// the kd-trees and dependency radii kept for incremental edits (Model::index_bytes).
std::size_t model_bytes(const Model& model);

struct Snapshot {
  std::shared_ptr<const Model> model;  ///< null before analysis
  std::uint64_t version = 0;
  /// For an older version rebuilt on demand: its hold on the memory budget, released with the
  /// last copy of the snapshot.
  std::shared_ptr<const void> hold = nullptr;
};

/// What Info and List show of an entry.
struct EntryView {
  std::string id;
  std::string name;
  std::shared_ptr<const PointSet> input;
  Snapshot snapshot;
  std::optional<AnalysisStats> analysis;
  std::size_t held_bytes = 0;
  std::uint64_t order = 0;  ///< creation order, 1, 2, ... (List's pages follow it)
  /// Oldest version held (versions oldest_version .. snapshot.version can be read and reverted
  /// to); 0 before analysis.
  std::uint64_t oldest_version = 0;
  /// With a store, for a hierarchy not read since the restart (or evicted): what List shows of it,
  /// as the store keeps it beside the records (input is then null and held_bytes 0).
  std::shared_ptr<const v1::HierarchyInfo> summary;
  /// What the hierarchy's records take: the quota's count (Limits::max_tenant_bytes).
  std::uint64_t stored_bytes = 0;
  /// Set for a hierarchy List cannot show in full, or whose records a read found damaged (it then
  /// answers DATA_LOSS): why (its records cannot be read, or its stored name is over the name
  /// limit). Every other hierarchy is listed as before.
  std::string damage;
};

/// Every hierarchy has an owner tenant, given at add() and kept by the store. The calls that take
/// an id do not check it: the service calls check_owner() first (ids are never reused and an
/// owner never changes, so the check holds for the rest of the call).
class Registry {
 public:
  explicit Registry(Limits limits);
  /// With a store: every change is written to it before it is acknowledged, and what it holds
  /// is listed now and read on first use (the analysis statistics of a restored version are not
  /// kept). Ids continue after the highest the store ever handed out. `store` must outlive this.
  /// Hierarchies the store holds are evicted from memory, least recently used first, when the
  /// memory budget needs their room, and read again on their next use.
  /// A shared store (Store::shared(), PostgreSQL) is written by other replicas too: each read of
  /// an entry checks the store's version (and reloads a newer one), List reads what the store
  /// holds, and its change notifications wake followers and drop what went stale.
  Registry(Limits limits, Store* store);
  ~Registry();
  Registry(const Registry&) = delete;
  Registry& operator=(const Registry&) = delete;

  const Limits& limits() const { return limits_; }
  /// Whether changes are written to a store (which then holds copies while it writes).
  bool has_store() const { return store_ != nullptr; }

  /// Encoded payloads of the current versions, shared by every stream. It holds at most what the
  /// memory budget leaves beside its reservations (budget().used()), and gives way to them: an
  /// upload, analysis or edit that needs the room evicts payloads first. A version's payloads go
  /// when the version is replaced, a hierarchy's when it is deleted.
  PayloadCache& payloads() { return payloads_; }

  /// Adds an uploaded point set owned by `tenant`; RESOURCE_EXHAUSTED over the tenant's
  /// max_hierarchies or max_tenant_bytes, or the memory budget. `reserved`, when not empty, is
  /// the input's hold on the budget made already by the caller (resized to its bytes unchecked).
  std::string add(std::string name, PointSet input, std::string_view tenant = kDefaultTenant,
                  MemoryBudget::Reservation reserved = {});

  /// NOT_FOUND unless hierarchy `id` exists and belongs to `tenant`: the same answer (code,
  /// message, ErrorInfo) for another tenant's id as for one never issued, so ids do not leak.
  void check_owner(const std::string& id, std::string_view tenant) const;

  /// NOT_FOUND for an unknown id.
  EntryView view(const std::string& id) const;
  /// The hierarchies of `tenant`, in creation order. With a store, one not read since the restart
  /// is listed from its stored summary (EntryView::summary), without reading its records; a
  /// hierarchy stored without one (before schema 3) is read once and its summary written. One
  /// that cannot be read is listed with EntryView::damage set.
  std::vector<EntryView> list(std::string_view tenant = kDefaultTenant) const;
  /// Bytes `tenant`'s hierarchies keep (the quota's count, EntryView::stored_bytes summed).
  std::uint64_t tenant_bytes(std::string_view tenant = kDefaultTenant) const;

  /// The current version (`version` 0), or an older one still held (EntryView::oldest_version
  /// on), rebuilt on demand: its levels are synthesized again from what the version stored, and
  /// their bytes reserved (RESOURCE_EXHAUSTED if they do not fit). FAILED_PRECONDITION before
  /// analysis, and VERSION_NOT_HELD for a version not held.
  Snapshot snapshot(const std::string& id, std::uint64_t version = 0) const;
  /// view() of an older version (0: the current one), as snapshot() reads it.
  EntryView view(const std::string& id, std::uint64_t version) const;

  /// Serializes the writers (analysis, edits) of one hierarchy; hold it while computing the next
  /// version. NOT_FOUND for an unknown id.
  struct WriterLock {
    std::shared_ptr<std::mutex> mutex;  // outlives the lock even if the entry is deleted
    std::unique_lock<std::mutex> lock;
  };
  WriterLock lock_writer(const std::string& id);

  /// The budget everything reserves against (see MemoryBudget).
  MemoryBudget& budget() { return budget_; }
  /// Evicts cached payloads so that `extra` more bytes fit in the budget beside its reservations;
  /// call before budget().reserve() so that the cache gives way.
  void make_room(std::size_t extra) const;
  /// RESOURCE_EXHAUSTED if `extra` more bytes would not fit the memory budget now; reserves
  /// nothing (use budget().reserve() to hold them).
  void reserve(std::size_t extra) const;

  /// Installs `model` as version current + 1 (holding the writer lock). `based_on` is the version
  /// it was computed from: ABORTED if the entry changed or was deleted meanwhile. A model whose
  /// hierarchy is not the current version's (an analysis, a revert past one) is stored with its
  /// structure. Versions older than the newest keep_versions go. `reservation`
  /// (made before the model was computed) becomes the entry's hold on the model's bytes, resized
  /// to model_bytes(); without one, those bytes are adopted unchecked. RESOURCE_EXHAUSTED, with
  /// nothing changed, when the version would take the owner over max_tenant_bytes.
  std::uint64_t install(const std::string& id, std::uint64_t based_on,
                        std::shared_ptr<const Model> model,
                        std::optional<AnalysisStats> analysis = std::nullopt,
                        MemoryBudget::Reservation reservation = {});

  /// NOT_FOUND for an unknown id. Readers keep their snapshots.
  void remove(const std::string& id);

  /// Waits until this process may analyse `id` (with a shared store, one replica at a time per
  /// hierarchy: Store::claim_analysis); null once `give_up` answers true first. NOT_FOUND if the
  /// hierarchy is deleted.
  std::unique_ptr<AnalysisClaim> claim_analysis(const std::string& id,
                                                const std::function<bool()>& give_up);

  /// Waits up to `wait` for the version of `id` to differ from `version`. Returns the new
  /// snapshot, or nullopt on timeout; NOT_FOUND once the entry is deleted, CANCELLED on shutdown.
  std::optional<Snapshot> wait_for_change(const std::string& id, std::uint64_t version,
                                          std::chrono::milliseconds wait) const;

  /// Wakes every waiter; afterwards waits answer CANCELLED.
  void shutdown();
  bool shutting_down() const { return shutdown_.load(); }

  /// A slot of the concurrent-stream limit (and of the followers' one), released on destruction.
  class StreamSlot {
   public:
    StreamSlot(std::atomic<int>* counter, std::atomic<int>* followers)
        : counter_(counter), followers_(followers) {}
    StreamSlot(StreamSlot&& o) noexcept
        : counter_(std::exchange(o.counter_, nullptr)),
          followers_(std::exchange(o.followers_, nullptr)) {}
    StreamSlot(const StreamSlot&) = delete;
    StreamSlot& operator=(const StreamSlot&) = delete;
    StreamSlot& operator=(StreamSlot&&) = delete;
    ~StreamSlot() {
      if (counter_ != nullptr) counter_->fetch_sub(1);
      if (followers_ != nullptr) followers_->fetch_sub(1);
    }

   private:
    std::atomic<int>* counter_;
    std::atomic<int>* followers_;
  };
  /// RESOURCE_EXHAUSTED when `tenant` runs max_concurrent_streams streams already, or, for a
  /// follower, max_follow_streams followers.
  StreamSlot acquire_stream(bool follow = false, std::string_view tenant = kDefaultTenant);

 private:
  /// An older version without a store: what it held as its own (levels 0..anchor, the factors
  /// and the hierarchy it reads); its finer levels are synthesized again when it is read.
  struct VersionRecord {
    std::shared_ptr<const Hierarchy> hierarchy;
    SynthesisOptions synthesis;
    std::vector<std::shared_ptr<const PointSet>> levels;
    MemoryBudget::Reservation bytes;
  };
  struct Entry {
    EntryView view;  ///< what Info and List copy out
    std::string tenant;  ///< the owner (kept when the entry is evicted)
    bool loaded = true;  ///< false: listed from the store (or evicted), not read yet
    MemoryBudget::Reservation input_bytes;  ///< the input's hold on the budget
    MemoryBudget::Reservation model_bytes;  ///< the current version's
    std::shared_ptr<std::mutex> writer = std::make_shared<std::mutex>();
    std::uint64_t order = 0;
    std::uint64_t analysis_version = 0;  ///< with a store: see StoredVersion::analysis_version
    std::map<std::uint64_t, VersionRecord> history;  ///< without a store: the older versions
    std::uint64_t last_used = 0;  ///< for eviction, least recently used first
    /// With a shared store, while unloaded because another replica committed a newer version: the
    /// version held before (and its hold on the budget, in model_bytes), whose analysis the newer
    /// one most often shares, so that the reload decodes only the newer version's own state.
    StoredVersion known;
  };
  /// An entry as a store lists it, not read yet.
  static Entry listed(const StoredEntry& stored);
  /// Takes a store's summary of the entry (kept while it matches the entry's version).
  static void take_summary(Entry& entry, const StoredEntry& stored);
  /// What list() shows of `entry` (requires mutex_): its view, read from the store only when no
  /// summary stands in for it, with EntryView::damage set when it cannot be shown in full.
  EntryView listed_view(Entry& entry) const;
  /// Bytes the entries of `tenant` keep (requires mutex_).
  std::uint64_t tenant_bytes_locked(std::string_view tenant) const;
  Entry& find(const std::string& id) const;  // requires mutex_; reads a stored entry
  void load(Entry& entry) const;             // requires mutex_
  /// Drops what `entry` holds in memory (it is read from the store on its next use). Requires
  /// mutex_.
  void unload_locked(Entry& entry) const;
  /// With a shared store: reads `id` from the store (mutex_ not held) and brings the entry in
  /// line (see reconcile_locked).
  void sync(const std::string& id) const;
  /// Applies what a shared store holds of `id` (nullopt: nothing): a newer version unloads the
  /// entry, a deleted hierarchy erases it, an unknown one is added (unless `only_known`). True
  /// when anything changed. Requires mutex_.
  bool reconcile_locked(const std::string& id, const std::optional<StoredEntry>& stored,
                        bool only_known = false) const;
  /// The store's notification of a change by any replica (its listener's thread).
  void on_store_change(const StoreChange& change);
  /// With a store, evicts least recently used entries other than `pinned` until `extra` more
  /// bytes fit the budget (or none is left to evict). Requires mutex_.
  void evict_locked(std::size_t extra, const Entry* pinned) const;
  /// An older version of `entry` (mutex_ held by `lock`, released while it is rebuilt).
  Snapshot older_version(std::unique_lock<std::mutex>& lock, Entry& entry,
                         std::uint64_t version) const;
  struct StreamCounts {
    std::atomic<int> streams{0};
    std::atomic<int> followers{0};
  };

  Limits limits_;
  mutable MemoryBudget budget_;  // before entries_: their reservations release into it
  mutable PayloadCache payloads_;  // its lock is never held while taking mutex_ or the budget's
  mutable std::mutex mutex_;
  mutable std::condition_variable changed_;
  Store* store_ = nullptr;
  bool shared_ = false;  // store_->shared()
  mutable std::map<std::string, Entry> entries_;  // mutable: lazily loaded
  std::uint64_t next_id_ = 1;
  mutable std::uint64_t use_clock_ = 0;
  std::atomic<bool> shutdown_{false};
  // Per tenant; a tenant's counts live as long as the registry (their slots point at them).
  std::mutex streams_mutex_;
  std::map<std::string, std::unique_ptr<StreamCounts>, std::less<>> streams_;
};

}  // namespace mps::server
