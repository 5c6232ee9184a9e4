// A client that starts a call, says "ready" on stdout once the call is under way, and then does
// nothing until it is killed: the vanishing client of vanished_client_test.cpp.
//
//   vanishing_client ADDRESS upload            header of 8 MiB and one 1 MiB chunk
//   vanishing_client ADDRESS analyze ID        after the first progress message
//   vanishing_client ADDRESS stream ID         lossless, after the first level's first chunk,
//                                              with a receive window too small for the rest
//   vanishing_client ADDRESS follow ID         a followed stream, after the first version's levels

#include <grpcpp/grpcpp.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <memory>
#include <string>

#include "mps/v1/mps.grpc.pb.h"

namespace {

using mps::v1::Mps;

void ready() {
  std::printf("ready\n");
  std::fflush(stdout);
  for (;;) pause();  // until SIGKILL
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 3) {
    std::fprintf(stderr, "usage: vanishing_client ADDRESS upload|analyze|stream|follow [ID]\n");
    return 2;
  }
  const std::string address = argv[1];
  const std::string mode = argv[2];
  const std::string id = argc > 3 ? argv[3] : "";
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(64 << 20);
  // A stream's sender stops once this client's window is full: no window growth, 16 KiB.
  args.SetInt(GRPC_ARG_HTTP2_BDP_PROBE, 0);
  args.SetInt(GRPC_ARG_HTTP2_STREAM_LOOKAHEAD_BYTES, 16 << 10);
  const auto stub =
      Mps::NewStub(grpc::CreateCustomChannel(address, grpc::InsecureChannelCredentials(), args));
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::minutes(5));

  if (mode == "upload") {
    mps::v1::UploadResponse response;
    auto writer = stub->Upload(&context, &response);
    mps::v1::UploadRequest message;
    message.mutable_header()->set_name("vanishing");
    message.mutable_header()->set_total_bytes(8 << 20);
    if (!writer->Write(message)) return 1;
    message.set_chunk(std::string(1 << 20, 'x'));
    if (!writer->Write(message)) return 1;
    ready();
  }
  if (mode == "analyze") {
    mps::v1::AnalyzeRequest request;
    request.set_id(id);
    request.mutable_options()->set_levels(3);
    request.mutable_options()->set_min_level_points(100);
    auto reader = stub->Analyze(&context, request);
    mps::v1::AnalyzeResponse message;
    if (!reader->Read(&message) || !message.has_progress()) return 1;
    ready();
  }
  if (mode == "stream" || mode == "follow") {
    mps::v1::StreamLevelsRequest request;
    request.set_id(id);
    request.set_follow(mode == "follow");
    request.mutable_quantization()->set_lossless(true);
    request.add_accepted_encodings(mps::v1::LEVEL_ENCODING_RAW_FLOAT64);
    request.set_max_chunk_bytes(64 << 10);
    auto reader = stub->StreamLevels(&context, request);
    mps::v1::StreamLevelsResponse message;
    std::uint32_t levels = 0;
    for (;;) {
      if (!reader->Read(&message)) return 1;
      if (message.has_header()) levels = message.header().target_level() + 1;
      if (mode == "stream" && message.has_chunk()) break;
      if (message.has_chunk() && message.chunk().level() + 1 == levels &&
          message.chunk().chunk_index() + 1 == message.chunk().chunk_count()) {
        break;  // the first version's finest level, whole
      }
    }
    ready();
  }
  std::fprintf(stderr, "vanishing_client: unknown mode '%s'\n", mode.c_str());
  return 2;
}
