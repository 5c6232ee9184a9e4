#pragma once
// mps-server's command line: every flag, its --help text and its range (parse_server_options),
// gathered in one ServerOptions, and the checks across flags that CLI11 cannot make (validate).
// Every refused setting exits with status 2; --help exits 0.

#include <optional>
#include <string>
#include <vector>

#include "registry.h"
#include "tls.h"

namespace mps::server {

struct ServerOptions {
  std::string listen = "127.0.0.1:50051";  ///< HOST:PORT
  std::string name;                        ///< empty: HOST:PORT as bound
  TlsFiles tls;                            ///< empty cert: plaintext
  std::string tokens_path;                 ///< empty: no authentication
  bool insecure_no_auth = false;           ///< without tokens, beyond loopback all the same
  std::string store_url;                   ///< empty: SQLite in data_dir; "memory": nowhere
  std::string data_dir;                    ///< empty: default_data_dir()
  Limits limits;
  int max_threads = 256;                   ///< gRPC's threads serving calls
  double drain_seconds = 0;                ///< SIGTERM to the grace, still serving
  double grace_seconds = 1.0;              ///< in-flight calls' time on shutdown
  /// Streams encoded in the background for each new version (stream_preparer.h), by name; empty:
  /// none.
  std::vector<std::string> prepare_streams = {"any-order-details"};
  /// With a PostgreSQL store: threads that claim the tile jobs of any replica's analysis
  /// (shared_tile_jobs.h); 0 leaves them to the other replicas.
  int tile_workers = 1;

  /// The host of `listen`: what comes before its last ':'.
  std::string host() const;
  /// std::invalid_argument with the reason (for "mps-server: REASON", exit status 2) when the
  /// limits do not hold together (see validate(Limits)), `listen` is not HOST:PORT with a port
  /// in 0..65535, or without tokens the host is beyond loopback and not --insecure-no-auth.
  void validate() const;
};

/// Parses mps-server's command line into `options`. Nothing to go on; an exit status when the
/// process is to end now: 0 after --help, 2 for a flag refused (its message printed by CLI11).
std::optional<int> parse_server_options(int argc, char** argv, ServerOptions* options);

}  // namespace mps::server
