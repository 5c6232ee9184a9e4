// Scale-out (issue 18): three mps-server replicas sharing a PostgreSQL store behind nginx, on
// loopback (scripts/cluster.sh). One cluster serves the whole suite (initdb alone takes seconds):
// the e2e path through nginx, racing edits on two replicas, a follower on one replica seeing an
// edit made on another (and how soon), kill -9 of the replica serving a stream, a replica dying
// mid-analysis, a restart of everything; and the registry's version history on PostgreSQL, the
// same suite the SQLite store passes.
//
// Without the binaries (Debian postgresql, nginx-light) every test skips, saying so; with
// MPS_REQUIRE_CLUSTER=1 (CI) a missing binary is a failure.
#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <csignal>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <map>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "harness.h"
#include "logic.h"
#include "registry.h"
#include "shapes.h"
#include "store.h"
#include "points_change_suite.h"
#include "upload_store_suite.h"
#include "versions_suite.h"

namespace mps::server {
namespace {

using namespace std::chrono_literals;

bool cluster_required() {
  const char* v = std::getenv("MPS_REQUIRE_CLUSTER");
  return v != nullptr && std::string(v) == "1";
}

/// Waits up to `timeout` for `ready`, polling every 10 ms.
template <typename Ready>
bool wait_until(Ready&& ready, std::chrono::milliseconds timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < end) {
    if (ready()) return true;
    std::this_thread::sleep_for(10ms);
  }
  return ready();
}

/// scripts/cluster.sh driven from a test.
class Cluster {
 public:
  explicit Cluster(fs::path dir) : dir_(std::move(dir)) {
    const test::Result r = script({"up", "--dir", dir_.string(), "--server-bin", MPS_SERVER_BIN});
    if (r.code == 3) {
      missing_ = r.err;
      return;
    }
    if (r.code != 0) throw std::runtime_error("cluster.sh up failed: " + r.err);
    std::istringstream env(test::slurp((dir_ / "cluster.env").string()));
    for (std::string line; std::getline(env, line);) {
      const auto eq = line.find('=');
      if (eq != std::string::npos) env_[line.substr(0, eq)] = line.substr(eq + 1);
    }
    for (int i = 1; env_.count("replica" + std::to_string(i)) > 0; ++i) {
      replicas_.push_back(env_["replica" + std::to_string(i)]);
    }
    up_ = true;
  }
  ~Cluster() {
    if (up_) script({"down", dir_.string()});
  }

  bool up() const { return up_; }
  const std::string& missing() const { return missing_; }
  std::string front() const { return env_.at("front"); }
  std::string store() const { return env_.at("store"); }
  /// Replica i, 1-based, as HOST:PORT.
  const std::string& replica(int i) const { return replicas_.at(std::size_t(i - 1)); }
  const fs::path& dir() const { return dir_; }

  /// Runs scripts/cluster.sh with `args`; `environment` (NAME=VALUE) is added to its own.
  test::Result script(const std::vector<std::string>& args,
                      const std::vector<std::string>& environment = {}) {
    std::vector<std::string> argv = {"/usr/bin/env"};
    argv.insert(argv.end(), environment.begin(), environment.end());
    argv.insert(argv.end(), {"/bin/bash", MPS_CLUSTER_SCRIPT});
    argv.insert(argv.end(), args.begin(), args.end());
    const std::string stem = (dir_.parent_path() / ("cluster-sh-" + std::to_string(calls_++)))
                                 .string();
    test::Child child(argv, stem + ".out", stem + ".err");
    test::Result r;
    r.code = child.wait();
    r.out = child.out();
    r.err = child.err();
    return r;
  }
  void kill_replica(int i) { ASSERT_EQ(script({"kill-replica", std::to_string(i), dir_}).code, 0); }
  /// Starts replica i again; `fault_points` arms server/src/fault_points.h's points in it alone.
  void start_replica(int i, const std::string& fault_points = "") {
    std::vector<std::string> environment;
    if (!fault_points.empty()) environment.push_back("MPS_FAULT_POINTS=" + fault_points);
    const test::Result r = script({"start-replica", std::to_string(i), dir_}, environment);
    ASSERT_EQ(r.code, 0) << r.err;
  }
  pid_t replica_pid(int i) const {
    return pid_t(std::stol(test::slurp((dir_ / ("replica" + std::to_string(i) + ".pid")).string())));
  }
  std::string replica_err(int i) const {
    return test::slurp((dir_ / ("replica" + std::to_string(i) + ".err")).string());
  }

