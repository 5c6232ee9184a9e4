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

namespace mps::server {

void validate(const Limits& limits) {
  const auto fail = [](const std::string& why) { throw std::invalid_argument(why); };
  if (limits.max_upload_bytes == 0) fail("the upload limit must be at least 1 MiB");
  if (limits.max_upload_points < 16) fail("the upload point limit must be at least 16");
  if (limits.max_hierarchies == 0) fail("the hierarchy limit must be at least 1");
  if (limits.max_tenant_bytes == 0) fail("the tenant byte quota must be at least 1 MiB");
  if (limits.memory_budget_bytes == 0) fail("the memory budget must be at least 1 MiB");
  if (limits.max_concurrent_streams < 1) fail("the stream limit must be at least 1");
  if (limits.max_follow_streams < 0 ||
      limits.max_follow_streams > limits.max_concurrent_streams) {
    fail("the follower limit must be in 0.." + std::to_string(limits.max_concurrent_streams) +
         " (the stream limit)");
  }
  // gRPC takes message sizes as int.
  if (limits.max_message_bytes < (std::size_t(1) << 20) ||
      limits.max_message_bytes > std::size_t(INT_MAX)) {
    fail("the message limit must be in 1..2047 MiB");
  }
  if (limits.max_name_bytes == 0 || limits.max_name_bytes > 4096) {
    fail("the name limit must be in 1..4096 bytes");
  }
  if (limits.upload_idle_timeout.count() <= 0 || limits.upload_timeout.count() <= 0) {
    fail("upload timeouts must be positive");
  }
  if (limits.max_tenant_uploads < 1) fail("the upload limit per tenant must be at least 1");
  if (limits.keep_versions < 1 || limits.keep_versions > 1000) {
    fail("the versions kept must be in 1..1000");
  }
}

void MemoryBudget::Reservation::grow(std::size_t extra, const std::string& what) {
  if (!state_) throw std::logic_error("MemoryBudget: growing an empty reservation");
  if (state_->make_room) state_->make_room(extra);
  std::lock_guard lock(state_->mutex);
  if (extra > state_->limit || state_->used > state_->limit - extra) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server's memory budget of " + std::to_string(state_->limit >> 20) +
                           " MiB has no room for " + what + " (" +
                           std::to_string((extra + (1 << 20) - 1) >> 20) + " MiB more, " +
                           std::to_string(state_->used >> 20) + " MiB in use); try again later",
                       limit_info("memory-budget-mb", state_->limit >> 20));
  }
  state_->used += extra;
  bytes_ += extra;
}

void MemoryBudget::Reservation::resize(std::size_t bytes) {
  if (!state_) throw std::logic_error("MemoryBudget: resizing an empty reservation");
  std::lock_guard lock(state_->mutex);
  state_->used = state_->used - bytes_ + bytes;
  bytes_ = bytes;
}

void MemoryBudget::Reservation::release() {
  if (!state_) return;
  {
    std::lock_guard lock(state_->mutex);
    state_->used -= bytes_;
  }
  bytes_ = 0;
  state_.reset();
}

MemoryBudget::Reservation MemoryBudget::reserve(std::size_t bytes, const std::string& what) {
  Reservation r;
  r.state_ = state_;
  r.grow(bytes, what);
  return r;
}

MemoryBudget::Reservation MemoryBudget::adopt(std::size_t bytes) {
  Reservation r;
  r.state_ = state_;
  r.resize(bytes);
  return r;
}

std::size_t MemoryBudget::used() const {
  std::lock_guard lock(state_->mutex);
  return state_->used;
}

std::size_t model_bytes(const Model& model) {
  // The kd-trees and dependency radii that make its edits incremental, too.
  std::size_t bytes = model.hierarchy().structure_bytes() + model.index_bytes();
  // Every level has positions and normals; counted without waiting for a deferred one.
  for (int l = 0; l < model.level_count(); ++l) bytes += 2 * model.point_count(l) * sizeof(Vec3);
  return bytes;
}

