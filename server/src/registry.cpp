#include "registry.h"

#include <algorithm>
#include <utility>

namespace mps::server {

std::size_t model_bytes(const Model& model) {
  std::size_t bytes = model.hierarchy().structure_bytes();
  for (int l = 0; l < model.level_count(); ++l) {
    const PointSet& level = model.level(l);
    bytes += (level.positions.size() + level.normals.size()) * sizeof(Vec3);
  }
  return bytes;
}

namespace {
std::size_t input_bytes(const PointSet& points) {
  return (points.positions.size() + points.normals.size()) * sizeof(Vec3);
}
}  // namespace

Registry::Registry(Limits limits) : limits_(limits) {
  payloads_.set_room([this] {
    std::lock_guard lock(mutex_);
    const std::size_t held = held_bytes_locked();
    return held < limits_.memory_budget_bytes ? limits_.memory_budget_bytes - held : 0;
  });
}

void Registry::make_room(std::size_t extra) const {
  std::size_t held = 0;
  {
    std::lock_guard lock(mutex_);
    held = held_bytes_locked();
  }
  const std::size_t budget = limits_.memory_budget_bytes;
  payloads_.trim(held + extra < budget ? budget - held - extra : 0);
}

std::string Registry::add(std::string name, PointSet input) {
  const std::size_t bytes = input_bytes(input);
  make_room(bytes);
  std::lock_guard lock(mutex_);
  if (entries_.size() >= limits_.max_hierarchies) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server holds its maximum of " +
                           std::to_string(limits_.max_hierarchies) +
                           " hierarchies; delete one first",
                       limit_info("max-hierarchies", limits_.max_hierarchies));
  }
  if (held_bytes_locked() + bytes > limits_.memory_budget_bytes) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the upload would exceed the server's memory budget of " +
                           std::to_string(limits_.memory_budget_bytes >> 20) + " MiB",
                       limit_info("memory-budget-mb", limits_.memory_budget_bytes >> 20));
  }
  const std::uint64_t order = next_id_++;
  // Appended rather than "h" + std::to_string(order): GCC 12 warns about that form
  // (-Wrestrict, a false positive, GCC bug 105329).
  std::string id = "h";
  id += std::to_string(order);
  Entry entry;
  entry.view.id = id;
  entry.view.name = std::move(name);
  entry.view.input = std::make_shared<const PointSet>(std::move(input));
  entry.view.held_bytes = bytes;
  entry.view.order = order;
  entry.order = order;
  entries_.emplace(id, std::move(entry));
  return id;
}

const Registry::Entry& Registry::find(const std::string& id) const {
  const auto it = entries_.find(id);
  if (it == entries_.end()) {
    throw ServiceError(grpc::StatusCode::NOT_FOUND, "no hierarchy with id '" + id + "'",
                       error_info(v1::ErrorInfo::HIERARCHY_NOT_FOUND, id));
  }
  return it->second;
}

EntryView Registry::view(const std::string& id) const {
  std::lock_guard lock(mutex_);
  return find(id).view;
}

std::vector<EntryView> Registry::list() const {
  std::lock_guard lock(mutex_);
  std::vector<const Entry*> ordered;
  for (const auto& [id, e] : entries_) ordered.push_back(&e);
  std::sort(ordered.begin(), ordered.end(),
            [](const Entry* a, const Entry* b) { return a->order < b->order; });
  std::vector<EntryView> out;
  for (const Entry* e : ordered) out.push_back(e->view);
  return out;
}

Snapshot Registry::snapshot(const std::string& id, std::uint64_t version) const {
  std::lock_guard lock(mutex_);
  const EntryView& e = find(id).view;
  if (!e.snapshot.model) {
    throw ServiceError(grpc::StatusCode::FAILED_PRECONDITION,
                       "hierarchy '" + id + "' is not analysed yet; run analyze first",
                       error_info(v1::ErrorInfo::NOT_ANALYSED, id));
  }
  if (version != 0 && version != e.snapshot.version) {
    throw ServiceError(grpc::StatusCode::FAILED_PRECONDITION,
                       "version " + std::to_string(version) + " of '" + id +
                           "' is not held; the current version is " +
                           std::to_string(e.snapshot.version),
                       error_info(v1::ErrorInfo::VERSION_NOT_HELD, id, e.snapshot.version));
  }
  return e.snapshot;
}

Registry::WriterLock Registry::lock_writer(const std::string& id) {
  std::shared_ptr<std::mutex> writer;
  {
    std::lock_guard lock(mutex_);
    writer = find(id).writer;
  }
  WriterLock out{writer, std::unique_lock<std::mutex>(*writer)};
  return out;
}

std::size_t Registry::held_bytes_locked() const {
  std::size_t total = 0;
  for (const auto& [id, e] : entries_) total += e.view.held_bytes;
  return total;
}

void Registry::reserve(std::size_t extra) const {
  make_room(extra);
  std::lock_guard lock(mutex_);
  if (held_bytes_locked() + extra > limits_.memory_budget_bytes) {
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
                                std::optional<AnalysisStats> analysis) {
  std::uint64_t version = 0;
  {
    std::lock_guard lock(mutex_);
    const auto it = entries_.find(id);
    if (it == entries_.end()) {
      throw ServiceError(grpc::StatusCode::ABORTED,
                         "hierarchy '" + id + "' was deleted while it was being changed",
                         error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id));
    }
    EntryView& e = it->second.view;
    if (e.snapshot.version != based_on) {
      throw ServiceError(grpc::StatusCode::ABORTED,
                         "hierarchy '" + id + "' changed to version " +
                             std::to_string(e.snapshot.version) + " meanwhile",
                         error_info(v1::ErrorInfo::CONCURRENT_CHANGE, id, e.snapshot.version));
    }
    e.held_bytes = input_bytes(*e.input) + model_bytes(*model);
    e.snapshot = Snapshot{std::move(model), based_on + 1};
    if (analysis) e.analysis = std::move(analysis);
    version = e.snapshot.version;
  }
  payloads_.set_current(id, version);
  changed_.notify_all();
  return version;
}

void Registry::remove(const std::string& id) {
  {
    std::lock_guard lock(mutex_);
    find(id);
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
  changed_.wait_for(lock, wait, ready);
  if (shutdown_.load()) {
    throw ServiceError(grpc::StatusCode::CANCELLED, "the server is shutting down");
  }
  const auto it = entries_.find(id);
  if (it == entries_.end()) {
    throw ServiceError(grpc::StatusCode::NOT_FOUND, "hierarchy '" + id + "' was deleted",
                       error_info(v1::ErrorInfo::HIERARCHY_NOT_FOUND, id));
  }
  if (it->second.view.snapshot.version != version) out = it->second.view.snapshot;
  return out;
}

void Registry::shutdown() {
  {
    std::lock_guard lock(mutex_);
    shutdown_.store(true);
  }
  changed_.notify_all();
}

Registry::StreamSlot Registry::acquire_stream() {
  const int running = streams_.fetch_add(1);
  StreamSlot slot(&streams_);
  if (running >= limits_.max_concurrent_streams) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server already runs its maximum of " +
                           std::to_string(limits_.max_concurrent_streams) +
                           " concurrent streams; try again later",
                       limit_info("max-streams", std::uint64_t(limits_.max_concurrent_streams)));
  }
  return slot;
}

}  // namespace mps::server
