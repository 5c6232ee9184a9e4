#include "registry.h"

#include <algorithm>
#include <climits>
#include <stdexcept>
#include <utility>

namespace mps::server {

void validate(const Limits& limits) {
  const auto fail = [](const std::string& why) { throw std::invalid_argument(why); };
  if (limits.max_upload_bytes == 0) fail("the upload limit must be at least 1 MiB");
  if (limits.max_upload_points < 16) fail("the upload point limit must be at least 16");
  if (limits.max_hierarchies == 0) fail("the hierarchy limit must be at least 1");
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
  // List answers every hierarchy in one message: it must fit for the most hierarchies held.
  const std::size_t list_bytes =
      limits.max_hierarchies * (kListEntryBytes + limits.max_name_bytes);
  if (limits.max_hierarchies > limits.max_message_bytes ||
      list_bytes > limits.max_message_bytes) {
    fail("List's reply for " + std::to_string(limits.max_hierarchies) +
         " hierarchies could reach " + std::to_string(list_bytes >> 10) +
         " KiB, over the message limit of " + std::to_string(limits.max_message_bytes >> 20) +
         " MiB: lower the hierarchy limit or raise the message limit");
  }
  if (limits.upload_idle_timeout.count() <= 0 || limits.upload_timeout.count() <= 0) {
    fail("upload timeouts must be positive");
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

Registry::Registry(Limits limits) : limits_(limits), budget_(limits.memory_budget_bytes) {
  // The cache holds what the budget's reservations leave; it is not itself reserved, and every
  // checked reservation evicts it first (make_room, the budget's hook), so it always gives way.
  payloads_.set_room([this] {
    const std::size_t used = budget_.used();
    return used < budget_.limit() ? budget_.limit() - used : 0;
  });
  budget_.set_make_room([this](std::size_t extra) { make_room(extra); });
}

void Registry::make_room(std::size_t extra) const {
  const std::size_t used = budget_.used();
  const std::size_t limit = budget_.limit();
  payloads_.trim(extra < limit && used < limit - extra ? limit - used - extra : 0);
}

Registry::Registry(Limits limits, Store* store) : Registry(limits) {
  store_ = store;
  if (store_ == nullptr) return;
  for (const StoredEntry& stored : store_->list()) {
    Entry entry;
    entry.view.id = stored.id;
    entry.view.name = stored.name;
    entry.view.snapshot.version = stored.version;
    entry.view.order = stored.order;
    entry.order = stored.order;
    entry.loaded = false;
    entries_.emplace(stored.id, std::move(entry));
  }
  next_id_ = store_->last_order() + 1;
}

void Registry::load(Entry& entry) const {
  if (entry.loaded) return;
  // Under the registry's lock: simple, and a first read costs one decode and one synthesis.
  std::shared_ptr<const PointSet> input;
  std::optional<StoredVersion> latest;
  try {
    input = std::make_shared<const PointSet>(store_->load_input(entry.view.id));
    latest = store_->load_latest(entry.view.id);
  } catch (const std::exception& e) {
    // A checksum, SQLite or a decoder refused what the file holds: this hierarchy is lost (and
    // stays listed, so that it can be deleted); the others are served as before.
    std::string why = e.what();
    if (why.rfind("store: ", 0) == 0) why.erase(0, 7);
    throw ServiceError(grpc::StatusCode::DATA_LOSS,
                       "hierarchy '" + entry.view.id + "' cannot be read from the store: " + why,
                       error_info(v1::ErrorInfo::SERVER_ERROR, entry.view.id));
  }
  entry.view.input = input;
  entry.input_bytes = budget_.adopt(input_bytes(*input));
  entry.view.held_bytes = entry.input_bytes.bytes();
  if (latest) {
    entry.model_bytes = budget_.adopt(model_bytes(*latest->model));
    entry.view.held_bytes += entry.model_bytes.bytes();
    entry.view.snapshot = Snapshot{std::move(latest->model), latest->version};
    // The cache's lock is never held while taking mutex_, so taking it here is safe.
    payloads_.set_current(entry.view.id, latest->version);
  }
  entry.loaded = true;
}

std::string Registry::add(std::string name, PointSet input) {
  if (name.size() > limits_.max_name_bytes) {
    throw ServiceError(grpc::StatusCode::INVALID_ARGUMENT,
                       "the name has " + std::to_string(name.size()) +
                           " bytes; the server's limit is " +
                           std::to_string(limits_.max_name_bytes),
                       name_limit_info(limits_.max_name_bytes));
  }
  const std::size_t bytes = input_bytes(input);
  std::lock_guard lock(mutex_);
  if (entries_.size() >= limits_.max_hierarchies) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server holds its maximum of " +
                           std::to_string(limits_.max_hierarchies) +
                           " hierarchies; delete one first",
                       limit_info("max-hierarchies", limits_.max_hierarchies));
  }
  MemoryBudget::Reservation held = budget_.reserve(
      bytes, "an upload of " + std::to_string(input.size()) + " points");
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
  entry.input_bytes = std::move(held);
  entry.view.order = order;
  entry.order = order;
  // Durable before it is acknowledged; a failed write leaves the registry as it was (the id is
  // spent, never reused).
  if (store_ != nullptr) store_->put_input({id, entry.view.name, order, 0}, *entry.view.input);
  entries_.emplace(id, std::move(entry));
  return id;
}

const Registry::Entry& Registry::find(const std::string& id) const {
  const auto it = entries_.find(id);
  if (it == entries_.end()) {
    throw ServiceError(grpc::StatusCode::NOT_FOUND, "no hierarchy with id '" + id + "'",
                       error_info(v1::ErrorInfo::HIERARCHY_NOT_FOUND, id));
  }
  load(it->second);
  return it->second;
}

EntryView Registry::view(const std::string& id) const {
  std::lock_guard lock(mutex_);
  return find(id).view;
}

std::vector<EntryView> Registry::list() const {
  std::lock_guard lock(mutex_);
  std::vector<const Entry*> ordered;
  for (auto& [id, e] : entries_) {
    try {
      load(e);
    } catch (const ServiceError&) {
      // Listed unreadable (no input, no levels); Info and every other call answer DATA_LOSS.
    }
    ordered.push_back(&e);
  }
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
    if (store_ != nullptr) store_->put_version(id, based_on + 1, *model, analysis.has_value());
    reservation.resize(bytes);
    it->second.model_bytes = std::move(reservation);
    e.held_bytes = input_bytes(*e.input) + bytes;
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

Registry::StreamSlot Registry::acquire_stream(bool follow) {
  const int running = streams_.fetch_add(1);
  const int following = follow ? followers_.fetch_add(1) : 0;
  StreamSlot slot(&streams_, follow ? &followers_ : nullptr);
  if (running >= limits_.max_concurrent_streams) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server already runs its maximum of " +
                           std::to_string(limits_.max_concurrent_streams) +
                           " concurrent streams; try again later",
                       limit_info("max-streams", std::uint64_t(limits_.max_concurrent_streams)));
  }
  if (follow && following >= limits_.max_follow_streams) {
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "the server already runs its maximum of " +
                           std::to_string(limits_.max_follow_streams) +
                           " following streams; try again later, or stream without follow",
                       limit_info("max-follow-streams", std::uint64_t(limits_.max_follow_streams)));
  }
  return slot;
}

}  // namespace mps::server