  /// The replica (1-based) nginx sent the last finished call naming `id` to; 0 if none.
  int serving(const std::string& id) const {
    const std::vector<std::string> all = upstreams(id);
    for (std::size_t i = 0; !all.empty() && i < replicas_.size(); ++i) {
      if (all.back() == replicas_[i]) return int(i + 1);
    }
    return 0;
  }
  /// The upstream that answered each finished call naming `id`, in order (nginx logs every
  /// upstream it tried, "A, B": the last one answered).
  std::vector<std::string> upstreams(const std::string& id) const {
    std::istringstream log(test::slurp((dir_ / "nginx" / "access.log").string()));
    std::vector<std::string> out;
    for (std::string line; std::getline(log, line);) {
      if (line.find(" hierarchy=" + id + " ") == std::string::npos) continue;
      const auto from = line.find("upstream=") + 9;
      std::string tried = line.substr(from, line.find(" status=", from) - from);
      const auto comma = tried.rfind(", ");
      out.push_back(comma == std::string::npos ? tried : tried.substr(comma + 2));
    }
    return out;
  }

  /// One value from the store's database (psql -At).
  std::string sql(const std::string& query) {
    test::Child child({"/usr/lib/postgresql/15/bin/psql", "-At", "-h", "127.0.0.1", "-p",
                       env_.at("pg_port"), "-U", "mps", "-d", "mps", "-c", query},
                      (dir_.parent_path() / "psql.out").string(),
                      (dir_.parent_path() / "psql.err").string());
    child.wait();
    std::string out = child.out();
    while (!out.empty() && out.back() == '\n') out.pop_back();
    return out;
  }

 private:
  fs::path dir_;
  bool up_ = false;
  std::string missing_;
  std::map<std::string, std::string> env_;
  std::vector<std::string> replicas_;
  int calls_ = 0;
};

Cluster* g_cluster = nullptr;

class ClusterEnvironment : public ::testing::Environment {
 public:
  void SetUp() override {
    root_ = test::scratch_dir("cluster");
    fs::create_directories(root_ / "c");
    const auto start = std::chrono::steady_clock::now();
    g_cluster = new Cluster(root_ / "c");
    if (!g_cluster->up()) {
      if (cluster_required()) {
        // Every test fails rather than skips (the PostgreSQL ones when they ask for the URL).
        postgres_store_url = []() -> std::string {
          throw std::runtime_error("MPS_REQUIRE_CLUSTER=1, but: " + g_cluster->missing());
        };
        stored_upload_postgres_url = postgres_store_url;
        points_change_postgres_url = postgres_store_url;
      }
      return;
    }
    std::cerr << "cluster up in "
              << std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count()
              << " s: front " << g_cluster->front() << ", store " << g_cluster->store() << "\n";
    postgres_store_url = [] { return g_cluster->store(); };
    stored_upload_postgres_url = [] { return g_cluster->store(); };
    points_change_postgres_url = [] { return g_cluster->store(); };
  }
  void TearDown() override {
    delete g_cluster;
    g_cluster = nullptr;
    fs::remove_all(root_);
  }

 private:
  fs::path root_;
};

// Skips the test without a cluster, or fails it with MPS_REQUIRE_CLUSTER=1.
#define NEED_CLUSTER()                                                                   \
  do {                                                                                   \
    if (g_cluster == nullptr || !g_cluster->up()) {                                      \
      const std::string why =                                                            \
          g_cluster ? g_cluster->missing() : std::string("the cluster did not start");   \
      if (cluster_required()) FAIL() << "MPS_REQUIRE_CLUSTER=1, but: " << why;           \
      GTEST_SKIP() << "no cluster: " << why << " (MPS_REQUIRE_CLUSTER=1 fails instead)"; \
    }                                                                                    \
  } while (0)

class ClusterTest : public ::testing::Test {
 protected:
  void SetUp() override {
    NEED_CLUSTER();
    dir_ = g_cluster->dir().parent_path() /
           ::testing::UnitTest::GetInstance()->current_test_info()->name();
    fs::remove_all(dir_);  // a repeated test (--gtest_repeat) starts afresh
    fs::create_directories(dir_);
  }
  /// A client of nginx (0) or of replica i directly.
  test::Client client(int replica = 0) {
    // Appended, not "r" + std::to_string(...): GCC 12 warns about that form (bug 105329).
    std::string tag = "r";
    tag += std::to_string(replica) + "-" + std::to_string(clients_++);
    return test::Client(replica == 0 ? g_cluster->front() : g_cluster->replica(replica), dir_,
                        tag);
  }
  std::string file(const std::string& name) const { return (dir_ / name).string(); }
  /// A built-in model of about `points` points, uploaded and analysed into `levels` through
  /// nginx; returns its id.
  std::string analysed_model(int points, int levels, const std::string& shape = "blob") {
    test::Client c = client();
    const std::string ply = file(shape + std::to_string(points) + ".ply");
    if (!fs::exists(ply)) {
      c.ok({"generate", "--shape", shape, "--points", std::to_string(points), "--out", ply});
    }
    const std::string id = c.ok({"upload", ply})["id"].str();
    c.ok({"analyze", id, "--levels", std::to_string(levels), "--min-points", "50"});
    return id;
  }

