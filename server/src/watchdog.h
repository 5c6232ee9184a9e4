#pragma once
// Cancels calls that hold a thread while waiting on a client that sends too slowly: a synchronous
// handler blocked in Read() has no timeout of its own, so one thread watches every registered
// call and cancels (ServerContext::TryCancel) those idle, too slow or open too long. A call is
// watched only while it waits on its client (an upload until its last chunk is in): the work the
// server does after that is not the client's to be timed.

#include <grpcpp/server_context.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <list>
#include <memory>
#include <mutex>
#include <thread>

#include "mutex.h"

namespace mps::server {

class CallWatchdog {
  using Clock = std::chrono::steady_clock;
  struct Call {
    grpc::ServerContext* context = nullptr;
    Clock::time_point start;
    std::atomic<Clock::rep> last{0};  ///< Clock ticks of the last activity
    std::atomic<std::size_t> bytes{0};  ///< received so far
    std::chrono::milliseconds idle{0};
    std::chrono::milliseconds total{0};
    std::size_t min_rate = 0;  ///< bytes a second over each window of `idle`; 0: none
    Clock::time_point window_start;  ///< the watchdog's thread alone reads and writes these two
    std::size_t window_bytes = 0;
    std::atomic<int> expired{0};  ///< 1: idle too long, 2: open too long, 3: too slow
  };

 public:
  CallWatchdog();
  ~CallWatchdog();
  CallWatchdog(const CallWatchdog&) = delete;
  CallWatchdog& operator=(const CallWatchdog&) = delete;

  /// A registered call; unregisters on destruction (before the handler returns, so the watchdog
  /// never touches a finished call's context).
  class Watch {
   public:
    Watch(CallWatchdog* owner, std::list<Call>::iterator call) : owner_(owner), call_(call) {}
    Watch(const Watch&) = delete;
    Watch& operator=(const Watch&) = delete;
    ~Watch();
    /// Records activity: a message of `bytes` arrived.
    void touch(std::size_t bytes = 0);
    /// Whether the watchdog cancelled the call, and why ("" if it did not).
    const char* expired_reason() const;

   private:
    CallWatchdog* owner_;
    std::list<Call>::iterator call_;
  };

  /// Watches `context` until the Watch ends: cancelled after `idle` without touch(), `total`
  /// after the start, or when a window of `idle` received less than `min_rate` bytes a second
  /// (0: no minimum).
  std::unique_ptr<Watch> watch(grpc::ServerContext* context, std::chrono::milliseconds idle,
                               std::chrono::milliseconds total, std::size_t min_rate = 0);

 private:
  void run() MPS_EXCLUDES(mutex_);

  Mutex mutex_;
  std::condition_variable wake_;  // waits with mutex_
  std::list<Call> calls_ MPS_GUARDED_BY(mutex_);
  bool stop_ MPS_GUARDED_BY(mutex_) = false;
  std::thread thread_;  // last: starts after the members it reads exist
};

}  // namespace mps::server
