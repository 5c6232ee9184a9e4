#pragma once
// std::mutex with clang's thread-safety attributes (thread_annotations.h), as Abseil's Mutex has
// them: members say MPS_GUARDED_BY(mutex_), and the compiler checks that every access holds it.
// Not absl::Mutex itself: the server's condition variables are std::condition_variable, and this
// keeps their behaviour (and the library's dependencies) exactly as they were; the wrapper adds
// no code beyond std::mutex and std::unique_lock.

#include <mutex>

#include "thread_annotations.h"

namespace mps::server {

class MPS_CAPABILITY("mutex") Mutex {
 public:
  Mutex() = default;
  Mutex(const Mutex&) = delete;
  Mutex& operator=(const Mutex&) = delete;

  void lock() MPS_ACQUIRE() { mutex_.lock(); }
  void unlock() MPS_RELEASE() { mutex_.unlock(); }
  /// Tells the analysis that the caller holds this mutex (a condition variable's predicate runs
  /// under it, but the analysis sees a lambda as a function of its own). Costs nothing.
  void assert_held() const MPS_ASSERT_CAPABILITY(this) {}

 private:
  friend class MutexLock;
  std::mutex mutex_;
};

/// Holds a Mutex for its scope (std::unique_lock underneath, for condition variables).
class MPS_SCOPED_CAPABILITY MutexLock {
 public:
  explicit MutexLock(Mutex& mutex) MPS_ACQUIRE(mutex) : lock_(mutex.mutex_) {}
  ~MutexLock() MPS_RELEASE() {}
  MutexLock(const MutexLock&) = delete;
  MutexLock& operator=(const MutexLock&) = delete;

  /// Releases the mutex before the scope ends (the destructor then releases nothing).
  void unlock() MPS_RELEASE() { lock_.unlock(); }

  /// For std::condition_variable's waits, which release and retake the mutex inside; the
  /// analysis treats it as held throughout, as it is whenever the wait returns.
  std::unique_lock<std::mutex>& native() { return lock_; }

 private:
  std::unique_lock<std::mutex> lock_;
};

}  // namespace mps::server
