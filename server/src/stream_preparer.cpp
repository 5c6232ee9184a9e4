#include "stream_preparer.h"

#include <iostream>

#include "stream.h"
#include "stream_plan.h"

namespace mps::server {
namespace {

v1::StreamLevelsRequest any_order_request(v1::TransferMode mode) {
  v1::StreamLevelsRequest request;
  request.set_mode(mode);
  request.set_any_order(true);
  return request;
}

}  // namespace

std::vector<v1::StreamLevelsRequest> prepared_stream_requests(
    const std::vector<std::string>& names) {
  std::vector<v1::StreamLevelsRequest> requests;
  for (const std::string& name : names) {
    if (name == "any-order-details") {
      requests.push_back(any_order_request(v1::TRANSFER_MODE_DETAILS));
    } else if (name == "any-order-points") {
      requests.push_back(any_order_request(v1::TRANSFER_MODE_POINTS));
    } else {
      return {};
    }
  }
  return requests;
}

StreamPreparer::StreamPreparer(Registry& registry, std::vector<v1::StreamLevelsRequest> requests)
    : registry_(registry), requests_(std::move(requests)), thread_([this] { run(); }) {
  gate_->preparer = this;
  registry_.on_install([gate = gate_](const std::string& id, std::uint64_t version) {
    std::lock_guard<std::mutex> lock(gate->mutex);
    if (gate->preparer != nullptr) gate->preparer->installed(id, version);
  });
}

StreamPreparer::~StreamPreparer() {
  {
    std::lock_guard<std::mutex> lock(gate_->mutex);
    gate_->preparer = nullptr;
  }
  {
    std::lock_guard<std::mutex> lock(mutex_);
    stopping_ = true;
  }
  changed_.notify_all();
  thread_.join();
}

void StreamPreparer::installed(const std::string& id, std::uint64_t version) {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    std::uint64_t& queued = queued_[id];
    if (version > queued) queued = version;
  }
  changed_.notify_all();
}

void StreamPreparer::wait_idle() {
  std::unique_lock<std::mutex> lock(mutex_);
  changed_.wait(lock, [&] { return stopping_ || (queued_.empty() && !busy_); });
}

std::uint64_t StreamPreparer::prepared() const {
  std::lock_guard<std::mutex> lock(mutex_);
  return prepared_;
}

bool StreamPreparer::superseded(const std::string& id, std::uint64_t version) const {
  std::lock_guard<std::mutex> lock(mutex_);
  if (stopping_) return true;
  const auto it = queued_.find(id);
  return it != queued_.end() && it->second > version;
}

void StreamPreparer::run() {
  std::unique_lock<std::mutex> lock(mutex_);
  for (;;) {
    changed_.wait(lock, [&] { return stopping_ || !queued_.empty(); });
    if (stopping_) return;
    const auto next = queued_.begin();
    const std::string id = next->first;
    const std::uint64_t version = next->second;
    queued_.erase(next);
    busy_ = true;
    lock.unlock();
    const bool done = prepare(id, version);
    lock.lock();
    busy_ = false;
    if (done) ++prepared_;
    changed_.notify_all();
  }
}

bool StreamPreparer::prepare(const std::string& id, std::uint64_t version) {
  const auto stopped = [&] { return registry_.shutting_down() || superseded(id, version); };
  const Emit nowhere = [](const v1::StreamLevelsResponse&) { return true; };
  try {
    // Only the current version is cached (PayloadCache::set_current): an older one is not worth
    // preparing.
    const Snapshot snapshot = registry_.snapshot(id);
    if (snapshot.version != version || !snapshot.model) return false;
    for (v1::StreamLevelsRequest request : requests_) {
      const MemoryBudget& budget = registry_.budget();
      if (budget.used() > budget.limit() / 2) return false;
      request.set_id(id);
      const StreamPlan plan =
          plan_stream(*snapshot.model, request, registry_.limits().max_message_bytes);
      MemoryBudget::Reservation held = registry_.budget().reserve(
          stream_base_bytes(plan), "a prepared stream of '" + id + "'");
      if (!stream_version(id, snapshot, plan, nowhere, stopped, &registry_.payloads(), nullptr,
                          &held)) {
        return false;
      }
    }
    return true;
  } catch (const ServiceError&) {
    // Deleted, over the budget, or replaced meanwhile: its viewers encode on demand.
    return false;
  } catch (const std::exception& e) {
    std::cerr << "mps-server: preparing streams of '" << id << "' version " << version
              << " failed: " << e.what() << "\n";
    return false;
  }
}

}  // namespace mps::server
