#pragma once
// The calls mps-load (load.cpp, beside it) and the fault tests make against a server, each with
// a deadline, straight through the generated stub (no client binary in between), returning the
// gRPC status. Header-only: it needs mps_proto and mps_wire.

#include <grpcpp/grpcpp.h>

#include <chrono>
#include <cmath>
#include <memory>
#include <string>
#include <string_view>

#include "mps/point_set.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/codec.h"

namespace mps::test {

class Calls {
 public:
  /// A channel of its own to `address` (plaintext), each call's deadline `timeout_seconds` away,
  /// replies up to `max_receive_bytes`.
  explicit Calls(const std::string& address, double timeout_seconds = 30,
                 int max_receive_bytes = 64 << 20)
      : timeout_(timeout_seconds) {
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(max_receive_bytes);
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);  // a connection of its own
    stub_ = v1::Mps::NewStub(
        grpc::CreateCustomChannel(address, grpc::InsecureChannelCredentials(), args));
  }

  void deadline(grpc::ClientContext& context) const {
    context.set_deadline(std::chrono::system_clock::now() +
                         std::chrono::milliseconds(std::llround(timeout_ * 1000)));
  }
  v1::Mps::Stub& stub() { return *stub_; }

  /// Uploads `points` losslessly (float64 Draco) in chunks of about 1 MiB.
  grpc::Status upload(const PointSet& points, const std::string& name, std::string* id) {
    grpc::ClientContext context;
    deadline(context);
    return upload_on(*stub_, context, points, name, id);
  }

  /// The same upload through any stub, on a context the caller prepared (its deadline, its
  /// metadata: a bearer token, say): for tests that run a server of their own.
  static grpc::Status upload_on(v1::Mps::Stub& stub, grpc::ClientContext& context,
                                const PointSet& points, const std::string& name,
                                std::string* id) {
    return send_on(stub, context,
                   wire::encode_points(points, {.precision = wire::Precision::kFloat64}),
                   v1::PAYLOAD_FORMAT_DRACO, name, id);
  }

  /// An upload of `payload` in `format`, its chunks of at most `chunk_bytes`.
  static grpc::Status send_on(v1::Mps::Stub& stub, grpc::ClientContext& context,
                              const std::string& payload, v1::PayloadFormat format,
                              const std::string& name, std::string* id,
                              std::size_t chunk_bytes = (std::size_t(1) << 20) - 4096) {
    v1::UploadResponse response;
    auto writer = stub.Upload(&context, &response);
    v1::UploadRequest message;
    message.mutable_header()->set_name(name);
    message.mutable_header()->set_format(format);
    message.mutable_header()->set_total_bytes(payload.size());
    bool ok = writer->Write(message);
    for (const std::string_view chunk : wire::split_chunks(payload, chunk_bytes)) {
      if (!ok) break;
      message.set_chunk(chunk.data(), chunk.size());
      ok = writer->Write(message);
    }
    writer->WritesDone();
    const grpc::Status status = writer->Finish();
    if (id != nullptr) *id = response.id();
    return status;
  }

  /// `levels` levels, at least 100 points each; `version` is the one the analysis installed.
  grpc::Status analyze(const std::string& id, std::uint64_t* version = nullptr, int levels = 3) {
    v1::AnalyzeRequest request;
    request.set_id(id);
    request.mutable_options()->set_levels(levels);
    request.mutable_options()->set_min_level_points(100);
    grpc::ClientContext context;
    deadline(context);
    auto reader = stub_->Analyze(&context, request);
    v1::AnalyzeResponse message;
    while (reader->Read(&message)) {
      if (message.has_summary() && version != nullptr) *version = message.summary().version();
    }
    return reader->Finish();
  }

  /// An analysis as `request` asks; its summary into `summary` (when not null).
  grpc::Status analyze(const v1::AnalyzeRequest& request, v1::AnalysisSummary* summary) {
    grpc::ClientContext context;
    deadline(context);
    auto reader = stub_->Analyze(&context, request);
    v1::AnalyzeResponse message;
    while (reader->Read(&message)) {
      if (message.has_summary() && summary != nullptr) *summary = message.summary();
    }
    return reader->Finish();
  }

  grpc::Status edit(const v1::EditRequest& request, std::uint64_t* version = nullptr) {
    grpc::ClientContext context;
    deadline(context);
    v1::EditResponse response;
    const grpc::Status status = stub_->Edit(&context, request, &response);
    if (version != nullptr) *version = response.version();
    return status;
  }

  grpc::Status remove(const std::string& id) {
    v1::DeleteRequest request;
    request.set_id(id);
    grpc::ClientContext context;
    deadline(context);
    v1::DeleteResponse response;
    return stub_->Delete(&context, request, &response);
  }

  grpc::Status info(const std::string& id, v1::HierarchyInfo* out) {
    v1::GetInfoRequest request;
    request.set_id(id);
    grpc::ClientContext context;
    deadline(context);
    return stub_->GetInfo(&context, request, out);
  }

  grpc::Status list(v1::ListResponse* out) {
    v1::ListRequest request;
    request.set_page_size(1000);
    grpc::ClientContext context;
    deadline(context);
    return stub_->List(&context, request, out);
  }

  /// Every level of the current version, lossless (raw float64), as one string of bytes: each
  /// level's index, point count and payload. `version` is the version streamed.
  grpc::Status lossless(const std::string& id, std::string* bytes,
                        std::uint64_t* version = nullptr) {
    v1::StreamLevelsRequest request;
    request.set_id(id);
    request.mutable_quantization()->set_lossless(true);
    request.add_accepted_encodings(v1::LEVEL_ENCODING_RAW_FLOAT64);
    grpc::ClientContext context;
    deadline(context);
    auto reader = stub_->StreamLevels(&context, request);
    v1::StreamLevelsResponse message;
    bytes->clear();
    while (reader->Read(&message)) {
      if (version != nullptr) *version = message.version();
      if (!message.has_chunk()) continue;
      const v1::LevelChunk& chunk = message.chunk();
      if (chunk.chunk_index() == 0) {
        *bytes += "level " + std::to_string(chunk.level()) + " points " +
                  std::to_string(chunk.point_count()) + "\n";
      }
      *bytes += chunk.data();
    }
    return reader->Finish();
  }

 private:
  double timeout_;
  std::unique_ptr<v1::Mps::Stub> stub_;
};

}  // namespace mps::test