  fs::path dir_;
  int clients_ = 0;
};

// --- the e2e path through nginx --------------------------------------------------------------

TEST_F(ClusterTest, TheWholePathThroughNginxAndAnyReplicaServesAnyHierarchy) {
  test::Client front = client();
  const std::string id = analysed_model(6000, 3);
  // Every replica serves it, bit for bit the same, whichever analysed it.
  front.ok({"fetch", id, "--out", file("front.drc"), "--lossless"});
  for (int r = 1; r <= 3; ++r) {
    std::string name = "r";  // appended: GCC 12 warns about "r" + std::to_string (bug 105329)
    name += std::to_string(r) + ".drc";
    client(r).ok({"fetch", id, "--out", file(name), "--lossless"});
    EXPECT_TRUE(test::slurp(file("front.drc")) == test::slurp(file(name))) << "replica " << r;
  }
  const test::JsonValue stream = front.ok({"stream", id, "--out", file("levels")});
  EXPECT_EQ(stream["levels"].size(), 3u);
  // An edit through nginx is what every replica then reads (none keeps a stale copy).
  EXPECT_EQ(front.ok({"deform", id, "--level", "0", "--transform", "1,0,0,0.1,0,1,0,0,0,0,1,0"})
                ["version"].integer(),
            2);
  EXPECT_EQ(front.ok({"scale", id, "--factors", "1,1.5"})["version"].integer(), 3);
  EXPECT_EQ(front.ok({"revert", id, "--to-version", "2"})["version"].integer(), 4);
  for (int r = 1; r <= 3; ++r) {
    const test::JsonValue info = client(r).ok({"info", id});
    EXPECT_EQ(info["version"].integer(), 4) << "replica " << r;
    EXPECT_EQ(info["oldest_version"].integer(), 1) << "replica " << r;
  }
  client(1).ok({"fetch", id, "--version", "2", "--out", file("v2.drc"), "--lossless"});
  client(3).ok({"fetch", id, "--out", file("v4.drc"), "--lossless"});
  EXPECT_TRUE(test::slurp(file("v2.drc")) == test::slurp(file("v4.drc")));
  front.ok({"export", id, "--version", "1", "--out", file("v1.ply")});
  // List reads the store: every replica lists it.
  for (int r = 1; r <= 3; ++r) {
    const test::JsonValue list = client(r).ok({"list"});
    bool listed = false;
    for (const auto& h : list["hierarchies"].arr()) listed |= h["id"].str() == id;
    EXPECT_TRUE(listed) << "replica " << r;
  }
  // The calls naming the hierarchy all went to one replica (its copy stays warm).
  const std::vector<std::string> upstreams = g_cluster->upstreams(id);
  ASSERT_FALSE(upstreams.empty());
  EXPECT_EQ(std::set<std::string>(upstreams.begin(), upstreams.end()).size(), 1u)
      << "the mps-hierarchy header routes one hierarchy to one replica";
  // A deletion through nginx is seen everywhere.
  front.ok({"delete", id});
  for (int r = 1; r <= 3; ++r) {
    const test::Result gone = client(r).run({"info", id});
    EXPECT_NE(gone.err.find("NOT_FOUND"), std::string::npos) << "replica " << r << ": " << gone.err;
    const test::JsonValue list = client(r).ok({"list"});
    for (const auto& h : list["hierarchies"].arr()) EXPECT_NE(h["id"].str(), id);
  }
}

// The Python client names the hierarchy too: nginx logs the header on each of its calls.
TEST_F(ClusterTest, ThePythonClientSendsTheRoutingHeader) {
  const fs::path package = fs::path(MPS_PYTHON_PACKAGE) / "mps_client" / "_pb" / "mps_pb2.py";
  if (std::string(MPS_PYTHON3).empty() || !fs::exists(package)) {
    GTEST_SKIP() << "the Python package is not built (cmake --build build --target mps_python)";
  }
  const std::string id = analysed_model(3000, 3);
  const std::size_t before = g_cluster->upstreams(id).size();
  const std::string script =
      "from mps_client import Client\n"
      "c = Client('" + g_cluster->front() + "')\n"
      "assert c.info('" + id + "').version == 1\n"
      "assert len(list(c.stream_levels('" + id + "'))) == 3\n"
      "assert c.scale_bands('" + id + "', [1, 1.25]).version == 2\n";
  std::ofstream(file("routing.py")) << script;
  test::Child python({"/usr/bin/env", "PYTHONPATH=" + std::string(MPS_PYTHON_PACKAGE),
                      MPS_PYTHON3, file("routing.py")},
                     file("python.out"), file("python.err"));
  ASSERT_EQ(python.wait(), 0) << python.err();
  EXPECT_EQ(g_cluster->upstreams(id).size(), before + 3);
}

// --- racing edits --------------------------------------------------------------------------

TEST_F(ClusterTest, RacingEditsOnTwoReplicasMakeExactlyOneVersion) {
  const std::string id = analysed_model(3000, 3);
  test::Client a = client(1), b = client(2);
  for (int round = 1; round <= 3; ++round) {
    const std::string expect = std::to_string(round);
    const std::string dx = "0." + std::to_string(round);
    auto first = a.start({"deform", id, "--level", "0", "--transform",
                          "1,0,0," + dx + ",0,1,0,0,0,0,1,0", "--expect-version", expect});
    auto second = b.start({"deform", id, "--level", "0", "--transform",
                           "1,0,0,-" + dx + ",0,1,0,0,0,0,1,0", "--expect-version", expect});
    const int ca = first->wait(), cb = second->wait();
    EXPECT_EQ((ca == 0) + (cb == 0), 1) << "round " << round << ": exactly one edit wins\n"
                                        << first->err() << second->err();
    const std::string loser = ca == 0 ? second->err() : first->err();
    EXPECT_NE(loser.find("ABORTED"), std::string::npos) << loser;
    const std::string winner = ca == 0 ? first->out() : second->out();
    EXPECT_EQ(test::JsonValue::parse(winner)["version"].integer(), round + 1);
  }
  EXPECT_EQ(client(3).ok({"info", id})["version"].integer(), 4);
  // Uploads on every replica at once get distinct ids from the store's sequence.
  std::vector<std::unique_ptr<test::Child>> uploads;
  std::vector<test::Client> clients = {client(1), client(2), client(3)};
  for (int i = 0; i < 6; ++i) {
    uploads.push_back(clients[std::size_t(i % 3)].start({"upload", file("blob3000.ply")}));
  }
  std::set<std::string> ids;
  for (auto& u : uploads) {
    ASSERT_EQ(u->wait(), 0) << u->err();
    ids.insert(test::JsonValue::parse(u->out())["id"].str());
  }
  EXPECT_EQ(ids.size(), 6u);
  for (const std::string& i : ids) client().ok({"delete", i});
}

// The compare-and-set itself, without timing luck: two registries on two connections to the
// store (two replicas) compute an edit on the same version; the second to commit is ABORTED
// (CONCURRENT_CHANGE, naming the version that won) and then reads that version.
TEST_F(ClusterTest, TheSecondCommitOnOneVersionIsAbortedAndSeesTheFirst) {
  auto store_a = open_store(g_cluster->store());
  auto store_b = open_store(g_cluster->store());
  Limits limits;
  Registry a(limits, store_a.get()), b(limits, store_b.get());
  const PointSet input = test::height_field(30, 0.1);
  v1::AnalysisOptions options;
  options.set_levels(2);
  options.set_min_level_points(100);
  const AnalysisOutcome analysed = run_analysis(input, options);
  const std::string id = a.add("race", input);
  ASSERT_EQ(a.install(id, 0, analysed.model, analysed.stats), 1u);
  const Snapshot seen_a = a.snapshot(id), seen_b = b.snapshot(id);
  ASSERT_EQ(seen_b.version, 1u);
  const auto edit_a = apply_edit(*seen_a.model, test::translation_of_level0(0.1)).model;
  const auto edit_b = apply_edit(*seen_b.model, test::translation_of_level0(-0.1)).model;
  EXPECT_EQ(a.install(id, 1, edit_a), 2u);
  try {
    b.install(id, 1, edit_b);
    ADD_FAILURE() << "the second commit on version 1 was accepted";
  } catch (const ServiceError& e) {
    EXPECT_EQ(e.code(), grpc::StatusCode::ABORTED);
    EXPECT_EQ(e.info().reason(), v1::ErrorInfo::CONCURRENT_CHANGE);
    EXPECT_EQ(e.info().current_version(), 2u);
  }
  EXPECT_EQ(b.view(id).snapshot.version, 2u);
  EXPECT_TRUE(same_levels(*b.snapshot(id).model, *edit_a));
  // A deletion on one is seen by the other, and a change there is refused.
  a.remove(id);
  EXPECT_EQ(code_of([&] { b.view(id); }), grpc::StatusCode::NOT_FOUND);
  EXPECT_EQ(code_of([&] { b.install(id, 2, edit_b); }), grpc::StatusCode::ABORTED);
}

// --- followers across replicas ---------------------------------------------------------------

TEST_F(ClusterTest, AFollowerOnOneReplicaSeesEditsMadeOnAnother) {
  const std::string id = analysed_model(3000, 3);
  constexpr int kEdits = 5;
  const fs::path out = dir_ / "follow";
  auto follower = client(2).start({"stream", id, "--follow", "--versions",
                                   std::to_string(kEdits + 1), "--out", out.string()});
  const auto level_file = [&](int version, int level) {
    std::string name = "v";
    name += std::to_string(version) + "_level_" + std::to_string(level) + ".ply";
    return out / name;
  };
  ASSERT_TRUE(wait_until([&] { return fs::exists(level_file(1, 2)); }, 60s)) << follower->err();
  test::Client editor = client(1);
  std::vector<long long> answered;
  for (int k = 1; k <= kEdits; ++k) {
    const std::string dx = "0.0" + std::to_string(k);
    answered.push_back(editor.ok({"deform", id, "--level", "0", "--transform",
                                  "1,0,0," + dx + ",0,1,0,0,0,0,1,0"})["answered_unix_ms"]
                           .integer());
    // Each version in hand before the next edit, so that the follower sees every one.
    ASSERT_TRUE(wait_until([&] { return fs::exists(level_file(k + 1, 2)); }, 60s))
        << "version " << k + 1 << " never reached the follower on replica 2";
  }
  ASSERT_EQ(follower->wait_for(60s), 0) << follower->err();
  const test::JsonValue result = test::JsonValue::parse(follower->out());
  std::vector<long long> latency;
  for (const auto& level : result["levels"].arr()) {
    const int version = int(level["version"].integer());
    if (version >= 2 && level["level"].integer() == 0) {
      latency.push_back(level["received_unix_ms"].integer() - answered[std::size_t(version - 2)]);
    }
  }
  ASSERT_EQ(latency.size(), std::size_t(kEdits));
  std::sort(latency.begin(), latency.end());
  std::cerr << "edit answered on replica 1 -> its level 0 in hand through replica 2, ms:";
  for (long long l : latency) std::cerr << " " << l;
  std::cerr << " (median " << latency[kEdits / 2] << ")\n";
  RecordProperty("follower_latency_median_ms", int(latency[kEdits / 2]));
  RecordProperty("follower_latency_max_ms", int(latency.back()));
  // 100 ms is the goal, measured and recorded above (README, "Measured by ctest -L cluster"), not
  // asserted: at load 15 on 2 cores the median was 205 ms (2026-12-25), the follower's replica
  // synthesizing the new version's finer levels before it sends any. The bounds tell a follower
  // woken by the store's notification from one that was not (it would wait for a reconnect, or
  // forever: the waits above), on a quiet machine or a loaded one.
  EXPECT_LE(latency[kEdits / 2], 2000);
  EXPECT_LE(latency.back(), 10000);
}

// Issue 27: an add and an erase committed on replica 1 reach a follower on replica 2, each as a
// version whose finest level has the points it added or lost.
TEST_F(ClusterTest, AFollowerOnOneReplicaSeesAddsAndErasesMadeOnAnother) {
  const std::string id = analysed_model(3000, 3);
  const std::string scan = file("scan500.ply");
  client().ok({"generate", "--shape", "blob", "--points", "500", "--out", scan});
  const fs::path out = dir_ / "follow-changes";
  auto follower = client(2).start(
      {"stream", id, "--follow", "--versions", "3", "--lossless", "--out", out.string()});
  // The finest level's file of a version (a change re-analyses at automatic depth: its levels
  // may differ from the analysis's), or an empty path while none is there.
  const auto finest = [&](int version) {
    fs::path best;
    int most = -1;
    const std::string prefix = "v" + std::to_string(version) + "_level_";
    if (!fs::exists(out)) return best;
    for (const auto& entry : fs::directory_iterator(out)) {
      const std::string name = entry.path().filename().string();
      if (name.rfind(prefix, 0) != 0) continue;
      const int level = std::stoi(name.substr(prefix.size()));
      if (level > most) most = level, best = entry.path();
    }
    return best;
  };
  ASSERT_TRUE(wait_until([&] { return fs::exists(out / "v1_level_2.ply"); }, 60s))
      << follower->err();
  test::Client changer = client(1);
  const test::JsonValue added = changer.ok({"add", id, scan});
  EXPECT_EQ(added["version"].integer(), 2);
  ASSERT_TRUE(wait_until([&] { return !finest(2).empty(); }, 60s))
      << "the add never reached the follower on replica 2: " << follower->err();
  const test::JsonValue erased = changer.ok({"erase", id, "--sphere", "1,0,0,0.5"});
  ASSERT_EQ(erased["version"].integer(), 3) << "the erase removed nothing";
  ASSERT_EQ(follower->wait_for(60s), 0) << follower->err();
  EXPECT_GT(erased["points_removed"].integer(), 0);
  const auto count = [](const fs::path& ply) {
    const std::string text = test::slurp(ply.string());
    const auto at = text.find("element vertex ");
    return at == std::string::npos ? -1 : std::stoll(text.substr(at + 15));
  };
  EXPECT_EQ(count(finest(2)), added["finest_points"].integer());
  EXPECT_EQ(count(finest(3)), erased["finest_points"].integer());
}

// --- kill -9 of the replica serving a stream --------------------------------------------------

TEST_F(ClusterTest, Kill9OfTheServingReplicaMidStreamTheRetryGetsTheRestElsewhere) {
  const std::string id = analysed_model(20000, 4);
  test::Client front = client();
  // Acknowledged before the kill: version 2.
  ASSERT_EQ(front.ok({"deform", id, "--level", "0", "--transform", "1,0,0,0.05,0,1,0,0,0,0,1,0"})
                ["version"].integer(),
            2);
  front.ok({"fetch", id, "--out", file("before.drc"), "--lossless"});
  // The uninterrupted stream, from a replica directly (before any replica holds streams).
  const std::vector<std::string> request = {"stream", id, "--lossless", "--scale", "1,1.5,1"};
  std::vector<std::string> reference = request;
  reference.insert(reference.end(), {"--out", file("reference")});
  client(1).ok(reference);
  // The replica nginx routes this hierarchy to, restarted with a fault point that holds every
  // stream once it has sent level 0, until the process dies: the kill lands mid-stream on
  // purpose, however fast or slow the machine (the rest of the stream is not yet made, so no
  // buffer between the replica and the client can hold it).
  front.ok({"info", id});  // the replica nginx picks for it now, in its log
  const int serving = g_cluster->serving(id);
  ASSERT_GE(serving, 1) << "nginx logged no call naming " << id;
  g_cluster->kill_replica(serving);
  g_cluster->start_replica(serving, "stream.sent-level-0=hold");
  std::vector<std::string> cut = request;
  cut.insert(cut.end(), {"--out", file("cut")});
  auto streaming = front.start(cut);
  ASSERT_TRUE(wait_until([&] { return fs::exists(file("cut/level_0.ply")); }, 60s))
      << streaming->err();
  const auto killed_at = std::chrono::steady_clock::now();
  g_cluster->kill_replica(serving);
  ASSERT_EQ(streaming->wait(), 0) << streaming->err();
  const double rest_s =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - killed_at).count();
  std::cerr << "kill -9 of replica " << serving << " after level 0: " << streaming->err()
            << "the rest in hand " << rest_s << " s after the kill\n";
  RecordProperty("kill9_rest_after_s", std::to_string(rest_s));
  const test::JsonValue result = test::JsonValue::parse(streaming->out());
  EXPECT_GE(result["retries"].integer(), 1);
  std::set<int> levels;
  int resumed = 0;
  for (const auto& level : result["levels"].arr()) {
    EXPECT_TRUE(levels.insert(int(level["level"].integer())).second) << "a level came twice";
    resumed += level["attempt"].integer() > 0;
  }
  EXPECT_EQ(levels, (std::set<int>{0, 1, 2, 3}));
  EXPECT_GE(resumed, 1);
  for (int l = 0; l < 4; ++l) {
    const std::string name = "/level_" + std::to_string(l) + ".ply";
    EXPECT_TRUE(test::slurp(file("cut") + name) == test::slurp(file("reference") + name))
        << "level " << l;
  }
  // Nothing acknowledged is lost.
  EXPECT_EQ(front.ok({"info", id})["version"].integer(), 2);
  front.ok({"fetch", id, "--out", file("after.drc"), "--lossless"});
  EXPECT_TRUE(test::slurp(file("before.drc")) == test::slurp(file("after.drc")));
  g_cluster->start_replica(serving);  // without the fault point
}

