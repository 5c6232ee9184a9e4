#include "server.h"

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/health_check_service_interface.h>
#include <sys/stat.h>

#include <cmath>
#include <cstdlib>
#include <iostream>
#include <utility>

#include "footprint.h"
#include "shutdown_signals.h"
#include "tls.h"

namespace mps::server {
namespace {

std::chrono::milliseconds milliseconds(double seconds) {
  return std::chrono::milliseconds(std::llround(seconds * 1000));
}

// The --tokens table (null without it), with warnings for a file every user may read and for
// tokens that would travel unencrypted beyond this machine.
std::shared_ptr<const TokenTable> load_tokens(const ServerOptions& options) {
  if (options.tokens_path.empty()) return nullptr;
  std::shared_ptr<const TokenTable> tokens;
  try {
    tokens = std::make_shared<const TokenTable>(TokenTable::load(options.tokens_path));
  } catch (const std::invalid_argument& e) {
    throw StartError(e.what(), 2);
  }
  struct stat info {};
  if (stat(options.tokens_path.c_str(), &info) == 0 && (info.st_mode & S_IROTH) != 0) {
    std::cerr << "mps-server: warning: the tokens file " << options.tokens_path
              << " is readable by every user (chmod o-r)\n";
  }
  if (options.tls.cert.empty() && !loopback_host(options.host())) {
    std::cerr << "mps-server: warning: without --tls-cert, tokens travel unencrypted to "
              << options.host() << "\n";
  }
  return tokens;
}

// TLS with --tls-cert, plaintext otherwise.
std::shared_ptr<grpc::ServerCredentials> credentials(const TlsFiles& tls) {
  if (tls.cert.empty()) return grpc::InsecureServerCredentials();
  try {
    return tls_credentials(tls);
  } catch (const std::invalid_argument& e) {
    throw StartError(e.what(), 2);
  }
}

void add_channel_arguments(grpc::ServerBuilder& builder, const Limits& limits) {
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
  // What a client may have sent of a call that the handler has not read yet: with BDP probing,
  // gRPC grows each stream's receive window toward the link's bandwidth-delay product, tens of
  // MiB on loopback, held outside the memory budget while an upload's handler writes its chunks
  // to the store (a 5M-point PLY upload at a 64 MiB budget peaked at 87-129 MiB). A fixed window
  // of one message keeps it to that (issue 29); at 4 MiB a link of 10 ms still carries 400 MB/s.
  builder.AddChannelArgument(GRPC_ARG_HTTP2_BDP_PROBE, 0);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_STREAM_LOOKAHEAD_BYTES,
                             static_cast<int>(limits.max_message_bytes));
  // Connections with no call for 10 minutes are closed.
  builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_IDLE_MS, 600'000);
}

}  // namespace

std::unique_ptr<Server> Server::start(const ServerOptions& options) {
  // Before anything that may start a thread (gRPC's first object does).
  const sigset_t signals = block_shutdown_signals();
  std::unique_ptr<Server> server(new Server(options, signals));
  const std::shared_ptr<const TokenTable> tokens = load_tokens(options);
  std::shared_ptr<grpc::ServerCredentials> creds = credentials(options.tls);
  server->open_store();
  if (server->store_ && server->store_->shared()) {
    Registry* registry = server->registry_.get();
    try {
      server->tile_jobs_ = std::make_unique<SharedTileJobs>(
          server->store_url_, options.tile_workers, [registry] { return registry->replica_name(); });
    } catch (const std::exception& e) {
      throw StartError(std::string("cannot prepare the shared tile jobs: ") + e.what(), 1);
    }
    server->registry_->set_shared_tile_jobs(server->tile_jobs_.get());
  }
  if (!options.prepare_streams.empty()) {
    server->preparer_ = std::make_unique<StreamPreparer>(
        *server->registry_, prepared_stream_requests(options.prepare_streams));
  }
  server->service_ = std::make_unique<MpsService>(*server->registry_, Access(tokens));
  server->build(std::move(creds));
  server->hold_footprint();
  server->registry_->set_replica_name(
      options.name.empty() ? options.host() + ":" + std::to_string(server->port_) : options.name);
  // A worker that ran a job before the name was set would have written it nameless, and the
  // analysing replica would then have named the tile after itself.
  if (server->tile_jobs_) server->tile_jobs_->start();
  std::cout << "listening on " << options.host() << ":" << server->port_ << std::endl;
  return server;
}

Server::~Server() {
  if (shutdown_.joinable()) shutdown_.join();
}

