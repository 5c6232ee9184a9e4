// mps-load: N concurrent clients for T seconds against one mps-server, mixing the calls users
// make (issue 17 §3): level streams, fetches (ExportLevel), info, edits, and upload + analyze
// (+ delete) of small generated models. Reports throughput, p50/p95/p99 latency per RPC, errors
// by status code and the server's peak RSS (VmHWM), as JSON on stdout, then a table.
//
//   mps-load --clients 32 --seconds 60 --memory-budget-mb 512   # starts its own mps-server
//   mps-load --server 127.0.0.1:50051 --server-pid 1234          # against a running one
//
// The bar it checks (`bar_met` in the JSON): no error but RESOURCE_EXHAUSTED, the documented
// answer of a limit, and the server's peak RSS within its memory budget.

#include <fcntl.h>
#include <grpcpp/grpcpp.h>
#include <signal.h>
#include <spawn.h>
#include <sys/utsname.h>
#include <sys/wait.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <random>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "calls.h"
#include "generate.h"
#include "json.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "sysinfo.h"

extern char** environ;

namespace {

using Clock = std::chrono::steady_clock;
using mps::client::Json;
namespace v1 = mps::v1;

struct LoadOptions {
  int clients = 8;                      ///< concurrent clients, a channel (connection) each
  double seconds = 10;                  ///< how long they call
  std::string server;                   ///< HOST:PORT; empty: start mps-server on loopback
  long server_pid = 0;                  ///< whose VmHWM to read (default: the one started)
  std::size_t memory_budget_mb = 4096;  ///< passed to the server started (its default)
  std::string server_bin;               ///< default: mps-server beside this program
  std::vector<std::string> server_args; ///< more flags for the server started
  std::size_t points = 3000;            ///< size of the generated models (each 0.5x..1.5x)
  int pool = 4;                         ///< analysed models that streams, fetches, info, edits share
  double call_timeout = 60;             ///< deadline of every call, seconds
  std::uint64_t seed = 1;
  std::string json_path;                ///< also write the JSON here
  /// Relative weights of the operations: stream, fetch, info, edit, upload + analyze + delete.
  std::vector<double> mix = {30, 15, 25, 15, 15};
};

// --- what is measured --------------------------------------------------------------------------

enum Rpc { kUpload, kAnalyze, kStream, kExport, kInfo, kEdit, kDelete, kRpcCount };
constexpr std::array<const char*, kRpcCount> kRpcNames = {
    "Upload", "Analyze", "StreamLevels", "ExportLevel", "GetInfo", "Edit", "Delete"};

const char* code_name(int code) {
  static constexpr std::array<const char*, 17> names = {
      "OK",        "CANCELLED",        "UNKNOWN",           "INVALID_ARGUMENT",
      "DEADLINE_EXCEEDED", "NOT_FOUND", "ALREADY_EXISTS",   "PERMISSION_DENIED",
      "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION", "ABORTED", "OUT_OF_RANGE",
      "UNIMPLEMENTED", "INTERNAL",     "UNAVAILABLE",       "DATA_LOSS",
      "UNAUTHENTICATED"};
  return code >= 0 && code < int(names.size()) ? names[std::size_t(code)] : "UNKNOWN";
}
// A call that answered OK but delivered less than it announced (a stream missing a level, a
// fetch missing a chunk): a fault as real as an error status.
constexpr int kIncomplete = 100;

struct RpcStats {
  std::vector<double> ok_ms;          ///< latency of every successful call
  std::map<int, std::uint64_t> errors;  ///< status code (or kIncomplete) -> count
  std::map<int, std::string> example;   ///< the first message of each code
  std::uint64_t calls = 0;
};

struct ClientStats {
  std::array<RpcStats, kRpcCount> rpc;
  void record(Rpc r, Clock::time_point start, const grpc::Status& status) {
    RpcStats& s = rpc[r];
    ++s.calls;
    if (status.ok()) {
      s.ok_ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - start).count());
    } else {
      fail(r, status.error_code(), status.error_message(), false);
    }
  }
  void fail(Rpc r, int code, const std::string& message, bool count_call) {
    RpcStats& s = rpc[r];
    if (count_call) ++s.calls;
    ++s.errors[code];
    s.example.emplace(code, message);
  }
};

