// The C API of mps_client.h over the generated gRPC stub and mps_wire's StreamAssembler (which
// decodes Draco and raw payloads and synthesizes details with mps_core).
#include "mps_client.h"

#include <grpcpp/grpcpp.h>

#include <chrono>
#include <exception>
#include <fstream>
#include <iterator>
#include <limits>
#include <memory>
#include <new>
#include <string>
#include <vector>

#include "mps/error.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/assembler.h"

struct mps_stream {
  std::shared_ptr<grpc::Channel> channel;
  std::unique_ptr<mps::v1::Mps::Stub> stub;
  grpc::ClientContext context;
  std::unique_ptr<grpc::ClientReader<mps::v1::StreamLevelsResponse>> reader;
  mps::wire::StreamAssembler assembler;
  std::vector<double> positions;  // the level handed out last, as flat arrays
  std::vector<double> normals;
  mps::PointAttributes attributes;            // its attribute channels (issue 26)
  std::vector<std::string> attribute_types;   // their type names, for mps_attribute::type
  int status = 0;
  std::string error;
  bool finished = false;
};

namespace {

int fail(mps_stream* stream, int code, std::string message) {
  stream->status = code;
  stream->error = std::move(message);
  stream->finished = true;
  return code;
}

std::string status_message(const grpc::Status& status) {
  static const char* const kNames[] = {
      "OK", "CANCELLED", "UNKNOWN", "INVALID_ARGUMENT", "DEADLINE_EXCEEDED", "NOT_FOUND",
      "ALREADY_EXISTS", "PERMISSION_DENIED", "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION",
      "ABORTED", "OUT_OF_RANGE", "UNIMPLEMENTED", "INTERNAL", "UNAVAILABLE", "DATA_LOSS",
      "UNAUTHENTICATED"};
  const int code = int(status.error_code());
  const std::string name = code >= 0 && code <= 16 ? kNames[code] : std::to_string(code);
  return name + ": " + status.error_message();
}

bool read_text_file(const char* path, std::string* out) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return false;
  out->assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  return true;
}

// The request the options describe, or an error message.
bool build_request(const char* id, const mps_stream_options& o,
                   mps::v1::StreamLevelsRequest* request, std::string* why) {
  if (o.mode != MPS_MODE_POINTS && o.mode != MPS_MODE_DETAILS) {
    *why = "mode must be MPS_MODE_POINTS or MPS_MODE_DETAILS";
    return false;
  }
  if (!o.lossless && (o.position_bits < 1 || o.position_bits > 20)) {
    *why = "position_bits must be in 1..20 (the server's limit)";
    return false;
  }
  if (o.target_level < -1) {
    *why = "target_level must be -1 (the finest) or a level";
    return false;
  }
  if (o.band_factor_count > 0 && o.band_factors == nullptr) {
    *why = "band_factors is NULL but band_factor_count is not 0";
    return false;
  }
  if (!(o.timeout_seconds > 0)) {
    *why = "timeout_seconds must be positive";
    return false;
  }
  request->set_id(id);
  request->set_start_level(o.start_level);
  if (o.target_level >= 0) request->set_target_level(std::uint32_t(o.target_level));
  request->set_mode(o.mode == MPS_MODE_DETAILS ? mps::v1::TRANSFER_MODE_DETAILS
                                               : mps::v1::TRANSFER_MODE_POINTS);
  request->mutable_quantization()->set_lossless(o.lossless != 0);
  if (!o.lossless) request->mutable_quantization()->set_position_bits(o.position_bits);
  request->set_any_order(o.any_order != 0);
  request->set_version(o.version);
  for (std::size_t i = 0; i < o.band_factor_count; ++i) request->add_band_factors(o.band_factors[i]);
  return true;
}

// The comma-separated selection, as StreamLevelsRequest.attributes (NULL or "": none).
void add_attributes(const char* attributes, mps::v1::StreamLevelsRequest* request) {
  if (attributes == nullptr) return;
  std::string name;
  for (const char* c = attributes;; ++c) {
    if (*c == ',' || *c == '\0') {
      if (!name.empty()) request->add_attributes(name);
      name.clear();
      if (*c == '\0') return;
    } else {
      name += *c;
    }
  }
}

}  // namespace

extern "C" {

int mps_client_api_version(void) { return MPS_CLIENT_API_VERSION; }

void mps_stream_options_init(mps_stream_options* options) {
  if (options == nullptr) return;
  *options = mps_stream_options{};
  options->target_level = -1;
  options->mode = MPS_MODE_POINTS;
  options->position_bits = 14;
  options->timeout_seconds = 60;
}

}  // extern "C"

