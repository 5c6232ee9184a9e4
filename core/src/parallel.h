#pragma once
// Thread-count control for OpenMP regions. Internal to mps_core.

#include <omp.h>

namespace mps::detail {

/// Sets the OpenMP thread count for the lifetime of the object (0 = leave the default: all
/// cores) and restores the previous value afterwards.
class ScopedThreads {
 public:
  explicit ScopedThreads(int threads) : previous_(omp_get_max_threads()) {
    if (threads > 0) omp_set_num_threads(threads);
  }
  ~ScopedThreads() { omp_set_num_threads(previous_); }
  ScopedThreads(const ScopedThreads&) = delete;
  ScopedThreads& operator=(const ScopedThreads&) = delete;

 private:
  int previous_;
};

}  // namespace mps::detail
