#include "registry.h"

#include <algorithm>
#include <climits>
#include <cstdio>
#include <iostream>
#include <set>
#include <stdexcept>
#include <utility>

#include "fault_points.h"
#include "logic.h"
#include "mps/error.h"
#include "mps/wire/convert.h"
#include "registry_internal.h"
#include "tenant_quota.h"

namespace mps::server {

std::size_t model_bytes(const Model& model) {
  // The kd-trees and dependency radii that make its edits incremental, too.
  std::size_t bytes = model.hierarchy().structure_bytes() + model.index_bytes();
  // Every level has positions and normals; counted without waiting for a deferred one.
  for (int l = 0; l < model.level_count(); ++l) bytes += 2 * model.point_count(l) * sizeof(Vec3);
  return bytes;
}

namespace {
/// The oldest version kept once `version` is the newest.
std::uint64_t oldest_kept(std::uint64_t version, std::size_t keep) {
  return version > keep ? version - keep + 1 : 1;
}

ServiceError version_not_held(const std::string& id, std::uint64_t version, const EntryView& view) {
  return ServiceError(grpc::StatusCode::FAILED_PRECONDITION,
                      "version " + std::to_string(version) + " of '" + echoed(id) +
                          "' is not held; the server holds versions " +
                          std::to_string(view.oldest_version) + " to " +
                          std::to_string(view.snapshot.version),
                      error_info(v1::ErrorInfo::VERSION_NOT_HELD, id, view.snapshot.version));
}

// The one answer for an id that is not the caller's to see, whether it was never issued, was
// deleted, or is another tenant's.
ServiceError not_found(const std::string& id) {
  return ServiceError(grpc::StatusCode::NOT_FOUND, "no hierarchy with id '" + echoed(id) + "'",
                      error_info(v1::ErrorInfo::HIERARCHY_NOT_FOUND, id));
}
}  // namespace

Registry::Registry(Limits limits)
    : limits_(limits),
      budget_(limits.memory_budget_bytes),
      streams_(limits.max_concurrent_streams, limits.max_follow_streams) {
  // The cache holds what the budget's reservations leave; it is not itself reserved, and every
  // checked reservation evicts it first (make_room, the budget's hook), so it always gives way.
  payloads_.set_room([this] {
    const std::size_t used = budget_.used();
    return used < budget_.limit() ? budget_.limit() - used : 0;
  });
  budget_.set_make_room([this](std::size_t extra) {
    make_room(extra);
    if (store_ != nullptr) {
      // Every checked reservation is made without mutex_ held (see add()).
      MutexLock lock(mutex_);
      evict_locked(extra, nullptr);
    }
  });
}

std::shared_ptr<CountedTileJobRunner> Registry::tile_runner() {
  if (shared_tile_jobs_ != nullptr) return shared_tile_jobs_->runner(tile_outputs_);
  return std::make_shared<ReusingTileJobRunner>(tile_outputs_, limits_.tile_threads);
}

void Registry::make_room(std::size_t extra) const {
  const std::size_t used = budget_.used();
  const std::size_t limit = budget_.limit();
  payloads_.trim(extra < limit && used < limit - extra ? limit - used - extra : 0);
  // The tile outputs are reserved: they give back what the new reservation still lacks.
  if (extra > limit) {
    tile_outputs_.free(extra);
  } else if (used > limit - extra) {
    tile_outputs_.free(used - (limit - extra));
  }
}

std::uint64_t Registry::tenant_bytes_locked(std::string_view tenant) const {
  std::uint64_t bytes = 0;
  for (const auto& [id, e] : entries_) {
    if (e.tenant == tenant) bytes += e.view.stored_bytes;
  }
  return bytes;
}

std::uint64_t Registry::tenant_bytes(std::string_view tenant) const {
  MutexLock lock(mutex_);
  return tenant_bytes_locked(tenant);
}

Registry::Registry(Limits limits, Store* store) : Registry(limits) {
  store_ = store;
  if (store_ == nullptr) return;
  shared_ = store_->shared();
  for (const StoredEntry& stored : store_->list()) entries_.emplace(stored.id, listed(stored));
  if (shared_) store_->watch([this](const StoreChange& change) { on_store_change(change); });
}

void Registry::set_replica_name(std::string name) {
  MutexLock lock(name_mutex_);
  replica_name_ = std::move(name);
}

std::string Registry::replica_name() const {
  MutexLock lock(name_mutex_);
  return replica_name_;
}

Registry::~Registry() {
  // No notification may reach this registry once it is gone.
  if (shared_) store_->watch({});
}

std::string Registry::add(std::string name, PointSet input, std::string_view tenant,
                          MemoryBudget::Reservation reserved) {
  check_name(name, limits_.max_name_bytes);
  const std::size_t bytes = input_bytes(input);
  // Reserved before mutex_ is taken: with a store, making room evicts other hierarchies.
  MemoryBudget::Reservation held =
      reserved.bytes() > 0
          ? std::move(reserved)
          : budget_.reserve(bytes, "an upload of " + std::to_string(input.size()) + " points");
  held.resize(bytes);

  // With a shared store the limit counts what every replica added (checked before the insert, so
  // replicas adding at the same moment may pass it together), and the store hands out the order.
  std::uint64_t order = 0;
  if (shared_) {
    check_hierarchy_count(limits_, stored_hierarchies_of(tenant), tenant);
    order = store_->next_order();
  }
  MutexLock lock(mutex_);
  if (!shared_) {
    check_hierarchy_count(limits_, tenant_entries_locked(tenant), tenant);
    order = store_ != nullptr ? store_->next_order() : next_id_++;
  }
  // Appended rather than "h" + std::to_string(order): GCC 12 warns about that form
  // (-Wrestrict, a false positive, GCC bug 105329).
  std::string id = "h";
  id += std::to_string(order);
  Entry entry;
  entry.view.id = id;
  entry.view.name = std::move(name);
  entry.view.input = std::make_shared<const PointSet>(std::move(input));
  entry.view.held_bytes = bytes;
  entry.input_bytes = std::move(held);
  entry.view.order = order;
  entry.order = order;
  entry.tenant = std::string(tenant);
  const std::string what = "an upload";
  // Durable before it is acknowledged; a failed write leaves the registry as it was (the id is
  // spent, never reused).
  if (store_ != nullptr) {
    StoredEntry stored{id, entry.view.name, order, 0, entry.tenant};
    auto summary = std::make_shared<v1::HierarchyInfo>(summary_of(entry.view));
    stored.summary = summary->SerializeAsString();
    entry.view.summary = std::move(summary);
    try {
      entry.view.stored_bytes = store_->put_input(
          stored, *entry.view.input, ByteQuota{entry.tenant, limits_.max_tenant_bytes});
    } catch (const QuotaExceeded& e) {
      throw over_quota(limits_, tenant, e.stored(), e.after(), what);
    }
  } else {
    entry.view.stored_bytes = bytes;
    const std::uint64_t kept = tenant_bytes_locked(tenant);
    if (kept + bytes > limits_.max_tenant_bytes) {
      throw over_quota(limits_, tenant, kept, kept + bytes, what);
    }
  }
  entries_.emplace(id, std::move(entry));
  return id;
}

PendingUpload Registry::begin_upload(std::string name, std::string_view tenant) {
  if (store_ == nullptr) throw std::logic_error("begin_upload needs a store");
  check_name(name, limits_.max_name_bytes);
  PendingUpload out;
  out.name = std::move(name);
  out.tenant = std::string(tenant);
  if (shared_) {
    check_hierarchy_count(limits_, stored_hierarchies_of(tenant), tenant);
  } else {
    MutexLock lock(mutex_);
    check_hierarchy_count(limits_, tenant_entries_locked(tenant), tenant);
  }
  out.order = store_->next_order();
  out.id = "h";  // appended: see add()
  out.id += std::to_string(out.order);
  out.writer = store_->begin_input(out.id);
  return out;
}

std::string Registry::commit_upload(PendingUpload pending, const InputSummary& input) {
  Entry entry;
  entry.view.id = pending.id;
  entry.view.name = pending.name;
  entry.view.order = pending.order;
  entry.order = pending.order;
  entry.tenant = pending.tenant;
  entry.loaded = false;  // read from the store on first use
  auto summary = std::make_shared<v1::HierarchyInfo>();
  summary->set_input_points(input.points);
  summary->set_input_has_normals(input.has_normals);
  for (const PointAttribute& a : input.attributes) {  // as fill_info lists a loaded input's
    v1::AttributeSummary* attribute = summary->add_attributes();
    attribute->set_name(a.name);
    attribute->set_type(std::string(attribute_type_name(a.type)));
    attribute->set_components(std::uint32_t(a.components));
  }
  wire::to_proto(input.box.min, summary->mutable_bounding_box()->mutable_min());
  wire::to_proto(input.box.max, summary->mutable_bounding_box()->mutable_max());
  StoredEntry stored{pending.id, pending.name, pending.order, 0, pending.tenant};
  stored.summary = summary->SerializeAsString();
  entry.view.summary = std::move(summary);
  MutexLock lock(mutex_);
  // Uploads of one tenant that began together each passed the count: the first to end wins.
  if (!shared_) check_hierarchy_count(limits_, tenant_entries_locked(pending.tenant), pending.tenant);
  try {
    entry.view.stored_bytes = pending.writer->commit(
        stored, ByteQuota{pending.tenant, limits_.max_tenant_bytes});
  } catch (const QuotaExceeded& e) {
    throw over_quota(limits_, pending.tenant, e.stored(), e.after(), "an upload");
  }
  const std::string id = pending.id;
  entries_.emplace(id, std::move(entry));
  return id;
}

std::size_t Registry::stored_hierarchies_of(std::string_view tenant) const {
  const std::vector<StoredEntry> stored = store_->list();
  return std::size_t(std::count_if(stored.begin(), stored.end(),
                                   [&](const StoredEntry& e) { return e.tenant == tenant; }));
}

std::size_t Registry::tenant_entries_locked(std::string_view tenant) const {
  return std::size_t(std::count_if(entries_.begin(), entries_.end(),
                                   [&](const auto& e) { return e.second.tenant == tenant; }));
}

Registry::Entry& Registry::find(const std::string& id) const {
  const auto it = entries_.find(id);
  if (it == entries_.end()) throw not_found(id);
  load(it->second);
  return it->second;
}

void Registry::check_owner(const std::string& id, std::string_view tenant) const {
  sync(id);  // a shared store: another replica may have added it, or deleted it
  MutexLock lock(mutex_);
  const auto it = entries_.find(id);
  if (it == entries_.end() || it->second.tenant != tenant) throw not_found(id);
}

EntryView Registry::view(const std::string& id) const {
  sync(id);
  MutexLock lock(mutex_);
  return find(id).view;
}

std::vector<EntryView> Registry::list(std::string_view tenant) const {
  // With a shared store, List answers what the store holds, whoever added it.
  std::optional<std::vector<StoredEntry>> stored;
  if (shared_) stored = store_->list();
  bool changed = false;
  std::vector<EntryView> out;
  {
    MutexLock lock(mutex_);
    if (stored) {
      std::set<std::string> present;
      std::uint64_t last = 0;
      for (const StoredEntry& s : *stored) {
        present.insert(s.id);
        last = std::max(last, s.order);
        changed |= reconcile_locked(s.id, s);
      }
      // Gone from the store (an entry added here after the listing was read stays).
      for (auto it = entries_.begin(); it != entries_.end();) {
        if (present.count(it->first) == 0 && it->second.order <= last) {
          payloads_.drop(it->first);
          it = entries_.erase(it);
          changed = true;
        } else {
          ++it;
        }
      }
    }
    std::vector<Entry*> ordered;
    for (auto& [id, e] : entries_) {
      if (e.tenant == tenant) ordered.push_back(&e);
    }
    std::sort(ordered.begin(), ordered.end(),
              [](const Entry* a, const Entry* b) { return a->order < b->order; });
    for (Entry* e : ordered) out.push_back(listed_view(*e));
  }
  if (changed) changed_.notify_all();
  return out;
}

EntryView Registry::listed_view(Entry& e) const {
  // Loaded, or listed from the summary the store keeps: nothing to read.
  if (!e.loaded && !e.view.summary) {
    // Stored before summaries (or its summary is damaged): read once, and its summary written
    // so that the next restart lists it without reading it.
    try {
      load(e);
    } catch (const std::exception& error) {
      // Listed with the reason (no input, no levels); Info and every other call that reads it
      // answer DATA_LOSS.
      EntryView out = e.view;
      out.damage = dynamic_cast<const ServiceError*>(&error) != nullptr
                       ? std::string(error.what())
                       : std::string(unreadable(e.view.id, error).what());
      return out;
    }
    try {
      store_->put_summary(e.view.id, e.view.snapshot.version, e.view.summary->SerializeAsString());
    } catch (const StoreError& error) {
      std::cerr << "mps-server: cannot write the summary of '" << e.view.id << "': " << error.what()
                << "\n";
    }
  }
  EntryView out = e.view;
  if (out.name.size() > limits_.max_name_bytes) {
    // Stored by a server with a larger --max-name-bytes, or damaged: cut, so that it cannot
    // crowd List's pages, and said so.
    out.damage = "its stored name has " + std::to_string(out.name.size()) +
                 " bytes, over the limit of " + std::to_string(limits_.max_name_bytes) +
                 " (--max-name-bytes); listed cut short";
    out.name.resize(limits_.max_name_bytes);
  }
  return out;
}

Snapshot Registry::snapshot(const std::string& id, std::uint64_t version) const {
  sync(id);
  MutexLock lock(mutex_);
  Entry& entry = find(id);
  const EntryView& e = entry.view;
  if (!e.snapshot.model) {
    throw ServiceError(grpc::StatusCode::FAILED_PRECONDITION,
                       "hierarchy '" + id + "' is not analysed yet; run analyze first",
                       error_info(v1::ErrorInfo::NOT_ANALYSED, id));
  }
  if (version == 0 || version == e.snapshot.version) return e.snapshot;
  const OlderVersion plan = plan_older_version(entry, version);
  lock.unlock();
  return rebuild(plan);
}

Registry::OlderVersion Registry::plan_older_version(const Entry& entry,
                                                    std::uint64_t version) const {
  const EntryView& e = entry.view;
  if (version > e.snapshot.version || version < e.oldest_version) {
    throw version_not_held(e.id, version, e);
  }
  OlderVersion plan;
  plan.id = e.id;
  plan.version = version;
  plan.bytes = model_bytes(*e.snapshot.model);
  if (store_ != nullptr) {
    plan.known = StoredVersion{e.snapshot.version, e.snapshot.model, entry.analysis_version};
    plan.held = e;
    return plan;
  }
  const auto it = entry.history.find(version);
  if (it == entry.history.end()) throw version_not_held(e.id, version, e);
  const VersionRecord& record = it->second;
  plan.record.emplace();
  plan.record->hierarchy = record.hierarchy;
  plan.record->synthesis = record.synthesis;
  plan.record->levels = record.levels;
  return plan;
}

Snapshot Registry::rebuild(const OlderVersion& plan) const {
  auto hold = std::make_shared<MemoryBudget::Reservation>(budget_.reserve(
      plan.bytes, "version " + std::to_string(plan.version) + " of '" + plan.id + "'"));
  Snapshot out;
  out.version = plan.version;
  if (!plan.record) {
    std::optional<StoredVersion> stored = store_->load_version(plan.id, plan.version, &plan.known);
    if (!stored) throw version_not_held(plan.id, plan.version, plan.held);  // dropped meanwhile
    out.model = std::move(stored->model);
  } else {
    std::vector<PointSet> copies;
    copies.reserve(plan.record->levels.size());
    for (const auto& level : plan.record->levels) copies.push_back(*level);
    out.model = std::make_shared<const Model>(
        Model::restored(plan.record->hierarchy, plan.record->synthesis, std::move(copies)));
  }
  hold->resize(model_bytes(*out.model));
  out.hold = std::move(hold);
  return out;
}

EntryView Registry::view(const std::string& id, std::uint64_t version) const {
  EntryView out = view(id);
  if (version == 0 || version == out.snapshot.version) return out;
  out.snapshot = snapshot(id, version);
  // The analysis summary and bytes describe the current version only.
  out.analysis.reset();
  return out;
}

Registry::WriterLock Registry::lock_writer(const std::string& id) {
  std::shared_ptr<std::mutex> writer;
  sync(id);
  {
    MutexLock lock(mutex_);
    writer = find(id).writer;
  }
  WriterLock out{writer, std::unique_lock<std::mutex>(*writer)};
  return out;
}

void Registry::reserve(std::size_t extra) const {
  make_room(extra);
  const std::size_t used = budget_.used();
  if (extra > limits_.memory_budget_bytes || used > limits_.memory_budget_bytes - extra) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server's memory budget of " +
                           std::to_string(limits_.memory_budget_bytes >> 20) +
                           " MiB has no room for another " + std::to_string(extra >> 20) + " MiB",
                       limit_info("memory-budget-mb", limits_.memory_budget_bytes >> 20));
  }
}