// --- one client's calls ----------------------------------------------------------------------

// The test's calls (tests/support/calls.h), and two that check a reply arrived whole.
class Caller : public mps::test::Calls {
 public:
  Caller(const std::string& address, double timeout) : Calls(address, timeout, 8 << 20) {}

  /// Every level from 0 to the finest; `complete` says whether each arrived whole.
  grpc::Status stream(const v1::StreamLevelsRequest& request, bool* complete) {
    grpc::ClientContext context;
    deadline(context);
    auto reader = stub().StreamLevels(&context, request);
    v1::StreamLevelsResponse message;
    int levels = -1, done = 0;
    while (reader->Read(&message)) {
      if (message.has_header()) {
        levels = int(message.header().target_level() - message.header().start_level()) + 1;
      } else if (message.has_chunk() &&
                 message.chunk().chunk_index() + 1 == message.chunk().chunk_count()) {
        ++done;
      }
    }
    *complete = levels > 0 && done == levels;
    return reader->Finish();
  }

  grpc::Status fetch(const v1::ExportLevelRequest& request, bool* complete) {
    grpc::ClientContext context;
    deadline(context);
    auto reader = stub().ExportLevel(&context, request);
    v1::ExportLevelResponse message;
    std::uint32_t chunks = 0, expected = 0;
    std::size_t bytes = 0;
    while (reader->Read(&message)) {
      expected = message.chunk_count();
      bytes += message.data().size();
      ++chunks;
    }
    *complete = expected > 0 && chunks == expected && bytes > 0;
    return reader->Finish();
  }
};

// The fewest points of a generated model. Every upload is analysed into 3 levels of at least
// 100 points (tests/support/calls.h), and Lambda reduces these shapes about 3.8x per level: 1,250
// points gave a 77-point coarsest level, which the analysis rightly refuses; 2,000 points gave
// 127 at least over 42 models.
constexpr std::size_t kMinModelPoints = 2000;

// A generated model of about `points` points (0.5x..1.5x, at least kMinModelPoints): the blob or
// the bumpy surface.
mps::PointSet model(std::mt19937_64& rng, std::size_t points) {
  std::uniform_real_distribution<double> size(0.5, 1.5);
  const std::size_t n =
      std::max<std::size_t>(kMinModelPoints, std::size_t(double(points) * size(rng)));
  return rng() % 2 == 0 ? mps::client::detailed_blob(n)
                        : mps::client::bumpy_surface(n, rng() % 1000);
}

struct PoolModel {
  std::string id;
  int levels = 0;
};

