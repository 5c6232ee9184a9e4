// mps-server: serves multiresolution point-set surfaces over gRPC.
//
//   mps-server --listen 127.0.0.1:0      # port 0 picks a free port
//
// The first line on stdout is "listening on HOST:PORT". SIGTERM or SIGINT shuts down cleanly:
// followers are woken, in-flight calls get a short grace period and are then cancelled.
// --tls-cert/--tls-key serve TLS (--tls-client-ca: mutual TLS), --tokens turns on bearer tokens,
// tenants and roles; without --tokens only a loopback address is served unless
// --insecure-no-auth says otherwise. Hierarchies are kept in the data directory's SQLite file
// (--data-dir, see data_dir.h) unless --store names another store, or memory.

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/resource_quota.h>
#include <pthread.h>
#include <signal.h>
#include <sys/stat.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <condition_variable>
#include <cmath>
#include <cstdlib>
#include <cstdio>
#include <iostream>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <thread>

#include "auth.h"
#include "huge_pages.h"
#include "footprint.h"
#include "registry.h"
#include "service.h"
#include "data_dir.h"
#include "store.h"
#include "tls.h"

int main(int argc, char** argv) {
  // Analyses touch hundreds of MiB of fresh memory; on huge pages that costs a small fraction of
  // the page faults (see core/process/huge_pages.h). Re-executes once, before any thread exists.
  mps::use_malloc_huge_pages(argv);
  mps::server::limit_malloc_arenas();
  mps::server::return_large_blocks();
  CLI::App app{"mps-server: multiresolution point-set surfaces over gRPC"};
  app.footer(
      "At start the server re-executes itself once with GLIBC_TUNABLES=glibc.malloc.hugetlb=1 "
      "(malloc on transparent huge pages); GLIBC_TUNABLES=glibc.malloc.hugetlb=0 or "
      "MPS_NO_HUGE_PAGES=1 keeps it from doing so.\n\nSecurity: without --tokens every caller is "
      "one tenant with every right, so the server listens on loopback only unless "
      "--insecure-no-auth; with --tokens, --tls-cert and --tls-key, serve anything beyond loopback "
      "(README.md, Security).");
  std::string listen = "127.0.0.1:50051";
  mps::server::Limits limits;
  std::size_t max_upload_mb = limits.max_upload_bytes >> 20;
  std::size_t budget_mb = limits.memory_budget_bytes >> 20;
  std::size_t tenant_mb = limits.max_tenant_bytes >> 20;
  std::size_t max_message_mb = limits.max_message_bytes >> 20;
  double upload_idle_s = double(limits.upload_idle_timeout.count()) / 1000;
  double upload_timeout_s = double(limits.upload_timeout.count()) / 1000;
  double grace_seconds = 1.0;
  double drain_seconds = 0;
  int max_threads = 256;
  std::string store_url;
  mps::server::TlsFiles tls;
  std::string tokens_path;
  bool insecure_no_auth = false;
  app.add_option("--listen", listen,
                 "HOST:PORT to listen on (port 0..65535; 0 picks a free port). Without --tokens "
                 "only a loopback address (127.0.0.0/8, ::1, localhost) unless --insecure-no-auth")
      ->capture_default_str();
  CLI::Option* cert_option =
      app.add_option("--tls-cert", tls.cert,
                     "serve TLS with this PEM certificate chain (the server's first); needs "
                     "--tls-key")
          ->type_name("FILE");
  CLI::Option* key_option =
      app.add_option("--tls-key", tls.key, "PEM private key of --tls-cert (unencrypted)")
          ->type_name("FILE");
  cert_option->needs(key_option);
  key_option->needs(cert_option);
  app.add_option("--tls-client-ca", tls.client_ca,
                 "mutual TLS: require a client certificate signed by these PEM roots (needs "
                 "--tls-cert)")
      ->type_name("FILE")
      ->needs(cert_option);
  CLI::Option* tokens_option = app.add_option(
      "--tokens", tokens_path,
      "turn on authentication: FILE has one 'TOKEN TENANT ROLE' a line (ROLE reader or editor; "
      "blank lines and # comments skipped). Every call of mps.v1.Mps then needs "
      "'authorization: Bearer TOKEN' (UNAUTHENTICATED otherwise); readers may not upload, "
      "analyse, edit or delete (PERMISSION_DENIED); a tenant sees only its own hierarchies, and "
      "--max-hierarchies, --max-tenant-mb, --max-streams, --max-follow-streams and "
      "--max-tenant-uploads hold per tenant. Health and reflection stay open")->type_name("FILE");
  app.add_flag("--insecure-no-auth", insecure_no_auth,
               "without --tokens, listen on a non-loopback address all the same: anyone who "
               "reaches it may read, change and delete every hierarchy")
      ->excludes(tokens_option);
  std::string data_dir;
  CLI::Option* store_option = app.add_option(
      "--store", store_url,
      "where hierarchies are kept (input, analysis, each edit's version), written before each "
      "change is acknowledged and read back after a restart: sqlite:PATH an SQLite database; "
      "postgresql://USER@HOST:PORT/DB PostgreSQL, shared by every replica given the same URL "
      "(any replica serves any hierarchy); memory nowhere (nothing survives a restart, nothing "
      "is written). Default: SQLite in --data-dir");
  app.add_option("--data-dir", data_dir,
                 "the folder of the default store (DIR/mps.db, created with mode 0700; one "
                 "server at a time, guarded by DIR/mps.lock). Default: $MPS_SERVER_DATA_DIR, else "
                 "${XDG_DATA_HOME:-$HOME/.local/share}/mps")
      ->type_name("DIR")
      ->excludes(store_option);
  app.add_option("--max-upload-points", limits.max_upload_points, "most points per upload")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(16), std::size_t(1) << 32));
  app.add_option("--max-upload-mb", max_upload_mb, "largest upload payload, MiB")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 20));
  app.add_option("--max-hierarchies", limits.max_hierarchies,
                 "most hierarchies held at once, per tenant with --tokens")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 20));
  app.add_option("--max-tenant-mb", tenant_mb,
                 "most bytes one tenant's hierarchies may keep, MiB (per tenant with --tokens): "
                 "with a store what their records take there (input, every version kept), with "
                 "--store memory what they hold in memory; Info shows each one's as stored_bytes. "
                 "An upload, analysis, edit or revert that would go over answers "
                 "RESOURCE_EXHAUSTED and changes nothing")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 30));
  app.add_option("--memory-budget-mb", budget_mb,
                 "memory for everything held and in flight (stored hierarchies, uploads, "
                 "analyses, edits, stream encodings), MiB; work that does not fit answers "
                 "RESOURCE_EXHAUSTED")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 30));
  app.add_option("--max-streams", limits.max_concurrent_streams,
                 "most concurrent level streams, followers included (per tenant with --tokens)")
      ->capture_default_str()
      ->check(CLI::Range(1, 1 << 16));
  CLI::Option* follow_option = app.add_option(
      "--max-follow-streams", limits.max_follow_streams,
      "most of those that follow new versions (0..--max-streams; default: 16 or --max-streams "
      "if lower)")
      ->capture_default_str()
      ->check(CLI::Range(0, 1 << 16));
  app.add_option("--max-message-mb", max_message_mb, "largest gRPC message either way, MiB")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(2047)));
  app.add_option("--max-name-bytes", limits.max_name_bytes, "longest hierarchy name, bytes")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(4096)));
  app.add_option("--keep-versions", limits.keep_versions,
                 "versions of each hierarchy held for reading and revert (in the store, or in "
                 "memory with --store memory)")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1000)));
  app.add_option("--upload-idle-timeout", upload_idle_s,
                 "seconds an upload may send nothing, while its payload arrives, before it is "
                 "cancelled (the server's decoding and storing after the last chunk is not timed)")
      ->capture_default_str()
      ->check(CLI::Range(0.01, 86400.0));
  app.add_option("--upload-timeout", upload_timeout_s,
                 "seconds an upload's payload may take to arrive in all before it is cancelled")
      ->capture_default_str()
      ->check(CLI::Range(0.01, 86400.0));
  std::size_t upload_min_rate_kb = limits.upload_min_rate >> 10;
  app.add_option("--upload-min-rate-kb", upload_min_rate_kb,
                 "KiB a second an upload must send at least, averaged over each period of "
                 "--upload-idle-timeout while its payload arrives (0: no minimum)")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(0), std::size_t(1) << 20));
  app.add_option("--max-tenant-uploads", limits.max_tenant_uploads,
                 "most uploads in flight at once, per tenant with --tokens (each holds a thread "
                 "while it arrives); beyond, RESOURCE_EXHAUSTED")
      ->capture_default_str()
      ->check(CLI::Range(1, 1 << 16));
  app.add_option("--max-threads", max_threads,
                 "most threads serving calls; calls beyond answer RESOURCE_EXHAUSTED")
      ->capture_default_str()
      ->check(CLI::Range(16, 1 << 16));
  app.add_option("--drain", drain_seconds,
                 "seconds between SIGTERM and the grace during which calls are still served and "
                 "health answers NOT_SERVING (for load balancers to move traffic away); a second "
                 "SIGTERM or SIGINT ends it")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 600.0));
  app.add_option("--grace", grace_seconds,
                 "seconds in-flight calls get on shutdown; the process exits by then")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 3600.0));
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    // --help prints and exits 0; every refused setting exits 2, as validate()'s do.
    return app.exit(e) == 0 ? 0 : 2;
  }
  if (follow_option->count() == 0) {
    limits.max_follow_streams = std::min(limits.max_follow_streams, limits.max_concurrent_streams);
  }
  limits.max_upload_bytes = max_upload_mb << 20;
  limits.memory_budget_bytes = budget_mb << 20;
  limits.max_tenant_bytes = tenant_mb << 20;
  limits.max_message_bytes = max_message_mb << 20;
  limits.upload_idle_timeout = std::chrono::milliseconds(std::llround(upload_idle_s * 1000));
  limits.upload_timeout = std::chrono::milliseconds(std::llround(upload_timeout_s * 1000));
  limits.upload_min_rate = upload_min_rate_kb << 10;
  try {
    mps::server::validate(limits);
  } catch (const std::invalid_argument& e) {
    std::cerr << "mps-server: " << e.what() << "\n";
    return 2;
  }

  // Block the shutdown signals in every thread (gRPC's included); one thread waits for them.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  const auto colon = listen.rfind(':');
  if (colon == std::string::npos) {
    std::cerr << "mps-server: --listen needs HOST:PORT, got '" << listen << "'\n";
    return 2;
  }
  const std::string host = listen.substr(0, colon);
  // Strictly: gRPC reads the port modulo 2^16 (4294967297 listened on port 1, 99999 on 34463).
  const std::string port_text = listen.substr(colon + 1);
  if (port_text.empty() || port_text.size() > 5 ||
      port_text.find_first_not_of("0123456789") != std::string::npos ||
      std::stoul(port_text) > 65535) {
    std::cerr << "mps-server: --listen needs a port in 0..65535 after the last ':', got '"
              << port_text.substr(0, 64) << (port_text.size() > 64 ? "...'" : "'") << "\n";
    return 2;
  }

  // Who may call: tokens, or nobody beyond this machine unless the operator says so.
  std::shared_ptr<const mps::server::TokenTable> tokens;
  if (!tokens_path.empty()) {
    try {
      tokens = std::make_shared<const mps::server::TokenTable>(
          mps::server::TokenTable::load(tokens_path));
    } catch (const std::invalid_argument& e) {
      std::cerr << "mps-server: " << e.what() << "\n";
      return 2;
    }
    struct stat info {};
    if (stat(tokens_path.c_str(), &info) == 0 && (info.st_mode & S_IROTH) != 0) {
      std::cerr << "mps-server: warning: the tokens file " << tokens_path
                << " is readable by every user (chmod o-r)\n";
    }
    if (tls.cert.empty() && !mps::server::loopback_host(host)) {
      std::cerr << "mps-server: warning: without --tls-cert, tokens travel unencrypted to "
                << host << "\n";
    }
  } else if (!mps::server::loopback_host(host) && !insecure_no_auth) {
    std::cerr << "mps-server: refusing to listen on " << host
              << " without --tokens (anyone who reaches it could read, change and delete every "
                 "hierarchy): give --tokens FILE, a loopback address, or --insecure-no-auth\n";
    return 2;
  }
  std::shared_ptr<grpc::ServerCredentials> credentials = grpc::InsecureServerCredentials();
  if (!tls.cert.empty()) {
    try {
      credentials = mps::server::tls_credentials(tls);
    } catch (const std::invalid_argument& e) {
      std::cerr << "mps-server: " << e.what() << "\n";
      return 2;
    }
  }

  // The store: the data directory's SQLite file unless --store says otherwise.
  std::unique_ptr<mps::server::DataDir> data_dir_lock;
  if (store_url.empty()) {
    try {
      if (data_dir.empty()) data_dir = mps::server::default_data_dir();
      data_dir_lock = std::make_unique<mps::server::DataDir>(data_dir);
    } catch (const std::exception& e) {
      std::cerr << "mps-server: " << e.what() << "\n";
      return 2;
    }
    store_url = "sqlite:" + data_dir_lock->store_path();
    std::cerr << "mps-server: keeping hierarchies in " << data_dir_lock->store_path() << "\n";
  }
  std::unique_ptr<mps::server::Store> store;
  if (store_url != "memory") {
    try {
      store = mps::server::open_store(store_url);
    } catch (const std::exception& e) {
      std::cerr << "mps-server: " << e.what() << "\n";
      return 2;
    }
  } else {
    std::cerr << "mps-server: --store memory: hierarchies are held in memory only, and nothing "
                 "will survive a restart\n";
  }
  std::unique_ptr<mps::server::Registry> registry_holder;
  try {
    registry_holder = std::make_unique<mps::server::Registry>(limits, store.get());
  } catch (const std::exception& e) {
    std::cerr << "mps-server: cannot read the store " << store_url << ": " << e.what() << "\n";
    return 1;
  }
  mps::server::Registry& registry = *registry_holder;
  mps::server::MpsService service(registry, mps::server::Access(tokens));
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort(listen, credentials, &port);
  // No SO_REUSEPORT: with it gRPC 1.51 clones each listener, and a clone of HOST:0 binds a port of
  // its own that nobody is told of (issue 17); a second server on the same port would also take
  // half of this one's connections silently instead of failing to start.
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);
  // Request headers up to 64 KiB reach the handlers, which answer an authorization value over
  // 4 KiB UNAUTHENTICATED (auth.h); beyond, gRPC answers RESOURCE_EXHAUSTED before any handler.
  builder.AddChannelArgument(GRPC_ARG_MAX_METADATA_SIZE, 64 << 10);
  builder.SetMaxReceiveMessageSize(static_cast<int>(limits.max_message_bytes));
  builder.SetMaxSendMessageSize(static_cast<int>(limits.max_message_bytes));
  // Dead peers: a ping every 30 s on an idle connection, gone after 10 s without an answer, so a
  // follower whose client vanished releases its stream slot. Clients may ping every 10 s.
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, 30'000);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, 10'000);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MAX_PINGS_WITHOUT_DATA, 0);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS, 10'000);
  // Connections with no call for 10 minutes are closed.
  builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_IDLE_MS, 600'000);
  // One thread per call in the synchronous server: bound them, so that a flood of slow calls
  // answers RESOURCE_EXHAUSTED instead of exhausting the process.
  grpc::ResourceQuota quota("mps-server");
  quota.SetMaxThreads(max_threads);
  builder.SetResourceQuota(quota);
  builder.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    std::cerr << "mps-server: cannot listen on " << listen << "\n";
    return 1;
  }
  // The standard health service answers for the whole server ("") and for mps.v1.Mps; on
  // shutdown both turn NOT_SERVING (Watch streams see it) before the server drains.
  if (auto* health = server->GetHealthCheckService()) {
    health->SetServingStatus(mps::v1::Mps::service_full_name(), true);
  }
  // The budget covers the server itself too: its footprint now, serving nothing yet, is held for
  // good, and the work is admitted within what is left.
  const std::size_t footprint = mps::server::resident_bytes();
  if (footprint >= limits.memory_budget_bytes) {
    std::cerr << "mps-server: the memory budget of " << budget_mb << " MiB does not cover the "
              << "server's own footprint of " << ((footprint + (1 << 20) - 1) >> 20) << " MiB\n";
    return 2;
  }
  const auto held_by_the_server = registry.budget().adopt(footprint);
  std::cout << "listening on " << host << ":" << port << std::endl;

  const auto grace = std::chrono::milliseconds(std::llround(grace_seconds * 1000));
  // The grace bounds the shutdown: Server::Shutdown waits for every handler, and one that is
  // computing (a large edit's synthesis, say) does not look at its cancellation until it is done,
  // so past the grace (plus a little) the process exits without it. A store has committed each
  // acknowledged change already, and SQLite's WAL survives an exit in the middle of a write.
  std::chrono::steady_clock::time_point stop_by{};
  std::mutex stop_mutex;
  std::condition_variable stop_changed;
  bool stopped = false;
  std::thread shutdown;
  std::thread stopper([&] {
    int signal = 0;
    sigwait(&signals, &signal);
    std::cerr << "mps-server: " << (signal == SIGINT ? "SIGINT" : "SIGTERM")
              << ", shutting down\n";
    // Every service NOT_SERVING first, so that health checks and watchers learn of the drain;
    // during --drain every call is still served.
    if (auto* health = server->GetHealthCheckService()) health->Shutdown();
    // A second SIGTERM or SIGINT ends the drain at once (an operator who will not wait, a test).
    if (drain_seconds > 0) {
      const auto drain_end = std::chrono::steady_clock::now() +
                             std::chrono::milliseconds(std::llround(drain_seconds * 1000));
      for (;;) {
        const auto left = drain_end - std::chrono::steady_clock::now();
        if (left <= std::chrono::steady_clock::duration::zero()) break;
        const auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(left).count();
        const timespec wait{time_t(ns / 1'000'000'000), long(ns % 1'000'000'000)};
        if (sigtimedwait(&signals, nullptr, &wait) >= 0) {
          std::cerr << "mps-server: a second signal ends the drain\n";
          break;
        }
      }
    }
    stop_by = std::chrono::steady_clock::now() + grace;
    // Followers and analyses answer CANCELLED at once (they poll this flag); the rest get the
    // grace, then gRPC cancels them.
    registry.shutdown();
    shutdown = std::thread(
        [&] { server->Shutdown(std::chrono::system_clock::now() + grace); });
    std::unique_lock lock(stop_mutex);
    if (!stop_changed.wait_until(lock, stop_by + std::chrono::milliseconds(300),
                                 [&] { return stopped; })) {
      std::cerr << "mps-server: stopped (calls still computing after the grace were not waited "
                   "for)\n";
      std::_Exit(0);
    }
  });
  server->Wait();
  {
    std::lock_guard lock(stop_mutex);
    stopped = true;
  }
  stop_changed.notify_all();
  stopper.join();
  if (shutdown.joinable()) shutdown.join();
  // Analyses whose calls have answered may still compute until the core's next progress report.
  // Past the grace they are not waited for: the registry they read must outlive them, so the
  // process ends here instead of unwinding it.
  if (!service.wait_for_analyses(stop_by + std::chrono::milliseconds(300))) {
    std::cerr << "mps-server: stopped (an analysis was still computing; not waited for)\n";
    std::_Exit(0);
  }
  std::cerr << "mps-server: stopped\n";
  return 0;
}