namespace {

// mps_stream_open and its variants: `attributes` (null: none) as mps_stream_open_with_attributes
// takes them, and with `region` mps_stream_open_region (`box`: x0 y0 z0 x1 y1 z1).
int open_stream(const char* address, const char* id, const mps_stream_options* options,
                const char* attributes, bool region, const double* box, mps_stream** out) {
  if (out == nullptr) return MPS_ERROR_INVALID_ARGUMENT;
  *out = nullptr;
  mps_stream* stream = new (std::nothrow) mps_stream;
  if (stream == nullptr) return 8;  // RESOURCE_EXHAUSTED
  *out = stream;
  try {
    mps_stream_options o;
    mps_stream_options_init(&o);
    if (options != nullptr) o = *options;
    if (address == nullptr || *address == '\0' || id == nullptr) {
      return fail(stream, MPS_ERROR_INVALID_ARGUMENT, "INVALID_ARGUMENT: address and id are required");
    }
    mps::v1::StreamLevelsRequest request;
    std::string why;
    if (!build_request(id, o, &request, &why)) {
      return fail(stream, MPS_ERROR_INVALID_ARGUMENT, "INVALID_ARGUMENT: " + why);
    }
    if (region && box == nullptr) {
      return fail(stream, MPS_ERROR_INVALID_ARGUMENT, "INVALID_ARGUMENT: box is NULL");
    }
    if (region) {
      // The server checks the numbers (finite, min <= max): INVALID_ARGUMENT from the stream.
      mps::v1::BoundingBox* b = request.mutable_region()->mutable_box();
      b->mutable_min()->set_x(box[0]);
      b->mutable_min()->set_y(box[1]);
      b->mutable_min()->set_z(box[2]);
      b->mutable_max()->set_x(box[3]);
      b->mutable_max()->set_y(box[4]);
      b->mutable_max()->set_z(box[5]);
    }
    add_attributes(attributes, &request);
    std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::InsecureChannelCredentials();
    if (o.ca_file != nullptr) {
      grpc::SslCredentialsOptions ssl;
      if (!read_text_file(o.ca_file, &ssl.pem_root_certs)) {
        return fail(stream, MPS_ERROR_INVALID_ARGUMENT,
                    std::string("INVALID_ARGUMENT: cannot read ca_file '") + o.ca_file + "'");
      }
      credentials = grpc::SslCredentials(ssl);
    }
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(8 << 20);
    stream->channel = grpc::CreateCustomChannel(address, credentials, args);
    stream->stub = mps::v1::Mps::NewStub(stream->channel);
    stream->context.set_deadline(
        std::chrono::system_clock::now() +
        std::chrono::microseconds(static_cast<long long>(o.timeout_seconds * 1e6)));
    if (o.token != nullptr) stream->context.AddMetadata("authorization", std::string("Bearer ") + o.token);
    // Routing for replicas behind a proxy that hashes on the hierarchy (see README, Scale-out).
    stream->context.AddMetadata("mps-hierarchy", id);
    stream->reader = stream->stub->StreamLevels(&stream->context, request);
    return 0;
  } catch (const std::exception& e) {
    return fail(stream, 13, std::string("INTERNAL: ") + e.what());
  }
}

// Hands `received` out as `*level`: the stream keeps its arrays (and its attribute channels)
// until the next level or the stream's end.
void hand_out(mps_stream* stream, mps::wire::ReceivedLevel&& received, mps_level* level) {
  const mps::PointSet& points = received.points;
  stream->positions.resize(3 * points.size());
  for (std::size_t i = 0; i < points.size(); ++i) {
    for (int k = 0; k < 3; ++k) stream->positions[3 * i + std::size_t(k)] = points.positions[i][k];
  }
  stream->normals.resize(3 * points.normals.size());
  for (std::size_t i = 0; i < points.normals.size(); ++i) {
    for (int k = 0; k < 3; ++k) stream->normals[3 * i + std::size_t(k)] = points.normals[i][k];
  }
  *level = mps_level{};
  level->level = std::uint32_t(received.level);
  level->version = received.version;
  level->point_count = points.size();
  level->positions = stream->positions.data();
  level->normals = points.has_normals() ? stream->normals.data() : nullptr;
  level->payload_bytes = received.payload_bytes;
  level->client_synthesis_ms = received.client_synthesis_ms;
  stream->attributes = std::move(received.points.attributes);
  stream->attribute_types.clear();
  for (const mps::PointAttribute& a : stream->attributes) {
    stream->attribute_types.emplace_back(mps::attribute_type_name(a.type));
  }
}

}  // namespace