// --- a replica dying mid-analysis --------------------------------------------------------------

TEST_F(ClusterTest, AReplicaDyingMidAnalysisLeavesNoModelStuck) {
  test::Client front = client();
  const std::string ply = file("blob20000.ply");
  front.ok({"generate", "--shape", "blob", "--points", "20000", "--out", ply});
  const std::string id = front.ok({"upload", ply})["id"].str();
  const std::string state_query =
      "SELECT state FROM analysis_job_states WHERE id = '" + id + "'";
  // Replica 1 analyses (its client does not retry), and dies once it holds the claim. It holds
  // the analysis after its first progress report (fault point analysis.progress) until it dies:
  // the analysis is still running when the kill lands, however fast the machine (20,000 points
  // could otherwise be analysed and committed between the poll that saw "running" and the kill).
  g_cluster->kill_replica(1);
  g_cluster->start_replica(1, "analysis.progress=hold");
  test::Client one = client(1);
  auto analysing = one.start({"--retries", "0", "analyze", id, "--levels", "4"});
  ASSERT_TRUE(wait_until([&] { return g_cluster->sql(state_query) == "running"; }, 30s))
      << g_cluster->sql(state_query);
  const std::string claimant = g_cluster->sql("SELECT replica FROM analysis_jobs WHERE id = '" +
                                              id + "'");
  EXPECT_NE(claimant.find(":" + std::to_string(g_cluster->replica_pid(1))), std::string::npos)
      << claimant;
  g_cluster->kill_replica(1);
  EXPECT_NE(analysing->wait(), 0);
  // Its claim went with its connection: the job is abandoned, not running.
  EXPECT_TRUE(wait_until([&] { return g_cluster->sql(state_query) == "abandoned"; }, 60s))
      << g_cluster->sql(state_query);
  EXPECT_EQ(front.ok({"info", id})["version"].integer(), 0);
  // Another replica runs it when asked again.
  const test::JsonValue done = front.ok({"analyze", id, "--levels", "4"});
  EXPECT_EQ(done["version"].integer(), 1);
  EXPECT_EQ(g_cluster->sql(state_query), "done");
  const int ran = g_cluster->serving(id);
  ASSERT_GE(ran, 2);
  EXPECT_NE(g_cluster->replica_err(ran).find("'" + id + "' that"), std::string::npos)
      << "the replica that ran it did not report the abandoned job";
  g_cluster->start_replica(1);  // without the fault point
  EXPECT_EQ(client(1).ok({"info", id})["version"].integer(), 1);
}