// One client: a weighted mix of operations until `stop`.
void run_client(const LoadOptions& o, const std::string& address,
                const std::vector<PoolModel>& pool, int index, const std::atomic<bool>& stop,
                ClientStats* stats) {
  Caller caller(address, o.call_timeout);
  std::mt19937_64 rng(o.seed * 1000 + std::uint64_t(index));
  std::discrete_distribution<int> pick(o.mix.begin(), o.mix.end());
  std::uniform_real_distribution<double> unit(0, 1);
  int uploads = 0;
  while (!stop.load()) {
    const PoolModel& target = pool[rng() % pool.size()];
    const auto start = Clock::now();
    switch (pick(rng)) {
      case 0: {
        v1::StreamLevelsRequest request;
        request.set_id(target.id);
        const int kind = int(rng() % 8);
        if (kind < 5) {
          // points mode, Draco at the default 14 bits
        } else if (kind < 7) {
          request.mutable_quantization()->set_lossless(true);
          request.add_accepted_encodings(v1::LEVEL_ENCODING_RAW_FLOAT64);
        } else {
          request.set_mode(v1::TRANSFER_MODE_DETAILS);
          request.add_accepted_encodings(v1::LEVEL_ENCODING_DRACO);
          request.add_accepted_encodings(v1::LEVEL_ENCODING_DETAILS);
        }
        bool complete = false;
        const grpc::Status s = caller.stream(request, &complete);
        stats->record(kStream, start, s);
        if (s.ok() && !complete) stats->fail(kStream, kIncomplete, "a level missing", false);
        break;
      }
      case 1: {
        v1::ExportLevelRequest request;
        request.set_id(target.id);
        request.set_level(std::uint32_t(rng() % std::uint64_t(std::max(target.levels, 1))));
        request.set_double_precision(rng() % 2 == 0);
        bool complete = false;
        const grpc::Status s = caller.fetch(request, &complete);
        stats->record(kExport, start, s);
        if (s.ok() && !complete) stats->fail(kExport, kIncomplete, "a chunk missing", false);
        break;
      }
      case 2: {
        v1::HierarchyInfo info;
        stats->record(kInfo, start, caller.info(target.id, &info));
        break;
      }
      case 3: {
        // Small moves and band factors near 1: a random walk that stays well within the reach.
        v1::EditRequest request;
        request.set_id(target.id);
        if (rng() % 2 == 0) {
          request.mutable_affine()->set_level(0);
          mps::Affine3x4 m = mps::identity_affine();
          m(0, 3) = 0.02 * (unit(rng) - 0.5);
          m(1, 3) = 0.02 * (unit(rng) - 0.5);
          mps::wire::to_proto(m, request.mutable_affine()->mutable_transform());
        } else {
          for (int b = 1; b < target.levels; ++b) {
            request.mutable_band_scaling()->add_factors(0.8 + 0.4 * unit(rng));
          }
        }
        stats->record(kEdit, start, caller.edit(request));
        break;
      }
      case 4: {
        std::string id;
        const mps::PointSet points = model(rng, o.points);
        grpc::Status s = caller.upload(
            points, "load-" + std::to_string(index) + "-" + std::to_string(uploads++), &id);
        stats->record(kUpload, start, s);
        if (!s.ok()) break;
        std::uint64_t version = 0;
        const auto analysis = Clock::now();
        stats->record(kAnalyze, analysis, caller.analyze(id, &version));
        const auto removal = Clock::now();
        stats->record(kDelete, removal, caller.remove(id));
        break;
      }
    }
  }
}

// --- the server ---------------------------------------------------------------------------------

struct StartedServer {
  pid_t pid = -1;
  std::string address;
  int out_fd = -1;  // its stdout, kept open so that a late write does not meet a closed pipe
};

StartedServer start_server(const LoadOptions& o) {
  std::string bin = o.server_bin;
  if (bin.empty()) {
    bin = (std::filesystem::read_symlink("/proc/self/exe").parent_path() / "mps-server").string();
  }
  std::vector<std::string> argv = {bin, "--listen", "127.0.0.1:0"};
  argv.push_back("--memory-budget-mb");
  argv.push_back(std::to_string(o.memory_budget_mb));
  argv.insert(argv.end(), o.server_args.begin(), o.server_args.end());
  // A throwaway server: in memory unless the arguments name a store.
  if (std::none_of(o.server_args.begin(), o.server_args.end(), [](const std::string& a) {
        return a.rfind("--store", 0) == 0 || a.rfind("--data-dir", 0) == 0;
      })) {
    argv.push_back("--store");
    argv.push_back("memory");
  }
  int pipe_fds[2];
  if (pipe(pipe_fds) != 0) throw std::runtime_error("pipe failed");
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_adddup2(&actions, pipe_fds[1], 1);
  posix_spawn_file_actions_addclose(&actions, pipe_fds[0]);
  std::vector<char*> args;
  for (std::string& a : argv) args.push_back(a.data());
  args.push_back(nullptr);
  StartedServer out;
  const int rc = posix_spawn(&out.pid, bin.c_str(), &actions, nullptr, args.data(), environ);
  posix_spawn_file_actions_destroy(&actions);
  close(pipe_fds[1]);
  if (rc != 0) throw std::runtime_error("cannot start " + bin);
  out.out_fd = pipe_fds[0];
  std::string line;
  char c = 0;
  while (read(out.out_fd, &c, 1) == 1 && c != '\n') line += c;
  const std::string prefix = "listening on ";
  if (line.rfind(prefix, 0) != 0) {
    waitpid(out.pid, nullptr, 0);
    throw std::runtime_error("mps-server did not start (said '" + line + "')");
  }
  out.address = line.substr(prefix.size());
  return out;
}