// The store: the data directory's SQLite file unless --store says otherwise; then the registry
// of what it keeps.
void Server::open_store() {
  store_url_ = options_.store_url;
  if (store_url_.empty()) {
    try {
      data_dir_ = std::make_unique<DataDir>(options_.data_dir.empty() ? default_data_dir()
                                                                      : options_.data_dir);
    } catch (const std::exception& e) {
      throw StartError(e.what(), 2);
    }
    store_url_ = "sqlite:" + data_dir_->store_path();
    std::cerr << "mps-server: keeping hierarchies in " << data_dir_->store_path() << "\n";
  }
  if (store_url_ != "memory") {
    try {
      store_ = server::open_store(store_url_);
    } catch (const std::exception& e) {
      throw StartError(e.what(), 2);
    }
  } else {
    std::cerr << "mps-server: --store memory: hierarchies are held in memory only, and nothing "
                 "will survive a restart\n";
  }
  try {
    registry_ = std::make_unique<Registry>(options_.limits, store_.get());
  } catch (const std::exception& e) {
    throw StartError("cannot read the store " + store_url_ + ": " + e.what(), 1);
  }
}

void Server::build(std::shared_ptr<grpc::ServerCredentials> credentials) {
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  builder.AddListeningPort(options_.listen, std::move(credentials), &port_);
  add_channel_arguments(builder, options_.limits);
  // One thread per call in the synchronous server: bound them, so that a flood of slow calls
  // answers RESOURCE_EXHAUSTED instead of exhausting the process.
  quota_.SetMaxThreads(options_.max_threads);
  builder.SetResourceQuota(quota_);
  builder.RegisterService(service_.get());
  server_ = builder.BuildAndStart();
  if (!server_ || port_ == 0) throw StartError("cannot listen on " + options_.listen, 1);
  // The standard health service answers for the whole server ("") and for mps.v1.Mps; on
  // shutdown both turn NOT_SERVING (Watch streams see it) before the server drains.
  if (auto* health = server_->GetHealthCheckService()) {
    health->SetServingStatus(v1::Mps::service_full_name(), true);
  }
}

// The budget covers the server itself too: its footprint now, serving nothing yet, is held for
// good, and the work is admitted within what is left.
void Server::hold_footprint() {
  const std::size_t footprint = resident_bytes();
  const std::size_t budget = options_.limits.memory_budget_bytes;
  if (footprint >= budget) {
    throw StartError("the memory budget of " + std::to_string(budget >> 20) +
                         " MiB does not cover the server's own footprint of " +
                         std::to_string((footprint + (1 << 20) - 1) >> 20) + " MiB",
                     2);
  }
  held_by_the_server_ = registry_->budget().adopt(footprint);
}

// The grace bounds the shutdown: Server::Shutdown waits for every handler, and one that is
// computing (a large edit's synthesis, say) does not look at its cancellation until it is done,
// so past the grace (plus a little) the process exits without it. A store has committed each
// acknowledged change already, and SQLite's WAL survives an exit in the middle of a write.
void Server::stop_on_signal() {
  const int signal = wait_for_signal(signals_);
  std::cerr << "mps-server: " << (signal == SIGINT ? "SIGINT" : "SIGTERM") << ", shutting down\n";
  // Every service NOT_SERVING first, so that health checks and watchers learn of the drain;
  // during --drain every call is still served.
  if (auto* health = server_->GetHealthCheckService()) health->Shutdown();
  drain(signals_, milliseconds(options_.drain_seconds));
  const auto grace = milliseconds(options_.grace_seconds);
  stop_by_ = std::chrono::steady_clock::now() + grace;
  // Followers and analyses answer CANCELLED at once (they poll this flag); the rest get the
  // grace, then gRPC cancels them.
  registry_->shutdown();
  shutdown_ = std::thread([this, grace] { server_->Shutdown(std::chrono::system_clock::now() + grace); });
  std::unique_lock lock(stop_mutex_);
  if (!stop_changed_.wait_until(lock, stop_by_ + std::chrono::milliseconds(300),
                                [&] { return stopped_; })) {
    std::cerr << "mps-server: stopped (calls still computing after the grace were not waited "
                 "for)\n";
    std::_Exit(0);
  }
}

int Server::wait() {
  std::thread stopper([this] { stop_on_signal(); });
  server_->Wait();
  {
    std::lock_guard lock(stop_mutex_);
    stopped_ = true;
  }
  stop_changed_.notify_all();
  stopper.join();
  if (shutdown_.joinable()) shutdown_.join();
  // Analyses whose calls have answered may still compute until the core's next progress report.
  // Past the grace they are not waited for: the registry they read must outlive them, so the
  // process ends here instead of unwinding it.
  if (!service_->wait_for_analyses(stop_by_ + std::chrono::milliseconds(300))) {
    std::cerr << "mps-server: stopped (an analysis was still computing; not waited for)\n";
    std::_Exit(0);
  }
  std::cerr << "mps-server: stopped\n";
  return 0;
}

}  // namespace mps::server