// Issue 29: the tile jobs of one analysis run on other replicas, claimed from the store, and a
// replica killed while it holds a job's claim leaves it to be claimed again. Replica 1 analyses
// and runs no job (its worker is held before it claims one); replica 2 claims a job and holds it
// (fault point tile_job.claimed) until it is killed; replica 3 starts after the kill and runs
// every job. The result is bit for bit what one replica running every job alone made.
TEST_F(ClusterTest, TileJobsRunOnOtherReplicasAndAKill9OfOneLosesNone) {
  test::Client front = client();
  const std::string ply = file("blob30000.ply");
  front.ok({"generate", "--shape", "blob", "--points", "30000", "--out", ply});
  const std::string single = front.ok({"upload", ply})["id"].str();
  const std::string shared = front.ok({"upload", ply})["id"].str();
  g_cluster->kill_replica(2);
  g_cluster->kill_replica(3);
  client(1).ok({"analyze", single, "--tile-points", "3000"});

  g_cluster->kill_replica(1);
  g_cluster->start_replica(1, "tile_job.before_claim=hold");
  g_cluster->start_replica(2, "tile_job.claimed=hold");
  test::Client one = client(1);
  auto analysing = one.start({"--retries", "0", "analyze", shared, "--tile-points", "3000"});
  const std::string holding =
      "SELECT count(*) FROM pg_stat_activity WHERE application_name = "
      "'mps tile worker: running'";
  ASSERT_TRUE(wait_until([&] { return g_cluster->sql(holding) == "1"; }, 60s))
      << g_cluster->sql(holding);
  g_cluster->kill_replica(2);
  g_cluster->start_replica(3);
  ASSERT_EQ(analysing->wait(), 0) << analysing->err();

  // Every tile names replica 3, which ran every job; replica 1 ran those of `single`.
  const test::JsonValue info = front.ok({"info", shared});
  const test::JsonValue alone = front.ok({"info", single});
  ASSERT_GT(info["tiles"].size(), 4u);
  for (std::size_t t = 0; t < info["tiles"].size(); ++t) {
    EXPECT_EQ(info["tiles"][t]["analysed_by"].str(), g_cluster->replica(3)) << "tile " << t;
  }
  for (std::size_t t = 0; t < alone["tiles"].size(); ++t) {
    EXPECT_EQ(alone["tiles"][t]["analysed_by"].str(), g_cluster->replica(1)) << "tile " << t;
  }
  // Every level the same, bit for bit.
  const std::int64_t levels = info["levels"].size();
  ASSERT_EQ(levels, std::int64_t(alone["levels"].size()));
  for (std::int64_t l = 0; l < levels; ++l) {
    const std::string a = file("single-" + std::to_string(l) + ".ply");
    const std::string b = file("shared-" + std::to_string(l) + ".ply");
    front.ok({"fetch", single, "--level", std::to_string(l), "--lossless", "--out", a});
    front.ok({"fetch", shared, "--level", std::to_string(l), "--lossless", "--out", b});
    EXPECT_EQ(test::slurp(a), test::slurp(b)) << "level " << l;
  }
  EXPECT_EQ(g_cluster->sql("SELECT count(*) FROM tile_jobs"), "0");
  g_cluster->kill_replica(1);
  g_cluster->start_replica(1);  // without the fault points
  g_cluster->start_replica(2);
}

