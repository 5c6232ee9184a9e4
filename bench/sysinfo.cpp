#include "sysinfo.h"

#include <sys/resource.h>
#include <unistd.h>

#include <array>
#include <cstdio>
#include <ctime>
#include <fstream>
#include <sstream>
#include <thread>

namespace mps::bench {
namespace {

std::string trim(std::string s) {
  const auto b = s.find_first_not_of(" \t\r\n");
  const auto e = s.find_last_not_of(" \t\r\n");
  return b == std::string::npos ? std::string() : s.substr(b, e - b + 1);
}

/// "Key:   value kB" of a /proc file, in bytes (value * 1024), 0 if absent.
std::size_t proc_kib_field(const char* path, const std::string& key) {
  std::ifstream in(path);
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind(key + ":", 0) == 0) {
      std::istringstream fields(line.substr(key.size() + 1));
      std::size_t kib = 0;
      fields >> kib;
      return kib * 1024;
    }
  }
  return 0;
}

}  // namespace

std::string run_command(const std::string& command) {
  std::string out;
  FILE* pipe = popen((command + " 2>/dev/null").c_str(), "r");
  if (pipe == nullptr) return out;
  std::array<char, 4096> buffer{};
  std::size_t n;
  while ((n = fread(buffer.data(), 1, buffer.size(), pipe)) > 0) out.append(buffer.data(), n);
  if (pclose(pipe) != 0) return {};
  while (!out.empty() && (out.back() == '\n' || out.back() == '\r')) out.pop_back();
  return out;
}

std::string cpu_model() {
  std::ifstream cpuinfo("/proc/cpuinfo");
  std::string line;
  while (std::getline(cpuinfo, line)) {
    if (line.rfind("model name", 0) == 0) return trim(line.substr(line.find(':') + 1));
  }
  return "unknown";
}

SystemInfo collect_system_info() {
  SystemInfo info;
  info.cpu_model = cpu_model();
  const long online = sysconf(_SC_NPROCESSORS_ONLN);
  info.logical_cpus = online > 0 ? static_cast<unsigned>(online) : std::thread::hardware_concurrency();
  info.memory_bytes = proc_kib_field("/proc/meminfo", "MemTotal");
  info.compiler = MPS_BENCH_COMPILER;
  info.cxx_flags = MPS_BENCH_CXX_FLAGS;
  info.build_type = MPS_BENCH_BUILD_TYPE;
  const std::string source = MPS_BENCH_SOURCE_DIR;
  info.commit = run_command("git -C '" + source + "' rev-parse HEAD");
  if (info.commit.empty()) info.commit = MPS_BENCH_CONFIGURED_COMMIT;
  // The tree is shared with other work in progress: only changes to what is measured matter.
  // (bench's own outputs, RESULTS.md and the like, are not sources.)
  std::string changes = run_command("git -C '" + source +
                                    "' status --porcelain -- core bench/CMakeLists.txt "
                                    "'bench/*.cpp' 'bench/*.h' bench/plot.gnuplot");
  for (char& c : changes) {
    if (c == '\n') c = ';';
  }
  info.local_changes = trim(changes);
  std::array<char, 64> date{};
  const std::time_t now = std::time(nullptr);
  std::tm utc{};
  gmtime_r(&now, &utc);
  std::strftime(date.data(), date.size(), "%Y-%m-%dT%H:%M:%SZ", &utc);
  info.date_utc = date.data();
  std::array<char, 256> host{};
  if (gethostname(host.data(), host.size() - 1) == 0) info.hostname = host.data();
  return info;
}

std::string load_average() {
  std::ifstream in("/proc/loadavg");
  double a = 0, b = 0, c = 0;
  if (!(in >> a >> b >> c)) return {};
  std::ostringstream out;
  out << a << ' ' << b << ' ' << c;
  return out.str();
}

std::size_t peak_rss_bytes() {
  const std::size_t hwm = proc_kib_field("/proc/self/status", "VmHWM");
  if (hwm > 0) return hwm;
  rusage usage{};
  if (getrusage(RUSAGE_SELF, &usage) != 0) return 0;
  return static_cast<std::size_t>(usage.ru_maxrss) * 1024;  // kilobytes on Linux
}

std::size_t current_rss_bytes() { return proc_kib_field("/proc/self/status", "VmRSS"); }

bool reset_peak_rss() {
  std::ofstream out("/proc/self/clear_refs");
  if (!out) return false;
  out << "5";
  out.flush();
  return static_cast<bool>(out);
}

}  // namespace mps::bench
