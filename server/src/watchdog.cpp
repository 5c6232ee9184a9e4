#include "watchdog.h"

namespace mps::server {

CallWatchdog::CallWatchdog() : thread_([this] { run(); }) {}

CallWatchdog::~CallWatchdog() {
  {
    MutexLock lock(mutex_);
    stop_ = true;
  }
  wake_.notify_all();
  thread_.join();
}

std::unique_ptr<CallWatchdog::Watch> CallWatchdog::watch(grpc::ServerContext* context,
                                                         std::chrono::milliseconds idle,
                                                         std::chrono::milliseconds total,
                                                         std::size_t min_rate) {
  MutexLock lock(mutex_);
  calls_.emplace_back();
  Call& call = calls_.back();
  call.context = context;
  call.start = Clock::now();
  call.last.store(call.start.time_since_epoch().count());
  call.idle = idle;
  call.total = total;
  call.min_rate = min_rate;
  call.window_start = call.start;
  return std::make_unique<Watch>(this, std::prev(calls_.end()));
}

CallWatchdog::Watch::~Watch() {
  MutexLock lock(owner_->mutex_);
  owner_->calls_.erase(call_);
}

void CallWatchdog::Watch::touch(std::size_t bytes) {
  call_->last.store(Clock::now().time_since_epoch().count(), std::memory_order_relaxed);
  call_->bytes.fetch_add(bytes, std::memory_order_relaxed);
}

const char* CallWatchdog::Watch::expired_reason() const {
  switch (call_->expired.load()) {
    case 1: return "nothing arrived for too long";
    case 2: return "it took too long";
    case 3: return "it arrived more slowly than the minimum rate";
    default: return "";
  }
}

void CallWatchdog::run() {
  MutexLock lock(mutex_);
  while (!stop_) {
    // A tenth of a second: timeouts are seconds, so they are kept to within 100 ms.
    wake_.wait_for(lock.native(), std::chrono::milliseconds(100));
    const auto now = Clock::now();
    for (Call& call : calls_) {
      if (call.expired.load() != 0) continue;
      const Clock::time_point last{Clock::duration(call.last.load(std::memory_order_relaxed))};
      int why = now - last > call.idle ? 1 : now - call.start > call.total ? 2 : 0;
      if (why == 0 && call.min_rate > 0 && now - call.window_start >= call.idle) {
        // The rate over the window of `idle` that just ended (the first ends `idle` after the
        // start, the grace of a call that sets up).
        const std::size_t bytes = call.bytes.load(std::memory_order_relaxed);
        const double seconds = std::chrono::duration<double>(now - call.window_start).count();
        if (double(bytes - call.window_bytes) < double(call.min_rate) * seconds) why = 3;
        call.window_start = now;
        call.window_bytes = bytes;
      }
      if (why != 0) {
        call.expired.store(why);
        call.context->TryCancel();
      }
    }
  }
}

}  // namespace mps::server