int stop_server(const StartedServer& server) {
  kill(server.pid, SIGTERM);
  int status = 0;
  waitpid(server.pid, &status, 0);
  close(server.out_fd);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

// A /proc/PID/status field in KiB (VmHWM, VmRSS), or -1.
long proc_status_kib(long pid, const std::string& field) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind(field + ":", 0) == 0) return std::stol(line.substr(field.size() + 1));
  }
  return -1;
}

// The first field of /proc/loadavg (the 1-minute load average), or -1.
double load_average() {
  std::ifstream in("/proc/loadavg");
  double v = -1;
  in >> v;
  return v;
}

double percentile(const std::vector<double>& sorted, double p) {
  if (sorted.empty()) return 0;
  const std::size_t i = std::min(sorted.size() - 1, std::size_t(p * double(sorted.size())));
  return sorted[i];
}

std::string code_label(int code) { return code == kIncomplete ? "INCOMPLETE" : code_name(code); }

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"mps-load: concurrent clients against mps-server (issue 17 §3)"};
  LoadOptions o;
  app.add_option("--clients", o.clients, "concurrent clients, a connection each")
      ->capture_default_str()
      ->check(CLI::Range(1, 4096));
  app.add_option("--seconds", o.seconds, "how long they call")
      ->capture_default_str()
      ->check(CLI::Range(0.1, 86400.0));
  app.add_option("--server", o.server,
                 "HOST:PORT of a running server; without it, mps-server is started on loopback");
  app.add_option("--server-pid", o.server_pid,
                 "the process whose peak RSS (VmHWM) is read (default: the server started)");
  app.add_option("--memory-budget-mb", o.memory_budget_mb,
                 "the started server's --memory-budget-mb; with --server, the budget its peak RSS "
                 "is compared with")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 30));
  app.add_option("--server-bin", o.server_bin, "mps-server to start (default: beside mps-load)");
  app.add_option("--server-arg", o.server_args,
                 "a further flag for the server started (repeat: --server-arg=--max-streams "
                 "--server-arg=8)");
  app.add_option("--points", o.points, "points of the generated models (each 0.5x..1.5x, at least 2,000: each is analysed into 3 levels of 100 points or more)")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(200), std::size_t(1) << 22));
  app.add_option("--pool", o.pool, "analysed models shared by streams, fetches, info and edits")
      ->capture_default_str()
      ->check(CLI::Range(1, 32));
  app.add_option("--timeout", o.call_timeout, "deadline of every call, seconds")
      ->capture_default_str();
  app.add_option("--seed", o.seed, "seed of the clients' choices")->capture_default_str();
  app.add_option("--json", o.json_path, "also write the JSON to this file");
  app.add_option("--mix", o.mix,
                 "relative weights of stream, fetch, info, edit and upload+analyze+delete")
      ->delimiter(',')
      ->expected(5)
      ->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  StartedServer started;
  std::string address = o.server;
  long pid = o.server_pid;
  if (address.empty()) {
    try {
      started = start_server(o);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "mps-load: %s\n", e.what());
      return 1;
    }
    address = started.address;
    if (pid == 0) pid = started.pid;
  }

  // The shared pool: uploaded and analysed before the clock starts.
  std::vector<PoolModel> pool;
  {
    Caller setup(address, o.call_timeout);
    std::mt19937_64 rng(o.seed);
    for (int i = 0; i < o.pool; ++i) {
      PoolModel m;
      grpc::Status s = setup.upload(model(rng, o.points), "pool-" + std::to_string(i), &m.id);
      std::uint64_t version = 0;
      if (s.ok()) s = setup.analyze(m.id, &version);
      v1::HierarchyInfo info;
      if (s.ok()) s = setup.info(m.id, &info);
      if (!s.ok()) {
        std::fprintf(stderr, "mps-load: setting up the pool failed: %s: %s\n",
                     code_name(s.error_code()), s.error_message().c_str());
        if (started.pid > 0) stop_server(started);
        return 1;
      }
      m.levels = info.levels_size();
      pool.push_back(m);
    }
  }
  const long rss_before_kib = pid > 0 ? proc_status_kib(pid, "VmRSS") : -1;
  const double load_before = load_average();

  std::fprintf(stderr, "mps-load: %d clients for %.1f s against %s...\n", o.clients, o.seconds,
               address.c_str());
  std::vector<ClientStats> stats(std::size_t(o.clients));
  std::atomic<bool> stop{false};
  const auto start = Clock::now();
  std::vector<std::thread> threads;
  for (int c = 0; c < o.clients; ++c) {
    threads.emplace_back(run_client, std::cref(o), std::cref(address), std::cref(pool), c,
                         std::cref(stop), &stats[std::size_t(c)]);
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(std::llround(o.seconds * 1000)));
  stop.store(true);
  for (std::thread& t : threads) t.join();
  const double elapsed = std::chrono::duration<double>(Clock::now() - start).count();
  const long hwm_kib = pid > 0 ? proc_status_kib(pid, "VmHWM") : -1;
  const double load_after = load_average();
  int server_exit = -1;
  if (started.pid > 0) server_exit = stop_server(started);

  // Merge the clients' figures.
  std::array<RpcStats, kRpcCount> all;
  for (const ClientStats& c : stats) {
    for (int r = 0; r < kRpcCount; ++r) {
      RpcStats& to = all[std::size_t(r)];
      const RpcStats& from = c.rpc[std::size_t(r)];
      to.calls += from.calls;
      to.ok_ms.insert(to.ok_ms.end(), from.ok_ms.begin(), from.ok_ms.end());
      for (const auto& [code, n] : from.errors) to.errors[code] += n;
      for (const auto& [code, m] : from.example) to.example.emplace(code, m);
    }
  }
  std::uint64_t calls = 0, unexpected = 0;
  std::map<int, std::uint64_t> errors;
  std::map<int, std::string> examples;
  Json rpcs = Json::object();
  for (int r = 0; r < kRpcCount; ++r) {
    RpcStats& s = all[std::size_t(r)];
    std::sort(s.ok_ms.begin(), s.ok_ms.end());
    calls += s.calls;
    Json codes = Json::object();
    for (const auto& [code, n] : s.errors) {
      errors[code] += n;
      examples.emplace(code, s.example[code]);
      codes.set(code_label(code), n);
      if (code != int(grpc::StatusCode::RESOURCE_EXHAUSTED)) unexpected += n;
    }
    rpcs.set(kRpcNames[std::size_t(r)],
             Json::object()
                 .set("calls", s.calls)
                 .set("ok", s.ok_ms.size())
                 .set("calls_per_s", double(s.calls) / elapsed)
                 .set("p50_ms", percentile(s.ok_ms, 0.50))
                 .set("p95_ms", percentile(s.ok_ms, 0.95))
                 .set("p99_ms", percentile(s.ok_ms, 0.99))
                 .set("max_ms", s.ok_ms.empty() ? 0.0 : s.ok_ms.back())
                 .set("errors", std::move(codes)));
  }
  Json error_json = Json::object();
  Json example_json = Json::object();
  for (const auto& [code, n] : errors) {
    error_json.set(code_label(code), n);
    example_json.set(code_label(code), examples[code]);
  }
  const double peak_mib = hwm_kib >= 0 ? double(hwm_kib) / 1024 : -1;
  const bool rss_ok = hwm_kib >= 0 && peak_mib <= double(o.memory_budget_mb);
  utsname un{};
  uname(&un);
  char date[32];
  const std::time_t now = std::time(nullptr);
  std::strftime(date, sizeof date, "%Y-%m-%d %H:%M:%S UTC", std::gmtime(&now));
  std::string args;
  for (const std::string& a : o.server_args) args += (args.empty() ? "" : " ") + a;
  Json json =
      Json::object()
          .set("date", date)
          .set("machine", Json::object()
                              .set("nproc", std::thread::hardware_concurrency())
                              .set("cpu", mps::bench::cpu_model())
                              .set("kernel", un.release)
                              .set("loadavg_before", load_before)
                              .set("loadavg_after", load_after))
          .set("clients", o.clients)
          .set("seconds", elapsed)
          .set("server", Json::object()
                             .set("address", address)
                             .set("started", started.pid > 0)
                             .set("args", args)
                             .set("exit_status", server_exit))
          .set("mix", Json::object()
                          .set("stream", o.mix[0])
                          .set("fetch", o.mix[1])
                          .set("info", o.mix[2])
                          .set("edit", o.mix[3])
                          .set("upload_analyze_delete", o.mix[4]))
          .set("model_points", o.points)
          .set("pool", o.pool)
          .set("calls", calls)
          .set("calls_per_s", double(calls) / elapsed)
          .set("rpcs", std::move(rpcs))
          .set("errors", std::move(error_json))
          .set("error_examples", std::move(example_json))
          .set("unexpected_errors", unexpected)
          .set("memory_budget_mb", o.memory_budget_mb)
          .set("rss_before_mb", rss_before_kib >= 0 ? Json(double(rss_before_kib) / 1024) : Json())
          .set("peak_rss_mb", peak_mib >= 0 ? Json(peak_mib) : Json())
          .set("rss_within_budget", rss_ok)
          .set("bar_met", unexpected == 0 && rss_ok);
  const std::string text = json.dump();
  std::printf("%s\n", text.c_str());
  if (!o.json_path.empty()) std::ofstream(o.json_path) << text << "\n";

  std::printf("\n%d clients, %.1f s, %s: %llu calls, %.1f calls/s\n\n", o.clients, elapsed,
              address.c_str(), static_cast<unsigned long long>(calls), double(calls) / elapsed);
  std::printf("| RPC | calls | calls/s | p50 | p95 | p99 | errors |\n|---|---:|---:|---:|---:|---:|---|\n");
  for (int r = 0; r < kRpcCount; ++r) {
    const RpcStats& s = all[std::size_t(r)];
    std::string codes;
    for (const auto& [code, n] : s.errors) {
      codes += (codes.empty() ? "" : ", ") + code_label(code) + " " + std::to_string(n);
    }
    std::printf("| %s | %llu | %.1f | %.1f ms | %.1f ms | %.1f ms | %s |\n",
                kRpcNames[std::size_t(r)], static_cast<unsigned long long>(s.calls),
                double(s.calls) / elapsed, percentile(s.ok_ms, 0.5), percentile(s.ok_ms, 0.95),
                percentile(s.ok_ms, 0.99), codes.empty() ? "none" : codes.c_str());
  }
  std::printf("\nserver peak RSS (VmHWM): ");
  if (peak_mib >= 0) {
    std::printf("%.1f MiB", peak_mib);
  } else {
    std::printf("unknown (no --server-pid)");
  }
  std::printf(" against a budget of %zu MiB", o.memory_budget_mb);
  std::printf("; RSS before the load %.1f MiB\n", double(rss_before_kib) / 1024);
  for (const auto& [code, message] : examples) {
    std::printf("first %s: %s\n", code_label(code).c_str(), message.c_str());
  }
  std::printf("bar (no error but RESOURCE_EXHAUSTED, peak RSS within the budget): %s\n",
              unexpected == 0 && rss_ok ? "met" : "NOT met");
  return 0;
}