namespace {
std::size_t input_bytes(const PointSet& points) {
  return (points.positions.size() + points.normals.size()) * sizeof(Vec3);
}

/// The oldest version kept once `version` is the newest.
std::uint64_t oldest_kept(std::uint64_t version, std::size_t keep) {
  return version > keep ? version - keep + 1 : 1;
}

ServiceError version_not_held(const std::string& id, std::uint64_t version,
                              const EntryView& view) {
  return ServiceError(grpc::StatusCode::FAILED_PRECONDITION,
                      "version " + std::to_string(version) + " of '" + echoed(id) +
                          "' is not held; the server holds versions " +
                          std::to_string(view.oldest_version) + " to " +
                          std::to_string(view.snapshot.version),
                      error_info(v1::ErrorInfo::VERSION_NOT_HELD, id, view.snapshot.version));
}

// A hierarchy whose stored records a checksum, the database or a decoder refused: it is lost (and
// stays listed, so that it can be deleted); the others are served as before.
ServiceError unreadable(const std::string& id, const std::exception& e) {
  std::string why = e.what();
  if (why.rfind("store: ", 0) == 0) why.erase(0, 7);
  return ServiceError(grpc::StatusCode::DATA_LOSS,
                      "hierarchy '" + id + "' cannot be read from the store: " + why,
                      error_info(v1::ErrorInfo::SERVER_ERROR, id));
}

// MiB with one decimal, for messages.
std::string mib(std::uint64_t bytes) {
  char text[32];
  std::snprintf(text, sizeof text, "%.1f", double(bytes) / double(1 << 20));
  return text;
}

// A write that would take `tenant` over its byte quota: `stored` bytes kept now, `after` with it.
ServiceError over_quota(const Limits& limits, std::string_view tenant, std::uint64_t stored,
                        std::uint64_t after, const std::string& what) {
  return ServiceError(
      grpc::StatusCode::RESOURCE_EXHAUSTED,
      "tenant '" + std::string(tenant) + "' would keep " + mib(after) + " MiB with " + what + " (" +
          mib(after - std::min(after, stored)) + " MiB more), over its quota of " +
          std::to_string(limits.max_tenant_bytes >> 20) + " MiB (--max-tenant-mb; " + mib(stored) +
          " MiB kept now); delete a hierarchy first",
      limit_info("max-tenant-mb", limits.max_tenant_bytes >> 20));
}

// What List shows of `view` (an entry that holds its input), as the store keeps it: without the
// fields that are not the version's (name and id are columns of their own, the bytes change
// without a new version).
v1::HierarchyInfo summary_of(const EntryView& view) {
  v1::HierarchyInfo info;
  fill_info(view, &info, false);
  info.clear_id();
  info.clear_name();
  info.clear_held_bytes();
  info.clear_stored_bytes();
  info.clear_damage();
  return info;
}

}  // namespace

void check_name_characters(std::string_view name) {
  for (std::size_t i = 0; i < name.size(); ++i) {
    const auto c = static_cast<unsigned char>(name[i]);
    // C1 controls U+0080..U+009F are 0xC2 0x80..0x9F in UTF-8.
    const bool c1 = c == 0xC2 && i + 1 < name.size() &&
                    (static_cast<unsigned char>(name[i + 1]) & 0xE0) == 0x80;
    if (c < 0x20 || c == 0x7F || c1) {
      char code[8];
      std::snprintf(code, sizeof code, "0x%02X",
                    c1 ? unsigned(static_cast<unsigned char>(name[i + 1])) : unsigned(c));
      throw InvalidInput(std::string("the name has a control character (") +
                         (c1 ? "U+00" + std::string(code + 2) : std::string(code)) +
                         ") at byte " + std::to_string(i) +
                         "; names are printable text (no ESC, BEL, newline or tab)");
    }
  }
}

namespace {

// The one answer for an id that is not the caller's to see, whether it was never issued, was
// deleted, or is another tenant's.
ServiceError not_found(const std::string& id) {
  return ServiceError(grpc::StatusCode::NOT_FOUND, "no hierarchy with id '" + echoed(id) + "'",
                      error_info(v1::ErrorInfo::HIERARCHY_NOT_FOUND, id));
}
}  // namespace

Registry::Registry(Limits limits) : limits_(limits), budget_(limits.memory_budget_bytes) {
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
      std::lock_guard lock(mutex_);
      evict_locked(extra, nullptr);
    }
  });
}