// Two analyses of one hierarchy on two replicas at once: the second waits for the first's claim,
// then analyses the version the first committed; neither is lost. Replica 2 pauses 3 s once its
// analysis has reserved (fault point analysis.reserved), and the second starts once the first
// holds the claim: the second comes while the first runs, in that order, on any machine (both
// started at once, either could claim first, or the first end before the second came).
TEST_F(ClusterTest, AnalysesOfOneHierarchyOnTwoReplicasRunOneAfterTheOther) {
  test::Client front = client();
  const std::string ply = file("blob8000.ply");
  front.ok({"generate", "--shape", "blob", "--points", "8000", "--out", ply});
  const std::string id = front.ok({"upload", ply})["id"].str();
  g_cluster->kill_replica(2);
  g_cluster->start_replica(2, "analysis.reserved=pause(3000)");
  auto first = client(2).start({"analyze", id, "--levels", "3"});
  const std::string state_query =
      "SELECT state FROM analysis_job_states WHERE id = '" + id + "'";
  EXPECT_TRUE(wait_until([&] { return g_cluster->sql(state_query) == "running"; }, 60s))
      << g_cluster->sql(state_query);
  auto second = client(3).start({"analyze", id, "--levels", "3"});
  ASSERT_EQ(first->wait(), 0) << first->err();
  ASSERT_EQ(second->wait(), 0) << second->err();
  EXPECT_EQ(test::JsonValue::parse(first->out())["version"].integer(), 1);
  EXPECT_EQ(test::JsonValue::parse(second->out())["version"].integer(), 2);
  EXPECT_EQ(client(1).ok({"info", id})["version"].integer(), 2);
  g_cluster->kill_replica(2);
  g_cluster->start_replica(2);  // without the fault point
}

