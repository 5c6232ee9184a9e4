#pragma once
// The hierarchies a server holds: id -> (name, input, current version as an immutable
// mps::Model snapshot). A reader grabs the snapshot's shared_ptr and keeps reading that version
// however many edits land meanwhile; a writer (analysis, edit) builds the next Model outside the
// lock and installs it.
//
// The hierarchies and their versions are here (registry.cpp); which of them are in memory, and
// in line with a store, in registry_residency.cpp. The pieces it is built of each have their own
// file: server_limits.h (the limits), memory_budget.h (reservations), stream_admission.h (stream
// slots), tenant_quota.h and hierarchy_names.h (what a tenant may keep and name),
// service_error.h (the errors every call answers with).

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "auth.h"
#include "hierarchy_names.h"
#include "memory_budget.h"
#include "mps/editing.h"
#include "mps/stats.h"
#include "mps/v1/mps.pb.h"
#include "mutex.h"
#include "payload_cache.h"
#include "shared_tile_jobs.h"
#include "tile_outputs.h"
#include "server_limits.h"
#include "service_error.h"
#include "store.h"
#include "stream_admission.h"
#include "thread_annotations.h"

namespace mps::server {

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

/// An upload being written to the store as it arrives (Registry::begin_upload): its id is handed
/// out, its chunks go through `writer`, and nothing is listed or counted until
/// Registry::commit_upload. Dropped before then, it leaves nothing stored (the id is spent).
struct PendingUpload {
  std::string id;
  std::uint64_t order = 0;
  std::string name;
  std::string tenant;
  std::unique_ptr<InputWriter> writer;
};

/// What List and Info show of an input that was never whole in memory.
struct InputSummary {
  std::uint64_t points = 0;
  bool has_normals = false;
  BoundingBox box;
  /// The attribute channels (names, types, components; no values), as Info lists them.
  PointAttributes attributes;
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
  /// This server's name among replicas (ServerOptions::name, or the address it listens on): the
  /// analysed_by of the tiles it analyses. Set once serving starts.
  void set_replica_name(std::string name);
  std::string replica_name() const;
  /// Whether changes are written to a store (which then holds copies while it writes).
  bool has_store() const { return store_ != nullptr; }

  /// Encoded payloads of the current versions, shared by every stream. It holds at most what the
  /// memory budget leaves beside its reservations (budget().used()), and gives way to them: an
  /// upload, analysis or edit that needs the room evicts payloads first. A version's payloads go
  /// when the version is replaced, a hierarchy's when it is deleted.
  PayloadCache& payloads() { return payloads_; }
  /// Outputs of the tile jobs analyses ran here, for the next analysis of a changed model.
  TileOutputs& tile_outputs() { return tile_outputs_; }
  /// Where an analysis's tile jobs run: through the shared store's table when set (every
  /// replica's workers claim them), else in this process; both reuse tile_outputs().
  void set_shared_tile_jobs(SharedTileJobs* jobs) { shared_tile_jobs_ = jobs; }
  std::shared_ptr<CountedTileJobRunner> tile_runner();

  /// Adds an uploaded point set owned by `tenant`; RESOURCE_EXHAUSTED over the tenant's
  /// max_hierarchies or max_tenant_bytes, or the memory budget. `reserved`, when not empty, is
  /// the input's hold on the budget made already by the caller (resized to its bytes unchecked).
  std::string add(std::string name, PointSet input, std::string_view tenant = kDefaultTenant,
                  MemoryBudget::Reservation reserved = {}) MPS_EXCLUDES(mutex_);

  /// With a store: the first step of an upload stored as it arrives. The refusals add() gives
  /// before it writes (the name, the tenant's max_hierarchies), then an id and a writer.
  PendingUpload begin_upload(std::string name, std::string_view tenant) MPS_EXCLUDES(mutex_);
  /// Its last: the hierarchy made of the chunks written, in one transaction (the tenant's limits
  /// checked again, and its byte quota), and listed from `input`; its id. The input is read from
  /// the store on first use.
  std::string commit_upload(PendingUpload pending, const InputSummary& input)
      MPS_EXCLUDES(mutex_);

