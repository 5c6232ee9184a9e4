#pragma once
// mps-server's shutdown signals: SIGTERM and SIGINT, blocked in every thread (gRPC's included) so
// that one thread waits for them, and the drain, which a second signal ends early.

#include <signal.h>

#include <chrono>

namespace mps::server {

/// Blocks SIGINT and SIGTERM in the calling thread and every thread it starts from now on (call it
/// before any other thread exists): the set to wait for.
sigset_t block_shutdown_signals();

/// Waits for one of `signals`: which.
int wait_for_signal(const sigset_t& signals);

/// Waits `drain` (nothing for zero or less), ended early by a second of `signals` (an operator
/// who will not wait, a test), which it says on stderr.
void drain(const sigset_t& signals, std::chrono::milliseconds drain);

}  // namespace mps::server