// --- PostgreSQL restarting under running replicas ------------------------------------------

TEST_F(ClusterTest, ReplicasRideOutARestartOfPostgreSQL) {
  const std::string id = analysed_model(3000, 3);
  const fs::path out = dir_ / "follow";
  auto follower = client(2).start({"stream", id, "--follow", "--versions", "2", "--out",
                                   out.string()});
  ASSERT_TRUE(wait_until([&] { return fs::exists(out / "v1_level_2.ply"); }, 60s));
  const test::Result restarted = g_cluster->script({"restart-store", g_cluster->dir()});
  ASSERT_EQ(restarted.code, 0) << restarted.err;
  // The first write after the restart goes through: the connections the server closed are
  // replaced, not used (an edit is never retried by the client).
  const test::Result edit = client(1).run(
      {"deform", id, "--level", "0", "--transform", "1,0,0,0.2,0,1,0,0,0,0,1,0"});
  ASSERT_EQ(edit.code, 0) << edit.err;
  EXPECT_EQ(edit.json()["version"].integer(), 2);
  // The follower's replica listens again (and checks what it may have missed meanwhile).
  ASSERT_EQ(follower->wait_for(60s), 0) << follower->err();
  EXPECT_TRUE(fs::exists(out / "v2_level_2.ply"));
  EXPECT_EQ(client(3).ok({"info", id})["version"].integer(), 2);
}