  /// NOT_FOUND unless hierarchy `id` exists and belongs to `tenant`: the same answer (code,
  /// message, ErrorInfo) for another tenant's id as for one never issued, so ids do not leak.
  void check_owner(const std::string& id, std::string_view tenant) const MPS_EXCLUDES(mutex_);

  /// NOT_FOUND for an unknown id.
  EntryView view(const std::string& id) const MPS_EXCLUDES(mutex_);
  /// The hierarchies of `tenant`, in creation order. With a store, one not read since the restart
  /// is listed from its stored summary (EntryView::summary), without reading its records; a
  /// hierarchy stored without one (before schema 3) is read once and its summary written. One
  /// that cannot be read is listed with EntryView::damage set.
  std::vector<EntryView> list(std::string_view tenant = kDefaultTenant) const MPS_EXCLUDES(mutex_);
  /// Bytes `tenant`'s hierarchies keep (the quota's count, EntryView::stored_bytes summed).
  std::uint64_t tenant_bytes(std::string_view tenant = kDefaultTenant) const MPS_EXCLUDES(mutex_);

  /// The current version (`version` 0), or an older one still held (EntryView::oldest_version
  /// on), rebuilt on demand: its levels are synthesized again from what the version stored, and
  /// their bytes reserved (RESOURCE_EXHAUSTED if they do not fit). FAILED_PRECONDITION before
  /// analysis, and VERSION_NOT_HELD for a version not held.
  Snapshot snapshot(const std::string& id, std::uint64_t version = 0) const MPS_EXCLUDES(mutex_);
  /// view() of an older version (0: the current one), as snapshot() reads it.
  EntryView view(const std::string& id, std::uint64_t version) const MPS_EXCLUDES(mutex_);

  /// Serializes the writers (analysis, edits) of one hierarchy; hold it while computing the next
  /// version. NOT_FOUND for an unknown id.
  struct WriterLock {
    // A plain std::mutex: it guards no member, it orders whole analyses and edits, and it is held
    // across calls (returned to the caller), which the annotations cannot follow.
    std::shared_ptr<std::mutex> mutex;  // outlives the lock even if the entry is deleted
    std::unique_lock<std::mutex> lock;
  };
  WriterLock lock_writer(const std::string& id) MPS_EXCLUDES(mutex_);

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
                        MemoryBudget::Reservation reservation = {}) MPS_EXCLUDES(mutex_);

  /// Called after every install() (outside the registry's locks) with the id and the version
  /// installed: the stream preparer's cue (stream_preparer.h). Set it once, before serving.
  void on_install(std::function<void(const std::string& id, std::uint64_t version)> hook) {
    on_install_ = std::move(hook);
  }

  /// NOT_FOUND for an unknown id. Readers keep their snapshots.
  void remove(const std::string& id) MPS_EXCLUDES(mutex_);

  /// Waits until this process may analyse `id` (with a shared store, one replica at a time per
  /// hierarchy: Store::claim_analysis); null once `give_up` answers true first. NOT_FOUND if the
  /// hierarchy is deleted.
  std::unique_ptr<AnalysisClaim> claim_analysis(const std::string& id,
                                                const std::function<bool()>& give_up);

  /// Waits up to `wait` for the version of `id` to differ from `version`. Returns the new
  /// snapshot, or nullopt on timeout; NOT_FOUND once the entry is deleted, CANCELLED on shutdown.
  std::optional<Snapshot> wait_for_change(const std::string& id, std::uint64_t version,
                                          std::chrono::milliseconds wait) const
      MPS_EXCLUDES(mutex_);

  /// Wakes every waiter; afterwards waits answer CANCELLED.
  void shutdown() MPS_EXCLUDES(mutex_);
  bool shutting_down() const { return shutdown_.load(); }

