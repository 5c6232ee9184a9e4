// mps::use_malloc_huge_pages: the re-exec with glibc.malloc.hugetlb=1 and the ways to stay out.
// This binary is its own subject: run with --probe it calls the function and prints what it saw.
#include <gtest/gtest.h>
#include <unistd.h>

#include <array>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

#include "huge_pages.h"

namespace {

std::string self_path;

/// stdout of `env -u GLIBC_TUNABLES -u MPS_NO_HUGE_PAGES -u LD_PRELOAD <extra env> self --probe`.
std::string probe(const std::string& env) {
  const std::string command = "env -u GLIBC_TUNABLES -u MPS_NO_HUGE_PAGES -u LD_PRELOAD " + env +
                              " '" + self_path + "' --probe";
  FILE* pipe = popen(command.c_str(), "r");
  if (pipe == nullptr) return "popen failed";
  std::string out;
  std::array<char, 256> buffer{};
  while (std::fgets(buffer.data(), int(buffer.size()), pipe) != nullptr) out += buffer.data();
  pclose(pipe);
  return out;
}

TEST(HugePages, ReExecutesOnceWithTheTunable) {
  EXPECT_EQ(probe(""), "on GLIBC_TUNABLES=glibc.malloc.hugetlb=1\n");
}

TEST(HugePages, KeepsOtherTunables) {
  EXPECT_EQ(probe("GLIBC_TUNABLES=glibc.malloc.arena_max=2"),
            "on GLIBC_TUNABLES=glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1\n");
}

TEST(HugePages, StaysOutWhenAskedOrUnderAPreload) {
  EXPECT_EQ(probe("GLIBC_TUNABLES=glibc.malloc.hugetlb=0"),
            "off GLIBC_TUNABLES=glibc.malloc.hugetlb=0\n");
  EXPECT_EQ(probe("MPS_NO_HUGE_PAGES=1"), "off GLIBC_TUNABLES=(unset)\n");
  // A preload that exists but does nothing visible: the C library itself (ahead of the ASan
  // runtime in a sanitized build, which ASan accepts when told not to check).
  EXPECT_EQ(probe("ASAN_OPTIONS=verify_asan_link_order=0 LD_PRELOAD=libc.so.6"),
            "off GLIBC_TUNABLES=(unset)\n");
}

}  // namespace

int main(int argc, char** argv) {
  if (argc == 2 && std::strcmp(argv[1], "--probe") == 0) {
    const bool on = mps::use_malloc_huge_pages(argv);
    const char* tunables = std::getenv("GLIBC_TUNABLES");
    std::printf("%s GLIBC_TUNABLES=%s\n", on ? "on" : "off", tunables ? tunables : "(unset)");
    return 0;
  }
  char resolved[4096];
  const ssize_t length = readlink("/proc/self/exe", resolved, sizeof(resolved) - 1);
  self_path = length > 0 ? std::string(resolved, std::size_t(length)) : argv[0];
  testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
