#pragma once
// mps-server assembled from its options: the callers' credentials, the store (in the data
// directory, locked, unless --store names another), the registry, the gRPC server with its
// channel arguments, thread bound and health service, and the shutdown that SIGTERM or SIGINT
// starts: health NOT_SERVING, the drain, then in-flight calls' grace.

#include <grpcpp/grpcpp.h>
#include <grpcpp/resource_quota.h>
#include <signal.h>

#include <chrono>
#include <condition_variable>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <thread>

#include "auth.h"
#include "data_dir.h"
#include "registry.h"
#include "shared_tile_jobs.h"
#include "server_options.h"
#include "service.h"
#include "store.h"
#include "stream_preparer.h"

namespace mps::server {

/// Why the server did not start: the line for stderr (after "mps-server: ") and the exit status.
class StartError : public std::runtime_error {
 public:
  StartError(const std::string& message, int status)
      : std::runtime_error(message), status_(status) {}
  int status() const { return status_; }

 private:
  int status_;
};

class Server {
 public:
  /// Serves `options` (validated: ServerOptions::validate) and prints "listening on HOST:PORT"
  /// on stdout. StartError when it cannot: 2 for a setting refused (tokens, TLS files, data
  /// directory, store, a budget under the server's own footprint), 1 when the store cannot be read
  /// or the address not listened on. Blocks the shutdown signals first: call it before any thread
  /// exists.
  static std::unique_ptr<Server> start(const ServerOptions& options);
  ~Server();
  Server(const Server&) = delete;
  Server& operator=(const Server&) = delete;

  /// Serves until a shutdown signal and the shutdown it starts end: the exit status (0). Exits
  /// the process itself (status 0) when calls or analyses still compute past the grace.
  int wait();

 private:
  Server(const ServerOptions& options, const sigset_t& signals)
      : options_(options), signals_(signals) {}
  void open_store();
  void build(std::shared_ptr<grpc::ServerCredentials> credentials);
  void hold_footprint();
  /// The thread that waits for the shutdown signal and shuts down.
  void stop_on_signal();

  const ServerOptions options_;
  const sigset_t signals_;  ///< the shutdown signals, blocked in every thread
  std::string store_url_;  ///< the store's URL (the data directory's when --store is not given)
  std::unique_ptr<DataDir> data_dir_;
  std::unique_ptr<Store> store_;  ///< null with --store memory
  std::unique_ptr<Registry> registry_;
  std::unique_ptr<MpsService> service_;
  std::unique_ptr<SharedTileJobs> tile_jobs_;  ///< with a PostgreSQL store; before registry_ dies
  std::unique_ptr<StreamPreparer> preparer_;  ///< null without --prepare-streams; before registry_ dies
  grpc::ResourceQuota quota_{"mps-server"};  ///< gRPC's first object: after the signals' block
  std::unique_ptr<grpc::Server> server_;
  int port_ = 0;
  MemoryBudget::Reservation held_by_the_server_;
  // The shutdown's state, shared by wait() and the stopper thread.
  std::chrono::steady_clock::time_point stop_by_{};
  std::mutex stop_mutex_;
  std::condition_variable stop_changed_;
  bool stopped_ = false;
  std::thread shutdown_;
};

}  // namespace mps::server