std::uint64_t Registry::install(const std::string& id, std::uint64_t based_on,
                                std::shared_ptr<const Model> model,
                                std::optional<AnalysisStats> analysis,
                                MemoryBudget::Reservation reservation) {
  const std::size_t bytes = model_bytes(*model);
  if (reservation.bytes() == 0) reservation = budget_.adopt(0);
  std::uint64_t version = 0;
  {
    MutexLock lock(mutex_);
    Entry& entry = entry_to_change(id, based_on);
    const EntryView& e = entry.view;
    const std::shared_ptr<const Model>& previous = e.snapshot.model;
    InstallStep step;
    step.based_on = based_on;
    step.next = based_on + 1;
    // A hierarchy other than the current version's (an analysis, or a revert past one) is
    // stored with the version; an edit stores only its own state.
    step.analysed =
        analysis.has_value() || !previous || previous->hierarchy_ptr() != model->hierarchy_ptr();
    step.oldest = std::max(e.oldest_version == 0 ? step.next : e.oldest_version,
                           oldest_kept(step.next, limits_.keep_versions));
    step.what = "version " + std::to_string(step.next) + " of '" + id + "'";
    Commit commit;
    if (store_ != nullptr) {
      commit.stored_bytes = store_version(entry, step, model, analysis);
    } else {
      commit.record = record_of_replaced(entry, step, &commit.record_bytes);
      commit.stored_bytes = check_memory_quota(entry, step, bytes, commit.record_bytes);
    }
    commit.model = std::move(model);
    commit.bytes = bytes;
    commit.analysis = std::move(analysis);
    commit.reservation = std::move(reservation);
    commit_version(entry, step, std::move(commit));
    version = step.next;
  }
  payloads_.set_current(id, version);
  changed_.notify_all();
  if (on_install_) on_install_(id, version);
  return version;
}