  /// A slot of the tenant's concurrent-stream limit (see StreamAdmission).
  using StreamSlot = server::StreamSlot;
  /// RESOURCE_EXHAUSTED when `tenant` runs max_concurrent_streams streams already, or, for a
  /// follower, max_follow_streams followers.
  StreamSlot acquire_stream(bool follow = false, std::string_view tenant = kDefaultTenant) {
    return streams_.acquire(follow, tenant);
  }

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
    EntryView view;      ///< what Info and List copy out
    std::string tenant;  ///< the owner (kept when the entry is evicted)
    bool loaded = true;  ///< false: listed from the store (or evicted), not read yet
    MemoryBudget::Reservation input_bytes;  ///< the input's hold on the budget
    MemoryBudget::Reservation model_bytes;  ///< the current version's
    std::shared_ptr<std::mutex> writer = std::make_shared<std::mutex>();
    std::uint64_t order = 0;
    std::uint64_t analysis_version = 0;  ///< with a store: see StoredVersion::analysis_version
    std::map<std::uint64_t, VersionRecord> history;  ///< without a store: the older versions
    std::uint64_t last_used = 0;                     ///< for eviction, least recently used first
    /// With a shared store, while unloaded because another replica committed a newer version: the
    /// version held before (and its hold on the budget, in model_bytes), whose analysis the newer
    /// one most often shares, so that the reload decodes only the newer version's own state.
    StoredVersion known;
  };
  /// An entry as a store lists it, not read yet.
  static Entry listed(const StoredEntry& stored);
  /// Takes a store's summary of the entry (kept while it matches the entry's version).
  static void take_summary(Entry& entry, const StoredEntry& stored);
  /// What list() shows of `entry`: its view, read from the store only when no summary stands in
  /// for it, with EntryView::damage set when it cannot be shown in full.
  EntryView listed_view(Entry& entry) const MPS_REQUIRES(mutex_);
  /// Bytes the entries of `tenant` keep.
  std::uint64_t tenant_bytes_locked(std::string_view tenant) const MPS_REQUIRES(mutex_);
  /// The entry of `id`, read from the store if it is not in memory; NOT_FOUND for an unknown id.
  Entry& find(const std::string& id) const MPS_REQUIRES(mutex_);
  /// Hierarchies of `tenant` held here.
  std::size_t tenant_entries_locked(std::string_view tenant) const MPS_REQUIRES(mutex_);
  /// Hierarchies of `tenant` in the shared store, every replica's (one list() of the store).
  std::size_t stored_hierarchies_of(std::string_view tenant) const;
  /// Reads `entry` from the store if it is not in memory, and marks it used.
  void load(Entry& entry) const MPS_REQUIRES(mutex_);
  /// Drops what `entry` holds in memory (it is read from the store on its next use).
  void unload_locked(Entry& entry) const MPS_REQUIRES(mutex_);
  /// With a shared store: reads `id` from the store and brings the entry in line (see
  /// reconcile_locked).
  void sync(const std::string& id) const MPS_EXCLUDES(mutex_);
  /// Applies what a shared store holds of `id` (nullopt: nothing): a newer version unloads the
  /// entry, a deleted hierarchy erases it, an unknown one is added (unless `only_known`). True
  /// when anything changed.
  bool reconcile_locked(const std::string& id, const std::optional<StoredEntry>& stored,
                        bool only_known = false) const MPS_REQUIRES(mutex_);
  /// The store's notification of a change by any replica (its listener's thread).
  void on_store_change(const StoreChange& change) MPS_EXCLUDES(mutex_);
  /// With a store, evicts least recently used entries other than `pinned` until `extra` more
  /// bytes fit the budget (or none is left to evict).
  void evict_locked(std::size_t extra, const Entry* pinned) const MPS_REQUIRES(mutex_);

  /// What rebuilding an older version reads, copied from its entry under mutex_.
  struct OlderVersion {
    std::string id;
    std::uint64_t version = 0;
    std::size_t bytes = 0;  ///< reserved before it is rebuilt: the current version's
    EntryView held;         ///< the entry as it was (for VERSION_NOT_HELD)
    StoredVersion known;    ///< with a store: the current version, lent to the decoder
    std::optional<VersionRecord> record;  ///< without one: what the version kept
  };
  /// What rebuilding `version` of `entry` reads; VERSION_NOT_HELD for one not held.
  OlderVersion plan_older_version(const Entry& entry, std::uint64_t version) const
      MPS_REQUIRES(mutex_);
  /// Rebuilds an older version (without mutex_: it decodes and synthesizes).
  Snapshot rebuild(const OlderVersion& plan) const MPS_EXCLUDES(mutex_);

  /// What install() decided about the version it installs.
  struct InstallStep {
    std::uint64_t based_on = 0;  ///< the version it replaces
    std::uint64_t next = 0;      ///< the version installed
    std::uint64_t oldest = 0;    ///< the oldest version kept once it is
    bool analysed = false;       ///< a hierarchy of its own (stored with its structure)
    std::string what;            ///< "version 3 of 'h1'", for messages
  };
  /// The entry `id` at version `based_on`, read in; ABORTED if it was deleted or changed.
  Entry& entry_to_change(const std::string& id, std::uint64_t based_on) const MPS_REQUIRES(mutex_);
  /// With a store: writes the version (and the summary List reads) before anything changes in
  /// memory; answers its stored bytes. Over the quota, or after a replica's conflicting commit,
  /// it throws with the entry as it was (reconciled with the store after a conflict).
  std::uint64_t store_version(Entry& entry, const InstallStep& step,
                              const std::shared_ptr<const Model>& model,
                              const std::optional<AnalysisStats>& analysis) MPS_REQUIRES(mutex_);
  /// Without a store: the version replaced, kept as its own levels while it is among the newest
  /// (nullopt when it is not, or there is none), and its bytes in `record_bytes`.
  std::optional<VersionRecord> record_of_replaced(const Entry& entry, const InstallStep& step,
                                                  std::size_t* record_bytes) const
      MPS_REQUIRES(mutex_);
  /// Without a store: the bytes `entry` keeps with the new version (`model_bytes` of model,
  /// `record_bytes` of the replaced one); over the owner's quota, throws with nothing changed.
  std::uint64_t check_memory_quota(const Entry& entry, const InstallStep& step,
                                   std::size_t model_bytes, std::size_t record_bytes) const
      MPS_REQUIRES(mutex_);
  /// What install() changes in memory once every check has passed (nothing here can fail).
  struct Commit {
    std::shared_ptr<const Model> model;
    std::size_t bytes = 0;  ///< model_bytes(*model)
    std::optional<AnalysisStats> analysis;
    MemoryBudget::Reservation reservation;  ///< becomes the entry's hold on the model
    std::uint64_t stored_bytes = 0;
    std::optional<VersionRecord> record;  ///< the replaced version, kept (without a store)
    std::size_t record_bytes = 0;
  };
  /// Makes the version current in `entry`, keeps the replaced one (if recorded) and lets the
  /// versions older than step.oldest go.
  void commit_version(Entry& entry, const InstallStep& step, Commit commit) MPS_REQUIRES(mutex_);

  Limits limits_;
  mutable MemoryBudget budget_;    // before entries_: their reservations release into it
  mutable PayloadCache payloads_;  // its lock is never held while taking mutex_ or the budget's
  mutable TileOutputs tile_outputs_{budget_, limits_.tile_cache_bytes};  // after budget_
  SharedTileJobs* shared_tile_jobs_ = nullptr;  // set before serving starts, then only read
  mutable Mutex mutex_;
  mutable Mutex name_mutex_;
  std::string replica_name_ MPS_GUARDED_BY(name_mutex_);
  mutable std::condition_variable changed_;  // waits with mutex_
  Store* store_ = nullptr;                   // set by the constructor, then only read
  bool shared_ = false;                      // store_->shared()
  mutable std::map<std::string, Entry> entries_ MPS_GUARDED_BY(mutex_);  // mutable: lazily loaded
  std::uint64_t next_id_ MPS_GUARDED_BY(mutex_) = 1;
  mutable std::uint64_t use_clock_ MPS_GUARDED_BY(mutex_) = 0;
  std::atomic<bool> shutdown_{false};
  StreamAdmission streams_;
  std::function<void(const std::string&, std::uint64_t)> on_install_;  // set before serving
};

}  // namespace mps::server
