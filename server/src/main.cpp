// mps-server: serves multiresolution point-set surfaces over gRPC.
//
//   mps-server --listen 127.0.0.1:0      # port 0 picks a free port
//
// The first line on stdout is "listening on HOST:PORT". SIGTERM or SIGINT shuts down cleanly:
// followers are woken, in-flight calls get a short grace period and are then cancelled.

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <pthread.h>
#include <signal.h>

#include <CLI/CLI.hpp>
#include <chrono>
#include <cstdio>
#include <iostream>
#include <memory>
#include <string>
#include <thread>

#include "mps/huge_pages.h"
#include "registry.h"
#include "service.h"

int main(int argc, char** argv) {
  // Analyses touch hundreds of MiB of fresh memory; on huge pages that costs a small fraction of
  // the page faults (see mps/huge_pages.h). Re-executes once, before any thread exists.
  mps::use_malloc_huge_pages(argv);
  CLI::App app{"mps-server: multiresolution point-set surfaces over gRPC"};
  app.footer(
      "At start the server re-executes itself once with GLIBC_TUNABLES=glibc.malloc.hugetlb=1 "
      "(malloc on transparent huge pages); GLIBC_TUNABLES=glibc.malloc.hugetlb=0 or "
      "MPS_NO_HUGE_PAGES=1 keeps it from doing so.");
  std::string listen = "127.0.0.1:50051";
  mps::server::Limits limits;
  std::size_t max_upload_mb = limits.max_upload_bytes >> 20;
  std::size_t budget_mb = limits.memory_budget_bytes >> 20;
  std::size_t max_message_mb = limits.max_message_bytes >> 20;
  double grace_seconds = 1.0;
  app.add_option("--listen", listen, "HOST:PORT to listen on; port 0 picks a free port")
      ->capture_default_str();
  app.add_option("--max-upload-points", limits.max_upload_points, "most points per upload")
      ->capture_default_str();
  app.add_option("--max-upload-mb", max_upload_mb, "largest upload payload, MiB")
      ->capture_default_str();
  app.add_option("--max-hierarchies", limits.max_hierarchies, "most hierarchies held at once")
      ->capture_default_str();
  app.add_option("--memory-budget-mb", budget_mb, "estimated memory for all hierarchies, MiB")
      ->capture_default_str();
  app.add_option("--max-streams", limits.max_concurrent_streams, "most concurrent level streams")
      ->capture_default_str();
  app.add_option("--max-message-mb", max_message_mb, "largest gRPC message either way, MiB")
      ->capture_default_str();
  app.add_option("--grace", grace_seconds, "seconds in-flight calls get on shutdown")
      ->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  limits.max_upload_bytes = max_upload_mb << 20;
  limits.memory_budget_bytes = budget_mb << 20;
  limits.max_message_bytes = max_message_mb << 20;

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

  mps::server::Registry registry(limits);
  mps::server::MpsService service(registry);
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort(listen, grpc::InsecureServerCredentials(), &port);
  builder.SetMaxReceiveMessageSize(static_cast<int>(limits.max_message_bytes));
  builder.SetMaxSendMessageSize(static_cast<int>(limits.max_message_bytes));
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
  std::cout << "listening on " << host << ":" << port << std::endl;

  std::thread stopper([&] {
    int signal = 0;
    sigwait(&signals, &signal);
    std::cerr << "mps-server: " << (signal == SIGINT ? "SIGINT" : "SIGTERM")
              << ", shutting down\n";
    // Every service NOT_SERVING first, so that health watchers learn of the drain.
    if (auto* health = server->GetHealthCheckService()) health->Shutdown();
    registry.shutdown();
    server->Shutdown(std::chrono::system_clock::now() +
                     std::chrono::milliseconds(static_cast<int>(grace_seconds * 1000)));
  });
  server->Wait();
  stopper.join();
  std::cerr << "mps-server: stopped\n";
  return 0;
}