Registry::Entry& Registry::entry_to_change(const std::string& id, std::uint64_t based_on) const {
  const auto it = entries_.find(id);
  if (it == entries_.end()) {
    throw ServiceError(grpc::StatusCode::ABORTED,
                       "hierarchy '" + id + "' was deleted while it was being changed",
                       error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id));
  }
  load(it->second);
  const EntryView& e = it->second.view;
  if (e.snapshot.version != based_on) {
    throw ServiceError(grpc::StatusCode::ABORTED,
                       "hierarchy '" + id + "' changed to version " +
                           std::to_string(e.snapshot.version) + " meanwhile",
                       error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id, e.snapshot.version));
  }
  return it->second;
}

std::uint64_t Registry::store_version(Entry& entry, const InstallStep& step,
                                      const std::shared_ptr<const Model>& model,
                                      const std::optional<AnalysisStats>& analysis) {
  EntryView& e = entry.view;
  const std::string id = e.id;  // a copy: reconciling after a conflict may erase the entry
  // The entry as it will be, for the summary List reads while the hierarchy is not loaded.
  EntryView after = e;
  after.snapshot = Snapshot{model, step.next, nullptr};
  after.oldest_version = step.oldest;
  if (analysis) {
    after.analysis = analysis;
  } else if (step.analysed) {
    after.analysis.reset();
  }
  auto summary = std::make_shared<v1::HierarchyInfo>(summary_of(after));
  std::uint64_t stored_bytes = 0;
  try {
    stored_bytes =
        store_->put_version(id, step.next, *model, step.analysed, analysis ? &*analysis : nullptr,
                            limits_.keep_versions, summary->SerializeAsString(),
                            ByteQuota{entry.tenant, limits_.max_tenant_bytes});
  } catch (const QuotaExceeded& q) {
    throw over_quota(limits_, entry.tenant, q.stored(), q.after(), step.what);
  } catch (const StoreConflict& conflict) {
    // Another replica committed first, or deleted the hierarchy: what this one holds is
    // stale, and this change is refused as a concurrent one.
    const ServiceError refused =
        conflict.deleted()
            ? ServiceError(grpc::StatusCode::ABORTED,
                           "hierarchy '" + id + "' was deleted while it was being changed",
                           error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id))
            : ServiceError(grpc::StatusCode::ABORTED,
                           "hierarchy '" + id + "' changed to version " +
                               std::to_string(conflict.current()) + " meanwhile",
                           error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id, conflict.current()));
    std::optional<StoredEntry> now;
    if (!conflict.deleted()) {
      now = StoredEntry{id, e.name, entry.order, conflict.current(), entry.tenant};
    }
    if (reconcile_locked(id, now, true)) changed_.notify_all();
    throw refused;
  }
  e.summary = std::move(summary);
  return stored_bytes;
}

