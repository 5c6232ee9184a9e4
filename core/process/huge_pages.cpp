#include "huge_pages.h"

#include <unistd.h>

#include <cstdlib>
#include <cstring>
#include <string>

namespace mps {

bool use_malloc_huge_pages(char** argv) {
  constexpr const char* kTunable = "glibc.malloc.hugetlb";
  const char* tunables = std::getenv("GLIBC_TUNABLES");
  if (tunables != nullptr && std::strstr(tunables, kTunable) != nullptr) {
    return std::strstr(tunables, "glibc.malloc.hugetlb=0") == nullptr;
  }
  if (std::getenv("MPS_NO_HUGE_PAGES") != nullptr || std::getenv("LD_PRELOAD") != nullptr ||
      argv == nullptr || argv[0] == nullptr) {
    return false;
  }
  const std::string before = tunables != nullptr ? tunables : "";
  const std::string value = (before.empty() ? "" : before + ":") + kTunable + "=1";
  if (setenv("GLIBC_TUNABLES", value.c_str(), 1) != 0) return false;
  execv("/proc/self/exe", argv);
  // exec failed (no /proc, say): carry on with 4 KiB pages, as before, and keep children from
  // trying again.
  if (tunables != nullptr) {
    setenv("GLIBC_TUNABLES", before.c_str(), 1);
  } else {
    unsetenv("GLIBC_TUNABLES");
  }
  setenv("MPS_NO_HUGE_PAGES", "1", 1);
  return false;
}

}  // namespace mps