void Registry::make_room(std::size_t extra) const {
  const std::size_t used = budget_.used();
  const std::size_t limit = budget_.limit();
  payloads_.trim(extra < limit && used < limit - extra ? limit - used - extra : 0);
}

Registry::Entry Registry::listed(const StoredEntry& stored) {
  Entry entry;
  entry.view.id = stored.id;
  entry.view.name = stored.name;
  entry.view.snapshot.version = stored.version;
  entry.view.order = stored.order;
  entry.order = stored.order;
  entry.tenant = stored.tenant;
  entry.loaded = false;
  entry.view.oldest_version = stored.version == 0 ? 0 : stored.version;  // set on load
  take_summary(entry, stored);
  return entry;
}

void Registry::take_summary(Entry& entry, const StoredEntry& stored) {
  entry.view.stored_bytes = stored.stored_bytes;
  entry.view.summary.reset();
  if (stored.summary.empty() || stored.version != entry.view.snapshot.version) return;
  auto info = std::make_shared<v1::HierarchyInfo>();
  // A summary that does not parse (or is of another version) is not used: List reads the
  // hierarchy instead.
  if (info->ParseFromString(stored.summary) && info->version() == stored.version) {
    entry.view.summary = std::move(info);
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
  std::lock_guard lock(mutex_);
  return tenant_bytes_locked(tenant);
}

Registry::Registry(Limits limits, Store* store) : Registry(limits) {
  store_ = store;
  if (store_ == nullptr) return;
  shared_ = store_->shared();
  for (const StoredEntry& stored : store_->list()) entries_.emplace(stored.id, listed(stored));
  if (shared_) store_->watch([this](const StoreChange& change) { on_store_change(change); });
}

Registry::~Registry() {
  // No notification may reach this registry once it is gone.
  if (shared_) store_->watch({});
}

void Registry::load(Entry& entry) const {
  entry.last_used = ++use_clock_;
  if (entry.loaded) return;
  // Under the registry's lock: simple, and a first read costs one decode and one synthesis.
  // Records found damaged are remembered: List shows why (EntryView::damage) from then on.
  const auto lost = [&](const std::exception& e) {
    ServiceError error = unreadable(entry.view.id, e);
    entry.view.damage = error.what();
    return error;
  };
  try {
    if (!entry.view.input) {
      auto input = std::make_shared<const PointSet>(store_->load_input(entry.view.id));
      entry.view.input = input;
      entry.input_bytes = budget_.adopt(input_bytes(*input));
    }
  } catch (const std::exception& e) {
    throw lost(e);
  }
  std::optional<StoredVersion> latest;
  try {
    latest = store_->load_version(entry.view.id, 0, entry.known.model ? &entry.known : nullptr);
  } catch (const std::exception& e) {
    throw lost(e);
  }
  entry.view.damage.clear();
  entry.known = {};
  entry.view.held_bytes = entry.input_bytes.bytes();
  if (latest) {
    const std::vector<std::uint64_t> held = store_->versions(entry.view.id);
    entry.model_bytes = budget_.adopt(model_bytes(*latest->model));
    entry.view.held_bytes += entry.model_bytes.bytes();
    entry.view.snapshot = Snapshot{std::move(latest->model), latest->version, nullptr};
    entry.view.oldest_version = held.empty() ? latest->version : held.front();
    entry.analysis_version = latest->analysis_version;
    entry.view.analysis = std::move(latest->analysis);
    // The cache's lock is never held while taking mutex_, so taking it here is safe.
    payloads_.set_current(entry.view.id, latest->version);
  }
  entry.loaded = true;
  // What List shows once the entry is evicted again (with a shared store the listing may have
  // carried none for this version).
  if (!entry.view.summary) {
    entry.view.summary = std::make_shared<const v1::HierarchyInfo>(summary_of(entry.view));
  }
  // What was read adopted its bytes unchecked: others give way, least recently used first.
  evict_locked(0, &entry);
}

void Registry::evict_locked(std::size_t extra, const Entry* pinned) const {
  if (store_ == nullptr) return;
  const auto fits = [&] {
    const std::size_t used = budget_.used();
    return extra <= budget_.limit() && used <= budget_.limit() - extra;
  };
  while (!fits()) {
    Entry* victim = nullptr;
    for (auto& [id, e] : entries_) {
      // Unloaded entries may still hold memory: the input and previous version of one that
      // another replica's commit made stale (see Entry::known).
      const bool holds = e.loaded || e.view.input || e.known.model;
      if (!holds || &e == pinned) continue;
      if (victim == nullptr || e.last_used < victim->last_used) victim = &e;
    }
    if (victim == nullptr) return;
    unload_locked(*victim);
  }
}

void Registry::unload_locked(Entry& entry) const {
  // Readers keep their snapshots; a writer's install() reads the entry again. The bytes held
  // by readers of an evicted version leave the budget before they leave memory.
  entry.view.input.reset();
  entry.view.snapshot.model.reset();
  entry.known = {};
  entry.view.held_bytes = 0;
  entry.input_bytes.release();
  entry.model_bytes.release();
  entry.loaded = false;
  payloads_.drop(entry.view.id);
}

void Registry::sync(const std::string& id) const {
  if (!shared_) return;
  const std::optional<StoredEntry> stored = store_->find(id);
  bool changed = false;
  {
    std::lock_guard lock(mutex_);
    changed = reconcile_locked(id, stored);
  }
  if (changed) changed_.notify_all();
}

bool Registry::reconcile_locked(const std::string& id, const std::optional<StoredEntry>& stored,
                                bool only_known) const {
  const auto it = entries_.find(id);
  if (!stored) {
    if (it == entries_.end()) return false;
    // Deleted by another replica: readers keep their snapshots, writers' installs are ABORTED.
    entries_.erase(it);
    payloads_.drop(id);
    return true;
  }
  if (it == entries_.end()) {
    if (only_known) return false;
    entries_.emplace(id, listed(*stored));
    return true;
  }
  Entry& entry = it->second;
  // Versions only grow: an older one read before this replica installed a newer one is no news.
  if (stored->version == entry.view.snapshot.version && !stored->summary.empty()) {
    entry.view.stored_bytes = stored->stored_bytes;
    if (!entry.view.summary) take_summary(entry, *stored);
  }
  if (stored->version <= entry.view.snapshot.version) return false;
  // Another replica committed a newer version: read it on next use. The input never changes,
  // and the version held lends its analysis to the reload (see Entry::known).
  if (entry.loaded && entry.view.snapshot.model) {
    entry.known = StoredVersion{entry.view.snapshot.version, entry.view.snapshot.model,
                                entry.analysis_version};
  }
  entry.view.snapshot = Snapshot{nullptr, stored->version, nullptr};
  entry.view.analysis.reset();
  take_summary(entry, *stored);  // from a listing; a notification carries none
  entry.loaded = false;
  payloads_.set_current(id, stored->version);
  return true;
}

void Registry::on_store_change(const StoreChange& change) {
  bool changed = false;
  if (change.id.empty()) {
    // Notifications may have been missed: every entry held is checked against the store.
    std::vector<StoredEntry> all;
    try {
      all = store_->list();
    } catch (const StoreError& e) {
      std::cerr << "mps-server: cannot check the hierarchies held against the store: " << e.what()
                << "\n";
      return;
    }
    std::map<std::string, StoredEntry> stored;
    for (StoredEntry& s : all) stored.emplace(s.id, std::move(s));
    std::lock_guard lock(mutex_);
    std::vector<std::string> held;
    for (const auto& [id, e] : entries_) held.push_back(id);
    for (const std::string& id : held) {
      const auto it = stored.find(id);
      changed |= reconcile_locked(
          id, it == stored.end() ? std::nullopt : std::optional<StoredEntry>(it->second), true);
    }
  } else {
    std::lock_guard lock(mutex_);
    const auto it = entries_.find(change.id);
    if (it != entries_.end()) {
      std::optional<StoredEntry> stored;
      if (!change.deleted) {
        stored = StoredEntry{change.id, it->second.view.name, it->second.order, change.version,
                             it->second.tenant};
      }
      changed = reconcile_locked(change.id, stored, true);
    }
  }
  if (changed) changed_.notify_all();
}

std::string Registry::add(std::string name, PointSet input, std::string_view tenant,
                          MemoryBudget::Reservation reserved) {
  if (name.size() > limits_.max_name_bytes) {
    throw ServiceError(grpc::StatusCode::INVALID_ARGUMENT,
                       "the name has " + std::to_string(name.size()) +
                           " bytes; the server's limit is " +
                           std::to_string(limits_.max_name_bytes),
                       name_limit_info(limits_.max_name_bytes));
  }
  check_name_characters(name);
  const std::size_t bytes = input_bytes(input);
  // Reserved before mutex_ is taken: with a store, making room evicts other hierarchies.
  MemoryBudget::Reservation held =
      reserved.bytes() > 0
          ? std::move(reserved)
          : budget_.reserve(bytes, "an upload of " + std::to_string(input.size()) + " points");
  held.resize(bytes);
  const auto check_count = [&](std::size_t owned) {
    if (owned < limits_.max_hierarchies) return;
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server holds its maximum of " +
                           std::to_string(limits_.max_hierarchies) + " hierarchies for tenant '" +
                           std::string(tenant) + "'; delete one first",
                       limit_info("max-hierarchies", limits_.max_hierarchies));
  };
  // With a shared store the limit counts what every replica added (checked before the insert, so
  // replicas adding at the same moment may pass it together), and the store hands out the order.
  std::uint64_t order = 0;
  if (shared_) {
    const std::vector<StoredEntry> stored = store_->list();
    check_count(std::size_t(std::count_if(stored.begin(), stored.end(),
                                          [&](const StoredEntry& e) { return e.tenant == tenant; })));
    order = store_->next_order();
  }
  std::lock_guard lock(mutex_);
  if (!shared_) {
    check_count(std::size_t(std::count_if(entries_.begin(), entries_.end(), [&](const auto& e) {
      return e.second.tenant == tenant;
    })));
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

Registry::Entry& Registry::find(const std::string& id) const {
  const auto it = entries_.find(id);
  if (it == entries_.end()) throw not_found(id);
  load(it->second);
  return it->second;
}

void Registry::check_owner(const std::string& id, std::string_view tenant) const {
  sync(id);  // a shared store: another replica may have added it, or deleted it
  std::lock_guard lock(mutex_);
  const auto it = entries_.find(id);
  if (it == entries_.end() || it->second.tenant != tenant) throw not_found(id);
}

EntryView Registry::view(const std::string& id) const {
  sync(id);
  std::lock_guard lock(mutex_);
  return find(id).view;
}

std::vector<EntryView> Registry::list(std::string_view tenant) const {
  // With a shared store, List answers what the store holds, whoever added it.
  std::optional<std::vector<StoredEntry>> stored;
  if (shared_) stored = store_->list();
  bool changed = false;
  std::vector<EntryView> out;
  {
    std::lock_guard lock(mutex_);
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
  std::unique_lock lock(mutex_);
  Entry& entry = find(id);
  const EntryView& e = entry.view;
  if (!e.snapshot.model) {
    throw ServiceError(grpc::StatusCode::FAILED_PRECONDITION,
                       "hierarchy '" + id + "' is not analysed yet; run analyze first",
                       error_info(v1::ErrorInfo::NOT_ANALYSED, id));
  }
  if (version == 0 || version == e.snapshot.version) return e.snapshot;
  return older_version(lock, entry, version);
}

Snapshot Registry::older_version(std::unique_lock<std::mutex>& lock, Entry& entry,
                                 std::uint64_t version) const {
  const EntryView& e = entry.view;
  const std::string id = e.id;
  if (version > e.snapshot.version || version < e.oldest_version) {
    throw version_not_held(id, version, e);
  }
  const std::size_t bytes = model_bytes(*e.snapshot.model);
  Snapshot out;
  out.version = version;
  if (store_ != nullptr) {
    const StoredVersion known{e.snapshot.version, e.snapshot.model, entry.analysis_version};
    const EntryView copy = e;
    lock.unlock();
    auto hold = std::make_shared<MemoryBudget::Reservation>(
        budget_.reserve(bytes, "version " + std::to_string(version) + " of '" + id + "'"));
    std::optional<StoredVersion> stored = store_->load_version(id, version, &known);
    if (!stored) throw version_not_held(id, version, copy);  // dropped meanwhile
    out.model = std::move(stored->model);
    hold->resize(model_bytes(*out.model));
    out.hold = std::move(hold);
    return out;
  }
  const auto it = entry.history.find(version);
  if (it == entry.history.end()) throw version_not_held(id, version, e);
  const VersionRecord& record = it->second;
  std::shared_ptr<const Hierarchy> hierarchy = record.hierarchy;
  SynthesisOptions synthesis = record.synthesis;
  std::vector<std::shared_ptr<const PointSet>> levels = record.levels;
  lock.unlock();
  auto hold = std::make_shared<MemoryBudget::Reservation>(
      budget_.reserve(bytes, "version " + std::to_string(version) + " of '" + id + "'"));
  std::vector<PointSet> copies;
  copies.reserve(levels.size());
  for (const auto& level : levels) copies.push_back(*level);
  out.model = std::make_shared<const Model>(
      Model::restored(std::move(hierarchy), std::move(synthesis), std::move(copies)));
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
    std::lock_guard lock(mutex_);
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
                           " MiB has no room for another " + std::to_string(extra >> 20) +
                           " MiB",
                       limit_info("memory-budget-mb", limits_.memory_budget_bytes >> 20));
  }
}

std::uint64_t Registry::install(const std::string& id, std::uint64_t based_on,
                                std::shared_ptr<const Model> model,
                                std::optional<AnalysisStats> analysis,
                                MemoryBudget::Reservation reservation) {
  std::uint64_t version = 0;
  const std::size_t bytes = model_bytes(*model);
  if (reservation.bytes() == 0) reservation = budget_.adopt(0);
  {
    std::lock_guard lock(mutex_);
    const auto it = entries_.find(id);
    if (it == entries_.end()) {
      throw ServiceError(grpc::StatusCode::ABORTED,
                         "hierarchy '" + id + "' was deleted while it was being changed",
                         error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id));
    }
    load(it->second);
    EntryView& e = it->second.view;
    if (e.snapshot.version != based_on) {
      throw ServiceError(grpc::StatusCode::ABORTED,
                         "hierarchy '" + id + "' changed to version " +
                             std::to_string(e.snapshot.version) + " meanwhile",
                         error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id, e.snapshot.version));
    }
    Entry& entry = it->second;
    const std::shared_ptr<const Model> previous = e.snapshot.model;
    // A hierarchy other than the current version's (an analysis, or a revert past one) is
    // stored with the version; an edit stores only its own state.
    const bool analysed =
        analysis.has_value() || !previous || previous->hierarchy_ptr() != model->hierarchy_ptr();
    const std::uint64_t next = based_on + 1;
    const std::uint64_t oldest = std::max(e.oldest_version == 0 ? next : e.oldest_version,
                                          oldest_kept(next, limits_.keep_versions));
    const std::string what = "version " + std::to_string(next) + " of '" + id + "'";
    std::uint64_t stored_bytes = 0;
    std::optional<VersionRecord> record;
    std::size_t record_bytes = 0;
    if (store_ != nullptr) {
      // The entry as it will be, for the summary List reads while the hierarchy is not loaded.
      EntryView after = e;
      after.snapshot = Snapshot{model, next, nullptr};
      after.oldest_version = oldest;
      if (analysis) {
        after.analysis = analysis;
      } else if (analysed) {
        after.analysis.reset();
      }
      auto summary = std::make_shared<v1::HierarchyInfo>(summary_of(after));
      try {
        stored_bytes = store_->put_version(
            id, next, *model, analysed, analysis ? &*analysis : nullptr, limits_.keep_versions,
            summary->SerializeAsString(), ByteQuota{entry.tenant, limits_.max_tenant_bytes});
      } catch (const QuotaExceeded& q) {
        throw over_quota(limits_, entry.tenant, q.stored(), q.after(), what);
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
                               error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id,
                                          conflict.current()));
        std::optional<StoredEntry> now;
        if (!conflict.deleted()) {
          now = StoredEntry{id, e.name, entry.order, conflict.current(), entry.tenant};
        }
        if (reconcile_locked(id, now, true)) changed_.notify_all();
        throw refused;
      }
      e.summary = std::move(summary);
    } else {
      // Without a store the replaced version stays as its own levels (while it is among the
      // newest keep_versions): the quota counts them before anything changes.
      if (previous && based_on >= oldest) {
        record.emplace();
        record->hierarchy = previous->hierarchy_ptr();
        record->synthesis = previous->synthesis_options();
        for (int l = 0; l <= previous->anchor_level(); ++l) {
          record->levels.push_back(previous->level_ptr(l));
          record_bytes += input_bytes(previous->level(l));
        }
      }
      stored_bytes = input_bytes(*e.input) + bytes + record_bytes;
      for (auto h = entry.history.lower_bound(oldest); h != entry.history.end(); ++h) {
        stored_bytes += h->second.bytes.bytes();
      }
      const std::uint64_t kept = tenant_bytes_locked(entry.tenant);
      const std::uint64_t total = kept - e.stored_bytes + stored_bytes;
      if (total > limits_.max_tenant_bytes && stored_bytes > e.stored_bytes) {
        throw over_quota(limits_, entry.tenant, kept, total, what);
      }
    }
    if (record) {
      record->bytes = budget_.adopt(record_bytes);
      entry.history.emplace(based_on, std::move(*record));
    }
    if (analysed) entry.analysis_version = next;
    e.oldest_version = oldest;
    entry.history.erase(entry.history.begin(), entry.history.lower_bound(oldest));
    reservation.resize(bytes);
    entry.model_bytes = std::move(reservation);
    std::size_t history_bytes = 0;
    for (const auto& [v, held] : entry.history) history_bytes += held.bytes.bytes();
    e.held_bytes = input_bytes(*e.input) + bytes + history_bytes;
    e.stored_bytes = stored_bytes;
    e.snapshot = Snapshot{std::move(model), next, nullptr};
    if (analysis) {
      e.analysis = std::move(analysis);
    } else if (analysed) {
      e.analysis.reset();  // a revert past an analysis: its statistics are not held
    }
    evict_locked(0, &entry);
    version = e.snapshot.version;
  }
  payloads_.set_current(id, version);
  changed_.notify_all();
  return version;
}

