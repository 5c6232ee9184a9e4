#include "shutdown_signals.h"

#include <pthread.h>

#include <ctime>
#include <iostream>

namespace mps::server {

sigset_t block_shutdown_signals() {
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);
  return signals;
}

int wait_for_signal(const sigset_t& signals) {
  int signal = 0;
  sigwait(&signals, &signal);
  return signal;
}

void drain(const sigset_t& signals, std::chrono::milliseconds drain) {
  const auto drain_end = std::chrono::steady_clock::now() + drain;
  for (;;) {
    const auto left = drain_end - std::chrono::steady_clock::now();
    if (left <= std::chrono::steady_clock::duration::zero()) return;
    const auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(left).count();
    const timespec wait{time_t(ns / 1'000'000'000), long(ns % 1'000'000'000)};
    if (sigtimedwait(&signals, nullptr, &wait) >= 0) {
      std::cerr << "mps-server: a second signal ends the drain\n";
      return;
    }
  }
}

}  // namespace mps::server
