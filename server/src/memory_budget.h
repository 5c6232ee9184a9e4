#pragma once
// The server's memory budget: every piece of work reserves its bytes before it starts, and holds
// them (RAII) until it ends.

#include <cstddef>
#include <functional>
#include <memory>
#include <string>
#include <utility>

#include "mutex.h"

namespace mps::server {

/// Reservations of bytes against one limit, made before the work they cover starts (admission)
/// and released when it ends (RAII). The only admission point is reserve(); a reservation may be
/// resized to what the work turned out to hold without a check (an estimate was corrected).
class MemoryBudget {
  struct State {
    Mutex mutex;
    std::size_t limit = 0;  ///< set at construction, then only read
    std::size_t used MPS_GUARDED_BY(mutex) = 0;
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

}  // namespace mps::server