void Registry::remove(const std::string& id) {
  sync(id);
  {
    std::lock_guard lock(mutex_);
    if (entries_.count(id) == 0) find(id);  // NOT_FOUND
    if (store_ != nullptr) store_->remove(id);
    entries_.erase(id);
  }
  payloads_.drop(id);
  changed_.notify_all();
}

std::optional<Snapshot> Registry::wait_for_change(const std::string& id, std::uint64_t version,
                                                  std::chrono::milliseconds wait) const {
  std::unique_lock lock(mutex_);
  std::optional<Snapshot> out;
  const auto ready = [&] {
    if (shutdown_.load()) return true;
    const auto it = entries_.find(id);
    return it == entries_.end() || it->second.view.snapshot.version != version;
  };
  if (!ready()) fault::hit("registry.waiting-for-change");  // under the lock: pause(0) only
  changed_.wait_for(lock, wait, ready);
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
    std::lock_guard lock(mutex_);
    shutdown_.store(true);
  }
  changed_.notify_all();
}

Registry::StreamSlot Registry::acquire_stream(bool follow, std::string_view tenant) {
  StreamCounts* counts = nullptr;
  {
    std::lock_guard lock(streams_mutex_);
    auto it = streams_.find(tenant);
    if (it == streams_.end()) {
      it = streams_.emplace(std::string(tenant), std::make_unique<StreamCounts>()).first;
    }
    counts = it->second.get();
  }
  const int running = counts->streams.fetch_add(1);
  const int following = follow ? counts->followers.fetch_add(1) : 0;
  StreamSlot slot(&counts->streams, follow ? &counts->followers : nullptr);
  if (running >= limits_.max_concurrent_streams) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server already runs its maximum of " +
                           std::to_string(limits_.max_concurrent_streams) +
                           " concurrent streams for tenant '" + std::string(tenant) +
                           "'; try again later",
                       limit_info("max-streams", std::uint64_t(limits_.max_concurrent_streams)));
  }
  if (follow && following >= limits_.max_follow_streams) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server already runs its maximum of " +
                           std::to_string(limits_.max_follow_streams) +
                           " following streams for tenant '" + std::string(tenant) +
                           "'; try again later, or stream without follow",
                       limit_info("max-follow-streams", std::uint64_t(limits_.max_follow_streams)));
  }
  return slot;
}

}  // namespace mps::server