std::optional<Registry::VersionRecord> Registry::record_of_replaced(
    const Entry& entry, const InstallStep& step, std::size_t* record_bytes) const {
  // Without a store the replaced version stays as its own levels (while it is among the
  // newest keep_versions): the quota counts them before anything changes.
  const std::shared_ptr<const Model>& previous = entry.view.snapshot.model;
  *record_bytes = 0;
  if (!previous || step.based_on < step.oldest) return std::nullopt;
  VersionRecord record;
  record.hierarchy = previous->hierarchy_ptr();
  record.synthesis = previous->synthesis_options();
  for (int l = 0; l <= previous->anchor_level(); ++l) {
    record.levels.push_back(previous->level_ptr(l));
    *record_bytes += input_bytes(previous->level(l));
  }
  return record;
}

std::uint64_t Registry::check_memory_quota(const Entry& entry, const InstallStep& step,
                                           std::size_t model_bytes,
                                           std::size_t record_bytes) const {
  const EntryView& e = entry.view;
  std::uint64_t stored_bytes = input_bytes(*e.input) + model_bytes + record_bytes;
  for (auto h = entry.history.lower_bound(step.oldest); h != entry.history.end(); ++h) {
    stored_bytes += h->second.bytes.bytes();
  }
  const std::uint64_t kept = tenant_bytes_locked(entry.tenant);
  const std::uint64_t total = kept - e.stored_bytes + stored_bytes;
  if (total > limits_.max_tenant_bytes && stored_bytes > e.stored_bytes) {
    throw over_quota(limits_, entry.tenant, kept, total, step.what);
  }
  return stored_bytes;
}

