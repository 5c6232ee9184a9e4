// mps-load for 3 seconds with 4 clients against the mps-server it starts (issue 17 §3): every
// kind of call is made and answered, the only errors are the documented RESOURCE_EXHAUSTED, the
// figures are consistent, and the server's peak RSS stays within its memory budget.

#include <gtest/gtest.h>

#include <string>

#include "harness.h"

namespace mps::test {
namespace {

TEST(LoadSmoke, FourClientsForThreeSecondsMeetTheBar) {
  const auto dir = scratch_dir("load-smoke");
  const std::string json = (dir / "load.json").string();
  Child load({MPS_LOAD_BIN, "--clients", "4", "--seconds", "3", "--pool", "2", "--points", "2500",
              "--memory-budget-mb", "512", "--server-bin", MPS_SERVER_BIN, "--json", json},
             (dir / "load.out").string(), (dir / "load.err").string());
  ASSERT_EQ(load.wait(), 0) << load.err();
  const JsonValue r = JsonValue::parse(slurp(json));
  std::cerr << load.out().substr(load.out().find('\n') + 1);

  EXPECT_EQ(r["unexpected_errors"].integer(), 0) << slurp(json);
  for (const auto& [code, count] : r["errors"].obj()) {
    EXPECT_EQ(code, "RESOURCE_EXHAUSTED") << count.integer() << " " << slurp(json);
  }
  long long calls = 0;
  for (const char* rpc : {"Upload", "Analyze", "StreamLevels", "ExportLevel", "GetInfo", "Edit",
                          "Delete"}) {
    SCOPED_TRACE(rpc);
    const JsonValue& s = r["rpcs"][rpc];
    EXPECT_GT(s["ok"].integer(), 0);
    EXPECT_LE(s["ok"].integer(), s["calls"].integer());
    EXPECT_LE(s["p50_ms"].num(), s["p95_ms"].num());
    EXPECT_LE(s["p95_ms"].num(), s["p99_ms"].num());
    EXPECT_LE(s["p99_ms"].num(), s["max_ms"].num());
    EXPECT_GT(s["p50_ms"].num(), 0);
    calls += s["calls"].integer();
  }
  // Every upload is followed by its analysis and its delete.
  EXPECT_EQ(r["rpcs"]["Upload"]["ok"].integer(), r["rpcs"]["Analyze"]["calls"].integer());
  EXPECT_EQ(r["rpcs"]["Upload"]["ok"].integer(), r["rpcs"]["Delete"]["calls"].integer());
  EXPECT_EQ(r["calls"].integer(), calls);
  EXPECT_GE(r["seconds"].num(), 3.0);
  EXPECT_GT(r["peak_rss_mb"].num(), 1.0);
#ifndef __SANITIZE_ADDRESS__  // ASan's shadow memory and quarantine are outside any budget
  EXPECT_LE(r["peak_rss_mb"].num(), 512.0);
  EXPECT_TRUE(r["bar_met"].boolean());
#endif
  EXPECT_EQ(r["server"]["exit_status"].integer(), 0);  // a clean SIGTERM shutdown
}

}  // namespace
}  // namespace mps::test
