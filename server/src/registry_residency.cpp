// Which hierarchies a Registry holds in memory, and how it keeps them in line with its store:
// an entry listed from the store is read on first use (load), the least recently used give way
// when the memory budget needs their room (evict), and with a shared store what other replicas
// committed or deleted is applied as it is learnt (sync, reconcile, the store's notifications).
// The hierarchies and their versions themselves are in registry.cpp.

#include <iostream>
#include <map>
#include <string>
#include <utility>
#include <vector>

#include "registry.h"
#include "registry_internal.h"
#include "service_error.h"

namespace mps::server {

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
    MutexLock lock(mutex_);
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
    MutexLock lock(mutex_);
    std::vector<std::string> held;
    for (const auto& [id, e] : entries_) held.push_back(id);
    for (const std::string& id : held) {
      const auto it = stored.find(id);
      changed |= reconcile_locked(
          id, it == stored.end() ? std::nullopt : std::optional<StoredEntry>(it->second), true);
    }
  } else {
    MutexLock lock(mutex_);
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

}  // namespace mps::server