void Registry::commit_version(Entry& entry, const InstallStep& step, Commit commit) {
  EntryView& e = entry.view;
  if (commit.record) {
    commit.record->bytes = budget_.adopt(commit.record_bytes);
    entry.history.emplace(step.based_on, std::move(*commit.record));
  }
  if (step.analysed) entry.analysis_version = step.next;
  e.oldest_version = step.oldest;
  entry.history.erase(entry.history.begin(), entry.history.lower_bound(step.oldest));
  const std::size_t bytes = commit.bytes;
  commit.reservation.resize(bytes);
  entry.model_bytes = std::move(commit.reservation);
  std::size_t history_bytes = 0;
  for (const auto& [v, held] : entry.history) history_bytes += held.bytes.bytes();
  e.held_bytes = input_bytes(*e.input) + bytes + history_bytes;
  e.stored_bytes = commit.stored_bytes;
  e.snapshot = Snapshot{std::move(commit.model), step.next, nullptr};
  if (commit.analysis) {
    e.analysis = std::move(commit.analysis);
  } else if (step.analysed) {
    e.analysis.reset();  // a revert past an analysis: its statistics are not held
  }
  evict_locked(0, &entry);
}

void Registry::remove(const std::string& id) {
  sync(id);
  {
    MutexLock lock(mutex_);
    if (entries_.count(id) == 0) find(id);  // NOT_FOUND
    if (store_ != nullptr) store_->remove(id);
    entries_.erase(id);
  }
  payloads_.drop(id);
  changed_.notify_all();
}

