#include "memory_budget.h"

#include <stdexcept>
#include <string>

#include "service_error.h"

namespace mps::server {

void MemoryBudget::Reservation::grow(std::size_t extra, const std::string& what) {
  if (!state_) throw std::logic_error("MemoryBudget: growing an empty reservation");
  if (state_->make_room) state_->make_room(extra);
  MutexLock lock(state_->mutex);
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
  MutexLock lock(state_->mutex);
  state_->used = state_->used - bytes_ + bytes;
  bytes_ = bytes;
}

void MemoryBudget::Reservation::release() {
  if (!state_) return;
  {
    MutexLock lock(state_->mutex);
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
  MutexLock lock(state_->mutex);
  return state_->used;
}

}  // namespace mps::server
