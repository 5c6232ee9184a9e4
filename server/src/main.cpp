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
//
// The flags are server_options.h's, the server assembled from them server.h's.

#include <iostream>
#include <stdexcept>

#include "footprint.h"
#include "huge_pages.h"
#include "server.h"
#include "server_options.h"

int main(int argc, char** argv) {
  // Analyses touch hundreds of MiB of fresh memory; on huge pages that costs a small fraction of
  // the page faults (see core/process/huge_pages.h). Re-executes once, before any thread exists.
  mps::use_malloc_huge_pages(argv);
  mps::server::limit_malloc_arenas();
  mps::server::return_large_blocks();
  mps::server::ServerOptions options;
  if (const auto exit_status = mps::server::parse_server_options(argc, argv, &options)) {
    return *exit_status;
  }
  try {
    options.validate();
  } catch (const std::invalid_argument& e) {
    std::cerr << "mps-server: " << e.what() << "\n";
    return 2;
  }
  try {
    const auto server = mps::server::Server::start(options);
    return server->wait();
  } catch (const mps::server::StartError& e) {
    std::cerr << "mps-server: " << e.what() << "\n";
    return e.status();
  }
}
