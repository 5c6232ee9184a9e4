#pragma once
// An in-process server for upload tests (upload_test, and the store suite that cluster_test runs
// on PostgreSQL too), called through the generated stub.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <chrono>
#include <memory>
#include <string>
#include <thread>

#include "calls.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/codec.h"
#include "registry.h"
#include "service.h"
#include "store.h"

namespace mps::server {

using namespace std::chrono_literals;

inline const std::string kAlice = "alice-editor-token-0001";
inline const std::string kBob = "bob-editor-token-000001";

// A server of `limits` on loopback, with two tenants' editor tokens.
class Uploads {
 public:
  explicit Uploads(const Limits& limits, Store* store = nullptr) : registry_(limits, store) {
    const std::string tokens = kAlice + " alice editor\n" + kBob + " bob editor\n";
    service_ = std::make_unique<MpsService>(
        registry_, Access(std::make_shared<const TokenTable>(TokenTable::parse(tokens))));
    grpc::ServerBuilder builder;
    int port = 0;
    builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    builder.RegisterService(service_.get());
    server_ = builder.BuildAndStart();
    EXPECT_NE(port, 0);
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    stub_ = v1::Mps::NewStub(grpc::CreateCustomChannel(
        "127.0.0.1:" + std::to_string(port), grpc::InsecureChannelCredentials(), args));
  }
  ~Uploads() { server_->Shutdown(std::chrono::system_clock::now() + 2s); }

  Registry& registry() { return registry_; }
  MpsService& service() { return *service_; }
  v1::Mps::Stub& stub() { return *stub_; }

  static void prepare(grpc::ClientContext& context, const std::string& token,
                      std::chrono::seconds deadline = 60s) {
    context.set_deadline(std::chrono::system_clock::now() + deadline);
    context.AddMetadata("authorization", "Bearer " + token);
  }

  /// A whole upload of `points` (float64 Draco, chunks of 1 MiB).
  grpc::Status upload(const PointSet& points, const std::string& token = kAlice,
                      std::string* id = nullptr, grpc::ClientContext* given = nullptr) {
    return send(wire::encode_points(points, {.precision = wire::Precision::kFloat64}),
                v1::PAYLOAD_FORMAT_DRACO, token, id, given);
  }

  /// An upload of `payload` in `format`, in chunks of `chunk` bytes.
  grpc::Status send(const std::string& payload, v1::PayloadFormat format,
                    const std::string& token = kAlice, std::string* id = nullptr,
                    grpc::ClientContext* given = nullptr,
                    std::size_t chunk_bytes = std::size_t(1) << 20) {
    grpc::ClientContext own;
    grpc::ClientContext& context = given != nullptr ? *given : own;
    if (given == nullptr) prepare(context, token);
    return test::Calls::send_on(*stub_, context, payload, format, "up", id, chunk_bytes);
  }

  /// Hierarchies `token`'s tenant holds, as List answers.
  int listed(const std::string& token = kAlice) {
    grpc::ClientContext context;
    prepare(context, token);
    v1::ListRequest request;
    v1::ListResponse response;
    EXPECT_TRUE(stub_->List(&context, request, &response).ok());
    return response.hierarchies_size();
  }

  /// Waits (up to 30 s) until `tenant` has `count` uploads in flight on the server.
  bool wait_for_uploads(const std::string& tenant, int count) {
    const auto end = std::chrono::steady_clock::now() + 30s;
    while (service_->uploads_in_flight(tenant) != count) {
      if (std::chrono::steady_clock::now() > end) return false;
      std::this_thread::sleep_for(5ms);
    }
    return true;
  }

 private:
  Registry registry_;
  std::unique_ptr<MpsService> service_;
  std::unique_ptr<grpc::Server> server_;
  std::unique_ptr<v1::Mps::Stub> stub_;
};

// An upload held open by the test: its header sent, then chunks when the test says.
struct OpenUpload {
  grpc::ClientContext context;
  v1::UploadResponse response;
  std::unique_ptr<grpc::ClientWriter<v1::UploadRequest>> writer;

  OpenUpload(v1::Mps::Stub& stub, const std::string& token, std::uint64_t claimed) {
    Uploads::prepare(context, token);
    writer = stub.Upload(&context, &response);
    v1::UploadRequest header;
    header.mutable_header()->set_name("open");
    header.mutable_header()->set_total_bytes(claimed);
    writer->Write(header);
  }
  bool send(std::string_view bytes) {
    v1::UploadRequest chunk;
    chunk.set_chunk(bytes.data(), bytes.size());
    return writer->Write(chunk);
  }
  grpc::Status finish() {
    writer->WritesDone();
    return writer->Finish();
  }
};

inline v1::ErrorInfo info_of(const grpc::Status& s) {
  v1::RpcStatus status;
  v1::ErrorInfo info;
  if (status.ParseFromString(s.error_details()) && status.details_size() == 1) {
    status.details(0).UnpackTo(&info);
  }
  return info;
}

}  // namespace mps::server