extern "C" {

int mps_stream_open(const char* address, const char* id, const mps_stream_options* options,
                    mps_stream** out) {
  return open_stream(address, id, options, nullptr, false, nullptr, out);
}

int mps_stream_open_region(const char* address, const char* id, const mps_stream_options* options,
                           const double box[6], const char* attributes, mps_stream** out) {
  return open_stream(address, id, options, attributes, true, box, out);
}

int mps_stream_open_with_attributes(const char* address, const char* id,
                                    const mps_stream_options* options, const char* attributes,
                                    mps_stream** out) {
  return open_stream(address, id, options, attributes, false, nullptr, out);
}

int mps_stream_next(mps_stream* stream, mps_level* level) {
  if (stream == nullptr || level == nullptr) return -1;
  if (stream->finished) return stream->status == 0 ? 0 : -1;
  if (!stream->reader) {  // a decoder (mps_decoder_open) has no call to read
    fail(stream, MPS_ERROR_INVALID_ARGUMENT,
         "INVALID_ARGUMENT: a decoder has no call; feed it with mps_decoder_add");
    return -1;
  }
  try {
    mps::v1::StreamLevelsResponse message;
    while (stream->reader->Read(&message)) {
      std::optional<mps::wire::ReceivedLevel> received = stream->assembler.add(message);
      if (!received) continue;
      hand_out(stream, std::move(*received), level);
      return 1;
    }
    const grpc::Status status = stream->reader->Finish();
    stream->reader.reset();
    if (!status.ok()) {
      fail(stream, int(status.error_code()), status_message(status));
      return -1;
    }
    stream->finished = true;
    return 0;
  } catch (const mps::InvalidInput& e) {
    stream->context.TryCancel();
    fail(stream, MPS_ERROR_DATA_LOSS, std::string("DATA_LOSS: ") + e.what());
    return -1;
  } catch (const std::exception& e) {
    stream->context.TryCancel();
    fail(stream, 13, std::string("INTERNAL: ") + e.what());
    return -1;
  }
}

int mps_decoder_open(mps_stream** out) {
  if (out == nullptr) return MPS_ERROR_INVALID_ARGUMENT;
  *out = new (std::nothrow) mps_stream;
  return *out == nullptr ? 8 : 0;  // RESOURCE_EXHAUSTED
}

int mps_decoder_add(mps_stream* decoder, const void* message, size_t size, mps_level* level) {
  if (decoder == nullptr || level == nullptr) return -1;
  if (decoder->finished) return -1;  // only an error finishes a decoder
  if (decoder->reader || decoder->stub) {
    fail(decoder, MPS_ERROR_INVALID_ARGUMENT,
         "INVALID_ARGUMENT: a stream with a call is read with mps_stream_next");
    return -1;
  }
  if ((message == nullptr && size > 0) || size > std::size_t(std::numeric_limits<int>::max())) {
    fail(decoder, MPS_ERROR_INVALID_ARGUMENT, "INVALID_ARGUMENT: no message, or one over 2 GiB");
    return -1;
  }
  try {
    mps::v1::StreamLevelsResponse parsed;
    if (!parsed.ParseFromArray(message, int(size))) {
      fail(decoder, MPS_ERROR_DATA_LOSS,
           "DATA_LOSS: the message does not parse as an mps.v1.StreamLevelsResponse");
      return -1;
    }
    std::optional<mps::wire::ReceivedLevel> received = decoder->assembler.add(parsed);
    if (!received) return 0;
    hand_out(decoder, std::move(*received), level);
    return 1;
  } catch (const mps::InvalidInput& e) {
    fail(decoder, MPS_ERROR_DATA_LOSS, std::string("DATA_LOSS: ") + e.what());
    return -1;
  } catch (const std::exception& e) {
    fail(decoder, 13, std::string("INTERNAL: ") + e.what());
    return -1;
  }
}

int mps_stream_status(const mps_stream* stream) {
  return stream == nullptr ? MPS_ERROR_INVALID_ARGUMENT : stream->status;
}

const char* mps_stream_error(const mps_stream* stream) {
  return stream == nullptr ? "INVALID_ARGUMENT: no stream" : stream->error.c_str();
}

size_t mps_stream_attribute_count(const mps_stream* stream) {
  return stream == nullptr ? 0 : stream->attributes.size();
}

int mps_stream_attribute(const mps_stream* stream, size_t k, mps_attribute* out) {
  if (stream == nullptr || out == nullptr || k >= stream->attributes.size()) {
    return MPS_ERROR_INVALID_ARGUMENT;
  }
  const mps::PointAttribute& a = stream->attributes[k];
  out->name = a.name.c_str();
  out->type = stream->attribute_types[k].c_str();
  out->components = std::uint32_t(a.components);
  out->values = a.values.data();
  return 0;
}

void mps_stream_close(mps_stream* stream) {
  if (stream == nullptr) return;
  if (stream->reader) {
    stream->context.TryCancel();
    stream->reader->Finish();  // returns at once once cancelled
  }
  delete stream;
}

}  // extern "C"