// --- a restart of everything ---------------------------------------------------------------

TEST_F(ClusterTest, ARestartOfTheWholeClusterKeepsTheData) {
  test::Client front = client();
  const std::string id = analysed_model(3000, 3);
  front.ok({"deform", id, "--level", "0", "--transform", "1,0,0,0.1,0,1,0,0,0,0,1,0"});
  front.ok({"fetch", id, "--out", file("v2.drc"), "--lossless"});
  front.ok({"fetch", id, "--version", "1", "--out", file("v1.drc"), "--lossless"});
  ASSERT_EQ(g_cluster->script({"stop", g_cluster->dir()}).code, 0);
  const test::Result started = g_cluster->script({"start", g_cluster->dir()});
  ASSERT_EQ(started.code, 0) << started.err;
  EXPECT_EQ(front.ok({"info", id})["version"].integer(), 2);
  front.ok({"fetch", id, "--out", file("v2again.drc"), "--lossless"});
  front.ok({"fetch", id, "--version", "1", "--out", file("v1again.drc"), "--lossless"});
  EXPECT_TRUE(test::slurp(file("v2.drc")) == test::slurp(file("v2again.drc")));
  EXPECT_TRUE(test::slurp(file("v1.drc")) == test::slurp(file("v1again.drc")));
  // Ids continue after the highest ever handed out.
  const std::string next = front.ok({"upload", file("blob3000.ply")})["id"].str();
  EXPECT_GT(std::stoull(next.substr(1)), std::stoull(id.substr(1)));
}

}  // namespace

// The version history on PostgreSQL: the suite SQLite passes (versions_test.cpp).
INSTANTIATE_TEST_SUITE_P(Backends, StoredUploads, ::testing::Values("postgresql"),
                         [](const auto& info) { return info.param; });
INSTANTIATE_TEST_SUITE_P(Backends, Versions, ::testing::Values("postgresql"),
                         [](const auto& info) { return info.param; });
// Issue 27: AddPoints and ErasePoints on PostgreSQL (points_change_test.cpp: none, SQLite).
using points_change_test::PointsChange;
INSTANTIATE_TEST_SUITE_P(Backends, PointsChange, ::testing::Values("postgresql"),
                         [](const auto& info) { return info.param; });

}  // namespace mps::server

int main(int argc, char** argv) {
  ::testing::InitGoogleTest(&argc, argv);
  ::testing::AddGlobalTestEnvironment(new mps::server::ClusterEnvironment);
  return RUN_ALL_TESTS();
}
