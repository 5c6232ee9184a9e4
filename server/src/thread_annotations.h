#pragma once
// Clang's thread-safety attributes, so that the compiler checks which mutex guards what: a member
// marked MPS_GUARDED_BY(mutex_) read or written without mutex_ held, or a function marked
// MPS_REQUIRES(mutex_) called without it, is an error under -Wthread-safety (cmake
// -DMPS_THREAD_SAFETY=ON with clang; scripts/test.sh builds mps_server_lib that way). With GCC,
// which has no such analysis, they expand to nothing. The names follow Abseil's
// (absl/base/thread_annotations.h) with MPS_ for ABSL_ (the unprefixed ones
// are taken by absl/base/internal/thread_annotations.h, which gRPC's headers include).
//
// The analysis follows only the locks it sees taken in a function: a lambda starts with none
// held, so one that runs under a lock its caller holds (a condition variable's predicate) says so
// with Mutex::assert_held().

#if defined(__clang__)
#define MPS_THREAD_ANNOTATION(x) __attribute__((x))
#else
#define MPS_THREAD_ANNOTATION(x)
#endif

/// A type that is a lock (Mutex).
#define MPS_CAPABILITY(x) MPS_THREAD_ANNOTATION(capability(x))
/// A type whose objects hold a lock for their lifetime (MutexLock).
#define MPS_SCOPED_CAPABILITY MPS_THREAD_ANNOTATION(scoped_lockable)
/// A member read and written only with `x` held.
#define MPS_GUARDED_BY(x) MPS_THREAD_ANNOTATION(guarded_by(x))
/// A pointer member whose pointee is read and written only with `x` held.
#define MPS_PT_GUARDED_BY(x) MPS_THREAD_ANNOTATION(pt_guarded_by(x))
/// A function its caller calls with these held.
#define MPS_REQUIRES(...) MPS_THREAD_ANNOTATION(requires_capability(__VA_ARGS__))
/// A function its caller calls without these held (it takes them itself).
#define MPS_EXCLUDES(...) MPS_THREAD_ANNOTATION(locks_excluded(__VA_ARGS__))
/// A function that returns with these held (or, without arguments, `this`).
#define MPS_ACQUIRE(...) MPS_THREAD_ANNOTATION(acquire_capability(__VA_ARGS__))
/// A function that returns with these released (or, without arguments, `this`).
#define MPS_RELEASE(...) MPS_THREAD_ANNOTATION(release_capability(__VA_ARGS__))
/// A function that tells the analysis these are held (checked at run time, or known).
#define MPS_ASSERT_CAPABILITY(x) MPS_THREAD_ANNOTATION(assert_capability(x))
/// A function that returns a reference to the lock `x`.
#define MPS_RETURN_CAPABILITY(x) MPS_THREAD_ANNOTATION(lock_returned(x))
/// A function the analysis does not check (say why where it is used).
#define MPS_NO_THREAD_SAFETY_ANALYSIS MPS_THREAD_ANNOTATION(no_thread_safety_analysis)
