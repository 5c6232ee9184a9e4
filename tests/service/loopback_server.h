#pragma once
// A gRPC server of one service on 127.0.0.1 at a port the kernel picks, in this process: the
// in-process tests that need a real channel (followers under flow control, hardening, regions).

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <memory>

namespace mps::test {

/// Serves `service` on 127.0.0.1:0 and sets `*port` to the port bound (a failed bind fails the
/// test: `*port` stays 0).
inline std::unique_ptr<grpc::Server> serve_on_loopback(grpc::Service& service, int* port) {
  grpc::ServerBuilder builder;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), port);
  builder.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  EXPECT_NE(*port, 0);
  return server;
}

}  // namespace mps::test
