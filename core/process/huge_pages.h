#pragma once
// Transparent huge pages for glibc's malloc, for the executables that run analyses (mps-server,
// mps-bench): a process setting, not part of mps_core's algorithms (target mps_huge_pages).
//
// Why: a first touch of fresh memory costs a page fault per 4 KiB page, dear on virtual machines
// (bench/RESULTS.md has the figures), and an analysis touches hundreds of MiB of fresh memory as
// its levels, kd-trees and clustering rounds come and go. glibc 2.35+
// makes malloc advise the kernel to back its heaps with huge pages (madvise(MADV_HUGEPAGE), which
// works where /sys/kernel/mm/transparent_hugepage/enabled is "madvise" or "always") when the
// tunable glibc.malloc.hugetlb=1 is set; tunables are read from the environment at exec only.

namespace mps {

/// Re-executes the running program (/proc/self/exe, same argv, same pid) with
/// GLIBC_TUNABLES=...:glibc.malloc.hugetlb=1 unless it is already set to some value (so
/// GLIBC_TUNABLES=glibc.malloc.hugetlb=0 opts out), MPS_NO_HUGE_PAGES is set, or LD_PRELOAD is
/// set (valgrind, heaptrack and the like, which a re-exec would leave behind). Call it first in
/// main(), before any thread starts. Returns only when it did not re-execute (or exec failed);
/// the result says whether malloc is now known to use huge pages.
bool use_malloc_huge_pages(char** argv);

}  // namespace mps
