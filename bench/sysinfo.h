#pragma once
// What a results file must name to be comparable: the machine, the build, the commit, the date,
// and how busy the machine was. Plus the process's peak memory.

#include <cstddef>
#include <string>

namespace mps::bench {

struct SystemInfo {
  std::string cpu_model;         ///< /proc/cpuinfo "model name"
  unsigned logical_cpus = 0;     ///< online CPUs (as nproc)
  std::size_t memory_bytes = 0;  ///< MemTotal
  std::string compiler;          ///< CMAKE_CXX_COMPILER_ID and _VERSION
  std::string cxx_flags;         ///< CMAKE_CXX_FLAGS plus the build type's flags
  std::string build_type;
  std::string commit;            ///< git rev-parse HEAD at run time, else at configure time
  /// Sources under core/ or bench/ with uncommitted changes at run time (empty: clean).
  std::string local_changes;
  std::string date_utc;          ///< ISO 8601
  std::string hostname;
};

SystemInfo collect_system_info();

/// The "model name" of /proc/cpuinfo's first CPU, "unknown" where it has none (the benchmarks and
/// mps-load name the machine by it).
std::string cpu_model();

/// 1-, 5- and 15-minute load averages from /proc/loadavg ("" if unreadable).
std::string load_average();

/// Peak resident set (VmHWM) of this process in bytes, 0 if unknown.
std::size_t peak_rss_bytes();
/// Current resident set (VmRSS) in bytes, 0 if unknown.
std::size_t current_rss_bytes();
/// Resets VmHWM to the current RSS (Linux >= 4.0, /proc/self/clear_refs); false if refused.
bool reset_peak_rss();

/// Output of a shell command (trailing newline stripped), "" on failure.
std::string run_command(const std::string& command);

}  // namespace mps::bench