std::optional<Snapshot> Registry::wait_for_change(const std::string& id, std::uint64_t version,
                                                  std::chrono::milliseconds wait) const {
  MutexLock lock(mutex_);
  std::optional<Snapshot> out;
  const auto ready = [&] {
    mutex_.assert_held();  // the wait calls it with mutex_ held
    if (shutdown_.load()) return true;
    const auto it = entries_.find(id);
    return it == entries_.end() || it->second.view.snapshot.version != version;
  };
  if (!ready()) fault::hit("registry.waiting-for-change");  // under the lock: pause(0) only
  changed_.wait_for(lock.native(), wait, ready);
  if (shutdown_.load()) {
    throw ServiceError(grpc::StatusCode::CANCELLED, "the server is shutting down");
  }
  const auto it = entries_.find(id);
  if (it == entries_.end()) {
    throw ServiceError(grpc::StatusCode::NOT_FOUND, "hierarchy '" + id + "' was deleted",
                       error_info(v1::ErrorInfo::HIERARCHY_NOT_FOUND, id));
  }
  if (it->second.view.snapshot.version != version) {
    load(it->second);  // a newer version another replica committed is read now
    out = it->second.view.snapshot;
  }
  return out;
}

std::unique_ptr<AnalysisClaim> Registry::claim_analysis(const std::string& id,
                                                        const std::function<bool()>& give_up) {
  if (store_ == nullptr) return std::make_unique<LocalClaim>();
  try {
    return store_->claim_analysis(id, give_up);
  } catch (const StoreConflict&) {
    throw ServiceError(grpc::StatusCode::NOT_FOUND, "hierarchy '" + id + "' was deleted",
                       error_info(v1::ErrorInfo::HIERARCHY_NOT_FOUND, id));
  }
}

void Registry::shutdown() {
  {
    MutexLock lock(mutex_);
    shutdown_.store(true);
  }
  changed_.notify_all();
}

}  // namespace mps::server
