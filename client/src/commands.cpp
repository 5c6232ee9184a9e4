#include "commands.h"

#include <grpcpp/grpcpp.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <iterator>
#include <map>
#include <memory>
#include <sstream>
#include <thread>

#include "generate.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "json.h"
#include "mps/error.h"
#include "mps/io.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/assembler.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "render.h"

namespace mps::client {
namespace {

using Clock = std::chrono::steady_clock;
namespace fs = std::filesystem;

double ms_since(Clock::time_point start) {
  return std::chrono::duration<double, std::milli>(Clock::now() - start).count();
}

const char* code_name(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK: return "OK";
    case grpc::StatusCode::CANCELLED: return "CANCELLED";
    case grpc::StatusCode::UNKNOWN: return "UNKNOWN";
    case grpc::StatusCode::INVALID_ARGUMENT: return "INVALID_ARGUMENT";
    case grpc::StatusCode::DEADLINE_EXCEEDED: return "DEADLINE_EXCEEDED";
    case grpc::StatusCode::NOT_FOUND: return "NOT_FOUND";
    case grpc::StatusCode::ALREADY_EXISTS: return "ALREADY_EXISTS";
    case grpc::StatusCode::PERMISSION_DENIED: return "PERMISSION_DENIED";
    case grpc::StatusCode::RESOURCE_EXHAUSTED: return "RESOURCE_EXHAUSTED";
    case grpc::StatusCode::FAILED_PRECONDITION: return "FAILED_PRECONDITION";
    case grpc::StatusCode::ABORTED: return "ABORTED";
    case grpc::StatusCode::OUT_OF_RANGE: return "OUT_OF_RANGE";
    case grpc::StatusCode::UNIMPLEMENTED: return "UNIMPLEMENTED";
    case grpc::StatusCode::INTERNAL: return "INTERNAL";
    case grpc::StatusCode::UNAVAILABLE: return "UNAVAILABLE";
    case grpc::StatusCode::DATA_LOSS: return "DATA_LOSS";
    case grpc::StatusCode::UNAUTHENTICATED: return "UNAUTHENTICATED";
    default: return "UNKNOWN";
  }
}

void check(const grpc::Status& status) {
  if (!status.ok()) {
    throw CommandError(std::string(code_name(status.error_code())) + ": " +
                       status.error_message());
  }
}

std::string read_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw CommandError("cannot open '" + path + "'");
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}

// Plaintext, or TLS (--tls, --ca; --cert and --key for mutual TLS).
std::shared_ptr<grpc::ChannelCredentials> channel_credentials(const GlobalOptions& g) {
  if (g.cert.empty() != g.key.empty()) throw CommandError("--cert and --key go together");
  if (!g.tls && g.ca.empty() && g.cert.empty()) return grpc::InsecureChannelCredentials();
  // Empty roots: gRPC's default, $GRPC_DEFAULT_SSL_ROOTS_FILE_PATH or its roots.pem.
  grpc::SslCredentialsOptions options;
  if (!g.ca.empty()) options.pem_root_certs = read_file(g.ca);
  if (!g.cert.empty()) {
    options.pem_cert_chain = read_file(g.cert);
    options.pem_private_key = read_file(g.key);
  }
  return grpc::SslCredentials(options);
}

// Whether a failed call may be tried again: the server could not be reached, or the connection
// went away mid-call. Every error mps-server answers itself carries an ErrorInfo in its details;
// an INTERNAL or UNKNOWN without one came from the transport (a proxy whose replica died while it
// relayed the call), not from a server's judgement of the request.
bool transient(const grpc::Status& status) {
  switch (status.error_code()) {
    case grpc::StatusCode::UNAVAILABLE: return true;
    case grpc::StatusCode::INTERNAL:
    case grpc::StatusCode::UNKNOWN: return status.error_details().empty();
    default: return false;
  }
}

// The metadata that names the hierarchy of a call, for a router in front of several replicas
// (nginx: hash $http_mps_hierarchy consistent): a model's calls go to the replica that holds it.
constexpr const char* kHierarchyHeader = "mps-hierarchy";

// One channel per process; every call gets its own context with the global deadline, with a
// token its authorization, and the hierarchy it names as metadata.
class Connection {
 public:
  explicit Connection(const GlobalOptions& g) : timeout_(g.timeout_seconds), retries_(g.retries) {
    if (!g.token.empty()) {
      // gRPC sends only printable ASCII in a text header; say so instead of failing the call.
      for (const char c : g.token) {
        if (c <= ' ' || c > '~') {
          throw CommandError("the token (--token or $MPS_TOKEN) must be printable ASCII without "
                             "spaces");
        }
      }
      authorization_ = "Bearer " + g.token;
    }
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(8 << 20);
    channel_ = grpc::CreateCustomChannel(g.server, channel_credentials(g), args);
    stub_ = v1::Mps::NewStub(channel_);
  }
  v1::Mps::Stub& stub() { return *stub_; }
  std::shared_ptr<grpc::Channel> channel() { return channel_; }
  /// A context for one call: the deadline, and `id` (when the call names a hierarchy) as the
  /// mps-hierarchy header.
  std::unique_ptr<grpc::ClientContext> context(const std::string& id = {}) const {
    auto context = std::make_unique<grpc::ClientContext>();
    context->set_deadline(std::chrono::system_clock::now() +
                          std::chrono::microseconds(static_cast<long long>(timeout_ * 1e6)));
    if (!authorization_.empty()) context->AddMetadata("authorization", authorization_);
    if (!id.empty()) context->AddMetadata(kHierarchyHeader, id);
    return context;
  }

  /// Whether a call that failed with `status` after `attempt` retries may be tried again; if so,
  /// says so on stderr and waits the backoff first.
  bool retry(const grpc::Status& status, int attempt) {
    if (!transient(status) || attempt >= retries_) return false;
    const auto wait = std::chrono::milliseconds(100 << std::min(attempt, 6));
    std::cerr << "mps: " << code_name(status.error_code()) << ": " << status.error_message()
              << "; retrying in " << wait.count() << " ms (" << attempt + 1 << " of " << retries_
              << ")\n";
    std::this_thread::sleep_for(wait);
    ++retried_;
    return true;
  }
  /// Runs one unary call (`call(context)`) until it succeeds, fails for good, or the retries are
  /// spent; returns its last status.
  template <typename Call>
  grpc::Status with_retries(const std::string& id, Call&& call) {
    for (int attempt = 0;; ++attempt) {
      auto context = this->context(id);
      const grpc::Status status = call(context.get());
      if (status.ok() || !retry(status, attempt)) return status;
    }
  }
  /// Retries made so far (shown as "retries" in --json output).
  int retried() const { return retried_; }

 private:
  double timeout_;
  int retries_;
  int retried_ = 0;
  std::string authorization_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::Mps::Stub> stub_;
};

// The wall clock, ms since the epoch (when an answer was in hand).
long long unix_ms() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

void write_file(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary);
  out.write(bytes.data(), std::streamsize(bytes.size()));
  if (!out) throw CommandError("cannot write '" + path + "'");
}

std::string lower_extension(const std::string& path) {
  std::string ext = fs::path(path).extension().string();
  for (char& c : ext) c = char(std::tolower(static_cast<unsigned char>(c)));
  return ext;
}

void print(const GlobalOptions& g, const Json& json, const std::string& text) {
  if (g.json) {
    std::cout << json.dump() << std::endl;
  } else {
    std::cout << text << std::flush;
  }
}

// What a call that makes a version (edit, scale, revert) prints: as JSON its id, the new version,
// `fields` and when it was answered; as text "ID version V" and `text`.
void print_new_version(const GlobalOptions& g, const std::string& id, std::uint64_t version,
                       const Json::Object& fields, const std::string& text) {
  Json json = Json::object();
  json.set("id", id).set("version", version);
  for (const auto& [key, value] : fields) json.set(key, value);
  json.set("answered_unix_ms", unix_ms());
  print(g, json, id + " version " + std::to_string(version) + text + "\n");
}

std::string human_bytes(double bytes) {
  char buf[32];
  if (bytes >= 1 << 20) {
    std::snprintf(buf, sizeof buf, "%.2f MiB", bytes / (1 << 20));
  } else if (bytes >= 1 << 10) {
    std::snprintf(buf, sizeof buf, "%.1f KiB", bytes / (1 << 10));
  } else {
    std::snprintf(buf, sizeof buf, "%.0f B", bytes);
  }
  return buf;
}

}  // namespace

Json outcomes_json(const v1::OutcomeCounts& c) {
  Json out = Json::object();
#define MPS_OUTCOME_JSON(name) out.set(#name, c.name());
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_JSON)
#undef MPS_OUTCOME_JSON
  return out;
}

namespace {

Json box_json(const v1::BoundingBox& box) {  // min x y z, max x y z
  Json out = Json::array();
  for (const v1::Vector3& v : {box.min(), box.max()}) out.push(v.x()).push(v.y()).push(v.z());
  return out;
}

Json numbers_json(const google::protobuf::RepeatedField<std::uint64_t>& values) {
  Json out = Json::array();
  for (const std::uint64_t v : values) out.push(v);
  return out;
}

/// A tiled analysis's tiles: each one's cell (depth, x, y, z), boxes, points per level (coarsest
/// first) and the server that analysed it.
Json tiles_json(const v1::AnalysisSummary& summary) {
  Json tiles = Json::array();
  for (const v1::TileSummary& t : summary.tiles()) {
    google::protobuf::RepeatedField<std::uint64_t> cell;
    for (const std::uint32_t c : {t.depth(), t.x(), t.y(), t.z()}) cell.Add(c);
    tiles.push(Json::object()
                   .set("cell", numbers_json(cell))
                   .set("box", box_json(t.box()))
                   .set("bounds", box_json(t.bounds()))
                   .set("points", numbers_json(t.points()))
                   .set("analysed_by", t.analysed_by()));
  }
  return tiles;
}

std::string tiles_text(const v1::AnalysisSummary& summary) {
  if (summary.tiles_size() == 0) return {};
  std::size_t finest = 0;
  for (const v1::TileSummary& t : summary.tiles()) {
    finest += t.points_size() > 0 && t.points(t.points_size() - 1) > 0;
  }
  return "  tiles: " + std::to_string(summary.tiles_size()) + " (" + std::to_string(finest) +
         " on the finest level, target " + std::to_string(summary.tile_points()) +
         " points); details and normals recomputed over a wider context " +
         std::to_string(summary.recomputed_wider()) + ", over their whole level " +
         std::to_string(summary.recomputed_whole()) + "; tile jobs " +
         std::to_string(summary.tile_jobs()) + " (" + std::to_string(summary.tile_jobs_reused()) +
         " reused)\n";
}

Json info_json(const v1::HierarchyInfo& info) {
  Json levels = Json::array();
  for (const auto& l : info.levels()) {
    levels.push(Json::object().set("level", l.level()).set("points", l.points()));
  }
  Json factors = Json::array();
  for (double f : info.band_factors()) factors.push(f);
  Json bbox = Json::array();  // min x y z, max x y z
  for (const v1::Vector3& v : {info.bounding_box().min(), info.bounding_box().max()}) {
    bbox.push(v.x()).push(v.y()).push(v.z());
  }
  Json out = Json::object()
                 .set("id", info.id())
                 .set("name", info.name())
                 .set("version", info.version())
                 .set("oldest_version", info.oldest_version())
                 .set("input_points", info.input_points())
                 .set("input_has_normals", info.input_has_normals())
                 .set("levels", std::move(levels))
                 .set("anchor_level", info.anchor_level())
                 .set("band_factors", std::move(factors))
                 .set("band_scaling_scales_attributes", info.band_scaling_scales_attributes())
                 .set("structure_bytes", info.structure_bytes())
                 .set("held_bytes", info.held_bytes())
                 .set("stored_bytes", info.stored_bytes())
                 .set("bbox", std::move(bbox));
  if (info.has_analysis()) {
    out.set("outcomes", outcomes_json(info.analysis().totals()));
    out.set("tiles", tiles_json(info.analysis()));
    // Issue 27: what the change that made this version's analysis added and removed.
    out.set("points_added", info.analysis().points_added());
    out.set("points_removed", info.analysis().points_removed());
    out.set("tile_jobs", info.analysis().tile_jobs());
    out.set("tile_jobs_reused", info.analysis().tile_jobs_reused());
  }
  if (!info.damage().empty()) out.set("damage", info.damage());
  if (info.attributes_size() > 0) {
    Json attributes = Json::array();
    for (const v1::AttributeSummary& a : info.attributes()) {
      attributes.push(Json::object()
                          .set("name", a.name())
                          .set("type", a.type())
                          .set("components", a.components()));
    }
    out.set("attributes", std::move(attributes));
  }
  return out;
}

std::string info_text(const v1::HierarchyInfo& info) {
  std::ostringstream s;
  s << info.id() << "  " << (info.name().empty() ? "-" : printable(info.name())) << "  version "
    << info.version() << "  input " << info.input_points() << " points";
  if (info.levels_size() > 0) {
    s << "  levels";
    for (const auto& l : info.levels()) s << " " << l.points();
    s << "  anchor " << info.anchor_level() << "  structure "
      << human_bytes(double(info.structure_bytes()));
    if (info.oldest_version() != 0) s << "  versions held from " << info.oldest_version();
  } else {
    s << "  (not analysed)";
  }
  if (info.attributes_size() > 0) {
    s << "  attributes";
    for (const v1::AttributeSummary& a : info.attributes()) {
      s << " " << printable(a.name()) << " " << printable(a.type());
      if (a.components() > 1) s << "x" << a.components();
    }
  }
  if (!info.damage().empty()) s << "  DAMAGED: " << printable(info.damage());
  s << "\n";
  if (info.has_analysis()) s << tiles_text(info.analysis());
  if (info.has_analysis() &&
      (info.analysis().points_added() > 0 || info.analysis().points_removed() > 0)) {
    s << "  change: +" << info.analysis().points_added() << " -"
      << info.analysis().points_removed() << " points (add / erase)\n";
  }
  return s.str();
}

// --attributes: "positions,normals" is the request of before, "positions" positions_only;
// any other list goes as StreamLevelsRequest.attributes.
void set_attributes(const TransferOptions& t, v1::StreamLevelsRequest& request) {
  std::vector<std::string> names;
  std::stringstream list(t.attributes);
  for (std::string name; std::getline(list, name, ',');) {
    if (!name.empty()) names.push_back(name);
  }
  std::vector<std::string> sorted = names;
  std::sort(sorted.begin(), sorted.end());
  sorted.erase(std::unique(sorted.begin(), sorted.end()), sorted.end());
  request.set_attribute_bits(t.attribute_bits);
  if (sorted == std::vector<std::string>{"normals", "positions"}) return;
  if (sorted == std::vector<std::string>{"positions"}) {
    if (t.mode != "points") {
      throw CommandError("--attributes positions needs --mode points (details mode "
                         "synthesizes from normals)");
    }
    request.set_positions_only(true);
    return;
  }
  // Positions always travel: a list without them (or all) is a mistake, not a request.
  if (std::find(sorted.begin(), sorted.end(), "positions") == sorted.end() &&
      std::find(sorted.begin(), sorted.end(), "all") == sorted.end()) {
    throw CommandError("--attributes must name positions (or be all), got '" + t.attributes + "'");
  }
  for (const std::string& name : names) request.add_attributes(name);
}

v1::StreamLevelsRequest stream_request(const std::string& id, int start, int target,
                                       const TransferOptions& t) {
  v1::StreamLevelsRequest request;
  request.set_id(id);
  request.set_version(t.version);
  request.set_any_order(t.any_order);
  request.set_start_level(std::uint32_t(std::max(0, start)));
  if (target >= 0) request.set_target_level(std::uint32_t(target));
  if (t.mode == "points") {
    request.set_mode(v1::TRANSFER_MODE_POINTS);
  } else if (t.mode == "details") {
    request.set_mode(v1::TRANSFER_MODE_DETAILS);
  } else {
    throw CommandError("--mode must be points or details, got '" + t.mode + "'");
  }
  request.mutable_quantization()->set_lossless(t.lossless);
  if (!t.lossless) request.mutable_quantization()->set_position_bits(t.bits);
  request.mutable_quantization()->set_spacing_relative(t.spacing_bits);
  for (double f : t.scale) request.add_band_factors(f);
  set_attributes(t, request);
  // Draco is the default (an empty list); raw floats for points, details stay details.
  if (t.encoding == "raw32" || t.encoding == "raw64") {
    request.add_accepted_encodings(t.encoding == "raw64" ? v1::LEVEL_ENCODING_RAW_FLOAT64
                                                         : v1::LEVEL_ENCODING_RAW_FLOAT32);
    request.add_accepted_encodings(v1::LEVEL_ENCODING_DETAILS);
  } else if (t.encoding != "draco") {
    throw CommandError("--encoding must be draco, raw32 or raw64, got '" + t.encoding + "'");
  }
  return request;
}

// --box x0,y0,z0,x1,y1,z1 as StreamLevelsRequest.region (the server checks the numbers).
void set_region_box(v1::StreamLevelsRequest& request, const std::vector<double>& box) {
  if (box.size() != 6) {
    throw CommandError("--box takes 6 numbers x0,y0,z0,x1,y1,z1, got " +
                       std::to_string(box.size()));
  }
  v1::BoundingBox* b = request.mutable_region()->mutable_box();
  wire::to_proto(Vec3(box[0], box[1], box[2]), b->mutable_min());
  wire::to_proto(Vec3(box[3], box[4], box[5]), b->mutable_max());
}

// --spacing, --camera and --budget as StreamLevelsRequest.detail (the server checks them).
void set_level_of_detail(v1::StreamLevelsRequest& request, const StreamOptions& o) {
  if (o.spacing == 0 && o.camera.empty()) {
    if (o.budget != 0) throw CommandError("--budget needs --spacing or --camera");
    return;
  }
  v1::StreamLevelOfDetail* d = request.mutable_detail();
  d->set_target_spacing(o.spacing);
  d->set_point_budget(o.budget);
  if (o.camera.empty()) return;
  if (o.camera.size() != 6) {
    throw CommandError("--camera takes 6 numbers x,y,z,fov_degrees,viewport_height_px,"
                       "max_error_px, got " + std::to_string(o.camera.size()));
  }
  wire::to_proto(Vec3(o.camera[0], o.camera[1], o.camera[2]), d->mutable_camera_position());
  d->set_vertical_fov_degrees(o.camera[3]);
  if (!(o.camera[4] >= 1 && o.camera[4] <= 1e6)) {
    throw CommandError("--camera's viewport height must be 1..1000000 pixels");
  }
  d->set_viewport_height_px(std::uint32_t(o.camera[4]));
  d->set_max_screen_error_px(o.camera[5]);
}

const char* encoding_name(v1::LevelEncoding encoding) {
  switch (encoding) {
    case v1::LEVEL_ENCODING_DRACO: return "draco";
    case v1::LEVEL_ENCODING_DETAILS: return "details";
    case v1::LEVEL_ENCODING_RAW_FLOAT32: return "raw32";
    case v1::LEVEL_ENCODING_RAW_FLOAT64: return "raw64";
    default: return "unknown";
  }
}

v1::AffineTransform affine_transform(const std::vector<double>& row_major) {
  Affine3x4 m;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) m(r, c) = row_major[std::size_t(4 * r + c)];
  }
  v1::AffineTransform out;
  wire::to_proto(m, &out);
  return out;
}

int finest_level(Connection& connection, const std::string& id, std::uint64_t version = 0) {
  v1::GetInfoRequest request;
  request.set_id(id);
  request.set_version(version);
  v1::HierarchyInfo info;
  check(connection.with_retries(id, [&](grpc::ClientContext* context) {
    return connection.stub().GetInfo(context, request, &info);
  }));
  if (info.levels_size() == 0) {
    throw CommandError("FAILED_PRECONDITION: hierarchy '" + id + "' is not analysed yet");
  }
  return info.levels_size() - 1;
}

// Whether the hierarchy's points carry a colour channel (HierarchyInfo.attributes).
bool has_colour(Connection& connection, const std::string& id, std::uint64_t version) {
  v1::GetInfoRequest request;
  request.set_id(id);
  request.set_version(version);
  v1::HierarchyInfo info;
  check(connection.with_retries(id, [&](grpc::ClientContext* context) {
    return connection.stub().GetInfo(context, request, &info);
  }));
  for (const v1::AttributeSummary& a : info.attributes()) {
    if (a.name() == kColorAttribute) return true;
  }
  return false;
}

// Writes a point set by extension: .ply (float64 when lossless) or .drc (float32 when lossless,
// else quantized). Never float64 Draco: Debian's draco_decoder (1.5.5) writes no valid PLY from
// float64 attributes.
void write_points(const std::string& path, const PointSet& points, const TransferOptions& t) {
  const std::string ext = lower_extension(path);
  if (ext == ".ply") {
    PlyWriteOptions options;
    options.double_precision = t.lossless;
    write_ply(path, points, options);
  } else if (ext == ".drc") {
    wire::PointEncoding encoding;
    encoding.precision = t.lossless ? wire::Precision::kFloat32 : wire::Precision::kQuantized;
    encoding.position_bits = int(t.bits);
    // The level's attribute channels as COLOR and GENERIC attributes (8-bit colour exact).
    for (const PointAttribute& a : points.attributes) encoding.attributes.push_back(a.name);
    encoding.attribute_bits = int(t.attribute_bits);
    write_file(path, wire::encode_points(points, encoding));
  } else {
    throw CommandError("--out must end in .ply or .drc, got '" + path + "'");
  }
}

}  // namespace

namespace {

// The payload of an upload (or of a scan added to a hierarchy) of `o.file`, its format set in
// `header`.
std::string upload_payload(const UploadOptions& o, v1::UploadHeader& header) {
  const std::string ext = lower_extension(o.file);
  std::string payload;
  // A .drc file with COLOR or GENERIC attributes goes as PLY like any other file with attributes
  // (the server reads Draco uploads' positions and normals only); without them, unchanged.
  bool drc_with_attributes = false;
  if (ext == ".drc" && !o.raw) {
    try {
      drc_with_attributes = read_point_set(o.file).has_attributes();
    } catch (const std::exception&) {
      // Sent as it is: the server's (or read_file's) reason for refusing it is the one given.
    }
  }
  if ((ext == ".drc" && !drc_with_attributes) || (o.raw && ext == ".ply")) {
    payload = read_file(o.file);
    header.set_format(ext == ".drc" ? v1::PAYLOAD_FORMAT_DRACO : v1::PAYLOAD_FORMAT_PLY);
  } else if (o.raw) {
    throw CommandError("--raw needs a .ply or .drc file");
  } else {
    const PointSet points = read_point_set(o.file);
    if (points.has_attributes()) {
      // The wire's Draco point payload carries positions and normals only: an input with
      // attributes (colour, intensity) goes as binary PLY, lossless, so that they travel.
      payload = encode_ply(points, {.binary = true});
      header.set_format(v1::PAYLOAD_FORMAT_PLY);
    } else {
      wire::PointEncoding encoding;
      encoding.precision = o.bits > 0 ? wire::Precision::kQuantized : wire::Precision::kFloat32;
      encoding.position_bits = o.bits > 0 ? o.bits : 14;
      payload = wire::encode_points(points, encoding);
      header.set_format(v1::PAYLOAD_FORMAT_DRACO);
    }
  }
  header.set_total_bytes(payload.size());
  return payload;
}

// Sends `header`, then `payload` in chunks, on an Upload or AddPoints stream; the call's status.
grpc::Status send_upload(grpc::ClientWriter<v1::UploadRequest>& writer,
                         const v1::UploadHeader& header, const std::string& payload) {
  v1::UploadRequest message;
  *message.mutable_header() = header;
  bool ok = writer.Write(message);
  // 1 MiB less room for the framing: the message fits the smallest --max-message-mb (1).
  for (const std::string_view chunk : wire::split_chunks(payload, (std::size_t(1) << 20) - 4096)) {
    if (!ok) break;
    message.set_chunk(chunk.data(), chunk.size());
    ok = writer.Write(message);
  }
  writer.WritesDone();
  return writer.Finish();
}

}  // namespace

int run_upload(const GlobalOptions& g, const UploadOptions& o) {
  v1::UploadHeader header;
  header.set_name(o.name.empty() ? fs::path(o.file).stem().string() : o.name);
  const std::string payload = upload_payload(o, header);
  Connection connection(g);
  auto context = connection.context();
  v1::UploadResponse response;
  auto writer = connection.stub().Upload(context.get(), &response);
  check(send_upload(*writer, header, payload));
  print(g,
        Json::object()
            .set("id", response.id())
            .set("version", 0)
            .set("points", response.points())
            .set("has_normals", response.has_normals())
            .set("bytes", response.bytes_received()),
        response.id() + "\n");
  if (!g.json) {
    std::cerr << "uploaded " << response.points() << " points ("
              << human_bytes(double(response.bytes_received())) << ") as " << response.id()
              << "\n";
  }
  return 0;
}

int run_analyze(const GlobalOptions& g, const AnalyzeOptions& o) {
  v1::AnalyzeRequest request;
  request.set_id(o.id);
  v1::AnalysisOptions* options = request.mutable_options();
  options->set_levels(o.levels);
  options->set_coarsest_points(o.coarsest);
  options->set_min_level_points(o.min_points);
  options->set_mls_k(o.k);
  options->set_tile_points(o.tile_points);
  if (o.scaling == "none") options->set_scaling(v1::DETAIL_SCALING_NONE);
  else if (o.scaling == "area") options->set_scaling(v1::DETAIL_SCALING_AREA);
  else if (o.scaling == "length") options->set_scaling(v1::DETAIL_SCALING_LENGTH);
  else throw CommandError("--scaling must be none, area or length");
  if (o.variant == "exact") options->set_variant(v1::SYNTHESIS_VARIANT_EXACT);
  else if (o.variant == "fast") options->set_variant(v1::SYNTHESIS_VARIANT_FAST);
  else throw CommandError("--variant must be exact or fast");

  Connection connection(g);
  const bool bar = !g.json && isatty(STDERR_FILENO);
  v1::AnalyzeResponse message;
  v1::AnalysisSummary summary;
  bool have_summary = false;
  // An analysis whose replica went away is asked for again: another replica runs it (the store
  // lets one replica at a time analyse a hierarchy, and a dead one's claim goes with it).
  for (int attempt = 0;; ++attempt) {
    auto context = connection.context(o.id);
    auto reader = connection.stub().Analyze(context.get(), request);
    while (reader->Read(&message)) {
      if (message.has_progress() && bar) {
        const auto& p = message.progress();
        const int width = 30;
        const int filled = std::clamp(int(p.fraction() * width + 0.5), 0, width);
        std::fprintf(stderr, "\r[%s%s] %3.0f%%  %-12s level %d ",
                     std::string(filled, '#').c_str(), std::string(width - filled, ' ').c_str(),
                     100 * p.fraction(), p.stage().c_str(), p.level());
        if (p.tiles() > 0) {
          std::fprintf(stderr, "tile %llu of %llu ", (unsigned long long)(p.tiles_done() + 1),
                       (unsigned long long)p.tiles());
        }
        std::fflush(stderr);
      } else if (message.has_summary()) {
        summary = message.summary();
        have_summary = true;
      }
    }
    if (bar) std::fprintf(stderr, "\r%*s\r", 70, "");
    const grpc::Status status = reader->Finish();
    if (status.ok() || have_summary || !connection.retry(status, attempt)) {
      check(status);
      break;
    }
  }
  if (!have_summary) throw CommandError("INTERNAL: the analysis ended without a summary");

  Json levels = Json::array();
  std::ostringstream text;
  text << summary.id() << " version " << summary.version() << ": " << summary.levels_size()
       << " levels in " << wire::seconds(summary.total_duration()) << " s\n";
  for (const auto& l : summary.levels()) {
    levels.push(Json::object()
                    .set("level", l.level())
                    .set("points", l.points())
                    .set("failing_neighbourhoods", l.failing_neighbourhoods())
                    .set("outcomes", outcomes_json(l.outcomes())));
    text << "  level " << l.level() << ": " << l.points() << " points";
    if (l.outcomes().corrected() > 0) text << ", " << l.outcomes().corrected() << " corrected";
    if (l.failing_neighbourhoods() > 0) {
      text << ", " << l.failing_neighbourhoods() << " failing neighbourhoods";
    }
    text << "\n";
  }
  Json stages = Json::array();
  for (const auto& s : summary.stages()) {
    stages.push(
        Json::object().set("stage", s.stage()).set("seconds", wire::seconds(s.duration())));
  }
  text << "  structure " << human_bytes(double(summary.structure_bytes())) << " for input "
       << human_bytes(double(summary.input_bytes())) << "; outside triangle "
       << summary.totals().outside_triangle() << ", corrected " << summary.totals().corrected()
       << "\n  depth: " << summary.depth() << "\n" << tiles_text(summary);
  print(g,
        Json::object()
            .set("id", summary.id())
            .set("version", summary.version())
            .set("levels", std::move(levels))
            .set("depth", summary.depth())
            .set("input_points", summary.input_points())
            .set("input_bytes", summary.input_bytes())
            .set("structure_bytes", summary.structure_bytes())
            .set("outcomes", outcomes_json(summary.totals()))
            .set("stages", std::move(stages))
            .set("tiles", tiles_json(summary))
            .set("tile_jobs", summary.tile_jobs())
            .set("tile_jobs_reused", summary.tile_jobs_reused())
            .set("seconds", wire::seconds(summary.total_duration()))
            .set("retries", connection.retried()),
        text.str());
  return 0;
}

int run_info(const GlobalOptions& g, const std::string& id, std::uint64_t version) {
  Connection connection(g);
  v1::GetInfoRequest request;
  request.set_id(id);
  request.set_version(version);
  v1::HierarchyInfo info;
  check(connection.with_retries(id, [&](grpc::ClientContext* context) {
    return connection.stub().GetInfo(context, request, &info);
  }));
  print(g, info_json(info), info_text(info));
  return 0;
}

int run_list(const GlobalOptions& g) {
  Connection connection(g);
  Json all = Json::array();
  std::string text;
  std::size_t count = 0;
  v1::ListRequest request;
  do {  // every page
    v1::ListResponse response;
    check(connection.with_retries({}, [&](grpc::ClientContext* context) {
      return connection.stub().List(context, request, &response);
    }));
    for (const auto& info : response.hierarchies()) {
      all.push(info_json(info));
      text += info_text(info);
      ++count;
    }
    request.set_page_token(response.next_page_token());
  } while (!request.page_token().empty());
  if (count == 0) text = "no hierarchies\n";
  print(g, Json::object().set("hierarchies", std::move(all)), text);
  return 0;
}

int run_delete(const GlobalOptions& g, const std::string& id) {
  Connection connection(g);
  v1::DeleteRequest request;
  request.set_id(id);
  v1::DeleteResponse response;
  auto context = connection.context(id);
  check(connection.stub().Delete(context.get(), request, &response));
  print(g, Json::object().set("id", id).set("deleted", true), "deleted " + id + "\n");
  return 0;
}

int run_fetch(const GlobalOptions& g, const FetchOptions& o) {
  Connection connection(g);
  const int level = o.level >= 0 ? o.level : finest_level(connection, o.id, o.transfer.version);
  // Points mode needs the level alone; details mode starts from the coarsest level.
  const int start = o.transfer.mode == "details" ? 0 : level;
  v1::StreamLevelsRequest request = stream_request(o.id, start, level, o.transfer);
  const auto begin = Clock::now();
  std::optional<wire::ReceivedLevel> result;
  Json levels = Json::array();
  std::size_t payload_bytes = 0;
  // A stream cut off is asked for again, from its start, of the version it was reading.
  for (int attempt = 0;; ++attempt) {
    auto context = connection.context(o.id);
    auto reader = connection.stub().StreamLevels(context.get(), request);
    wire::StreamAssembler assembler;
    v1::StreamLevelsResponse message;
    levels = Json::array();
    try {
      while (reader->Read(&message)) {
        if (auto received = assembler.add(message)) {
          levels.push(Json::object()
                          .set("level", received->level)
                          .set("points", received->points.size())
                          .set("bytes", received->payload_bytes));
          if (received->level == level) result = std::move(received);
        }
      }
    } catch (const InvalidInput& e) {
      context->TryCancel();
      reader->Finish();
      throw CommandError(std::string("DATA_LOSS: ") + e.what());
    }
    payload_bytes += assembler.payload_bytes();
    const grpc::Status status = reader->Finish();
    if (status.ok() || result || !connection.retry(status, attempt)) {
      if (!result) check(status);
      break;
    }
    if (assembler.version() != 0) request.set_version(assembler.version());
  }
  if (!result) throw CommandError("INTERNAL: the stream ended before level " +
                                  std::to_string(level));
  const double seconds = ms_since(begin) / 1000;
  write_points(o.out, result->points, o.transfer);
  std::ostringstream text;
  text << "level " << level << " of " << o.id << " version " << result->version << ": "
       << result->points.size() << " points, " << human_bytes(double(payload_bytes))
       << " in " << o.transfer.mode << " mode, " << seconds * 1000 << " ms -> " << o.out << "\n";
  print(g,
        Json::object()
            .set("id", o.id)
            .set("version", result->version)
            .set("level", level)
            .set("points", result->points.size())
            .set("mode", o.transfer.mode)
            .set("bytes", payload_bytes)
            .set("seconds", seconds)
            .set("out", o.out)
            .set("levels", std::move(levels))
            .set("retries", connection.retried()),
        text.str());
  return 0;
}

int run_stream(const GlobalOptions& g, const StreamOptions& o) {
  if (!o.no_write) fs::create_directories(o.out_dir);
  Connection connection(g);
  const v1::StreamLevelsRequest request = [&] {
    v1::StreamLevelsRequest r = stream_request(o.id, o.start, o.target, o.transfer);
    r.set_follow(o.follow);
    r.set_accept_deltas(o.follow && o.deltas);
    if (!o.box.empty()) set_region_box(r, o.box);
    set_level_of_detail(r, o);
    return r;
  }();
  const auto begin = Clock::now();
  Json levels = Json::array();
  Json versions = Json::array();
  double first_level_ms = -1;
  std::uint64_t last_version = 0;
  unsigned versions_seen = 0;
  bool stopped_by_us = false;
  std::size_t level_count = 0;
  std::size_t payload_bytes = 0;
  // Where a stream cut off resumes: the version it was reading, from the level after the last one
  // in hand (`partial`); or, following, the newest version after the last complete one.
  std::uint64_t partial = 0;
  int next_level = o.start;
  std::uint64_t complete = 0;
  grpc::Status status;
  for (int attempt = 0;; ++attempt) {
    v1::StreamLevelsRequest r = request;
    if (partial != 0) {
      r.set_version(partial);
      r.set_start_level(std::uint32_t(next_level));
    }
    auto context = connection.context(o.id);
    auto reader = connection.stub().StreamLevels(context.get(), r);
    wire::StreamAssembler assembler;
    v1::StreamLevelsResponse message;
    bool skipping = false;  // a version complete before the retry, sent again
    try {
      while (reader->Read(&message)) {
        if (message.has_header()) {
          skipping = message.version() <= complete;
          if (skipping) continue;
          if (message.version() != partial) {
            // A new version starts: the previous one is complete.
            if (o.follow && o.versions > 0 && versions_seen == o.versions) {
              stopped_by_us = true;
              context->TryCancel();
              break;
            }
            ++versions_seen;
            last_version = message.version();
            versions.push(Json(message.version()));
            partial = message.version();
          }
        }
        if (skipping) continue;
        auto received = assembler.add(message);
        if (!received) continue;
        const double arrival_ms = ms_since(begin);
        // The wall clock at which this level is decoded and in hand (before it is written out).
        const long long received_unix_ms = unix_ms();
        if (first_level_ms < 0) first_level_ms = arrival_ms;
        ++level_count;
        next_level = received->level + 1;
        if (received->level == int(assembler.header().target_level())) {
          complete = received->version;
          partial = 0;
          next_level = o.start;
        }
        std::string file;
        if (!o.no_write) {
          const std::string name =
              (o.follow ? "v" + std::to_string(received->version) + "_" : std::string()) +
              "level_" + std::to_string(received->level) + ".ply";
          file = (fs::path(o.out_dir) / name).string();
          PlyWriteOptions options;
          options.double_precision = o.transfer.lossless;
          write_ply(file, received->points, options);
        }
        levels.push(Json::object()
                        .set("version", received->version)
                        .set("level", received->level)
                        .set("points", received->points.size())
                        .set("bytes", received->payload_bytes)
                        .set("encoding", encoding_name(received->encoding))
                        .set("arrival_ms", arrival_ms)
                        .set("received_unix_ms", received_unix_ms)
                        .set("server_ready_ms", received->ready_ms)
                        .set("server_synthesis_ms", received->server_synthesis_ms)
                        .set("client_synthesis_ms", received->client_synthesis_ms)
                        .set("delta_base_version", received->delta_base_version)
                        .set("delta_points", received->delta_points)
                        .set("attempt", attempt)
                        .set("file", file));
        if (!g.json) {
          std::printf("v%llu level %d: %8zu points  %10s  arrived %8.1f ms",
                      static_cast<unsigned long long>(received->version), received->level,
                      received->points.size(),
                      human_bytes(double(received->payload_bytes)).c_str(), arrival_ms);
          if (received->server_synthesis_ms > 0) {
            std::printf("  (server synthesis %.1f ms)", received->server_synthesis_ms);
          }
          if (received->client_synthesis_ms > 0) {
            std::printf("  (local synthesis %.1f ms)", received->client_synthesis_ms);
          }
          if (received->delta_base_version > 0) {
            std::printf("  (delta from v%llu: %zu points)",
                        static_cast<unsigned long long>(received->delta_base_version),
                        received->delta_points);
          }
          std::printf("\n");
          std::fflush(stdout);
        }
        // With --versions N, stop as soon as the N-th version's last level is in; with
        // --until-version V, as soon as that of V or a later version is.
        if (o.follow && complete == received->version &&
            ((o.versions > 0 && versions_seen == o.versions) ||
             (o.until_version > 0 && received->version >= o.until_version))) {
          stopped_by_us = true;
          context->TryCancel();
          break;
        }
      }
    } catch (const InvalidInput& e) {
      context->TryCancel();
      reader->Finish();
      throw CommandError(std::string("DATA_LOSS: ") + e.what());
    }
    payload_bytes += assembler.payload_bytes();
    status = reader->Finish();
    if (stopped_by_us || status.ok()) break;
    // Cut off after the last level was in hand: nothing is left to ask for.
    if (!o.follow && complete != 0 && partial == 0) {
      status = grpc::Status::OK;
      break;
    }
    if (!connection.retry(status, attempt)) break;
  }
  if (!stopped_by_us) check(status);
  const double seconds = ms_since(begin) / 1000;
  if (!g.json) {
    std::printf("%zu levels, %s in %.1f ms (first level after %.1f ms)\n", level_count,
                human_bytes(double(payload_bytes)).c_str(), seconds * 1000, first_level_ms);
  }
  print(g,
        Json::object()
            .set("id", o.id)
            .set("version", last_version)
            .set("versions", std::move(versions))
            .set("mode", o.transfer.mode)
            .set("bytes", payload_bytes)
            .set("seconds", seconds)
            .set("first_level_ms", first_level_ms)
            .set("levels", std::move(levels))
            .set("retries", connection.retried()),
        "");
  return 0;
}

int run_deform(const GlobalOptions& g, const DeformOptions& o) {
  if (o.transform.size() != 12) {
    throw CommandError("--transform needs 12 numbers (row-major 3x4), got " +
                       std::to_string(o.transform.size()));
  }
  v1::EditRequest request;
  request.set_id(o.id);
  request.set_expected_version(o.expect_version);
  request.set_wait_for_levels(o.wait_for_levels);
  if (!o.center.empty() || o.radius > 0) {
    if (o.center.size() != 3 || !(o.radius > 0)) {
      throw CommandError("a region needs --center x,y,z and --radius r > 0");
    }
    v1::RegionEdit* region = request.mutable_region();
    region->set_level(std::uint32_t(o.level));
    *region->mutable_transform() = affine_transform(o.transform);
    wire::to_proto(Vec3(o.center[0], o.center[1], o.center[2]), region->mutable_center());
    region->set_radius(o.radius);
  } else {
    v1::AffineEdit* affine = request.mutable_affine();
    affine->set_level(std::uint32_t(o.level));
    *affine->mutable_transform() = affine_transform(o.transform);
  }
  Connection connection(g);
  v1::EditResponse response;
  auto context = connection.context(o.id);
  check(connection.stub().Edit(context.get(), request, &response));
  print_new_version(g, response.id(), response.version(),
                    {{"points_moved", response.points_moved()},
                     {"levels_pending", response.levels_pending()},
                     {"seconds", wire::seconds(response.resynthesis_duration())}},
                    ": " + std::to_string(response.points_moved()) + " points moved");
  return 0;
}

int run_scale(const GlobalOptions& g, const ScaleOptions& o) {
  v1::EditRequest request;
  request.set_id(o.id);
  request.set_expected_version(o.expect_version);
  for (double f : o.factors) request.mutable_band_scaling()->add_factors(f);
  if (o.factors.empty()) request.mutable_band_scaling();
  request.mutable_band_scaling()->set_scale_attributes(o.scale_attributes);
  Connection connection(g);
  v1::EditResponse response;
  auto context = connection.context(o.id);
  check(connection.stub().Edit(context.get(), request, &response));
  print_new_version(g, response.id(), response.version(),
                    {{"seconds", wire::seconds(response.resynthesis_duration())}}, "");
  return 0;
}

int run_set_attribute(const GlobalOptions& g, const SetAttributeOptions& o) {
  v1::EditRequest request;
  request.set_id(o.id);
  request.set_expected_version(o.expect_version);
  v1::AttributeEdit& edit = *request.mutable_attributes();
  edit.set_name(o.name);
  if (o.level >= 0) edit.set_level(std::uint32_t(o.level));
  for (const double v : o.values) edit.add_values(v);
  const auto set = [](v1::Vector3* v, const std::vector<double>& c, std::size_t at) {
    v->set_x(c[at]);
    v->set_y(c[at + 1]);
    v->set_z(c[at + 2]);
  };
  const int regions = int(!o.box.empty()) + int(!o.sphere.empty()) + int(!o.indices.empty());
  if (regions != 1) {
    throw CommandError("set-attribute needs one selection: --box x0,y0,z0,x1,y1,z1, --sphere "
                       "cx,cy,cz,r or --indices i,j,...");
  }
  if (o.box.size() == 6) {
    set(edit.mutable_box()->mutable_min(), o.box, 0);
    set(edit.mutable_box()->mutable_max(), o.box, 3);
  } else if (o.sphere.size() == 4) {
    set(edit.mutable_sphere()->mutable_center(), o.sphere, 0);
    edit.mutable_sphere()->set_radius(o.sphere[3]);
  } else {
    for (const std::uint32_t i : o.indices) edit.mutable_indices()->add_indices(i);
  }
  Connection connection(g);
  v1::EditResponse response;
  auto context = connection.context(o.id);
  check(connection.stub().Edit(context.get(), request, &response));
  print_new_version(g, response.id(), response.version(),
                    {{"points_changed", response.attribute_points_changed()}},
                    ": " + std::to_string(response.attribute_points_changed()) +
                        " points changed");
  return 0;
}

int run_revert(const GlobalOptions& g, const RevertOptions& o) {
  v1::RevertRequest request;
  request.set_id(o.id);
  request.set_to_version(o.to_version);
  request.set_expected_version(o.expect_version);
  Connection connection(g);
  v1::RevertResponse response;
  auto context = connection.context(o.id);
  check(connection.stub().Revert(context.get(), request, &response));
  print_new_version(g, response.id(), response.version(), {{"reverted_to", o.to_version}},
                    " (= version " + std::to_string(o.to_version) + ")");
  return 0;
}

namespace {

// What AddPoints and ErasePoints answered, as `mps add` and `mps erase` print it.
void print_points_change(const GlobalOptions& g, const v1::PointsChangeResponse& r) {
  Json out = Json::object()
                 .set("id", r.id())
                 .set("version", r.version())
                 .set("points_added", r.points_added())
                 .set("points_removed", r.points_removed())
                 .set("finest_points", r.finest_points())
                 .set("points_outside_model", r.points_outside_model())
                 .set("seconds", wire::seconds(r.duration()))
                 .set("levels", std::uint64_t(r.analysis().levels_size()))
                 .set("tiles", std::uint64_t(r.analysis().tiles_size()))
                 .set("tile_jobs", r.analysis().tile_jobs())
                 .set("tile_jobs_reused", r.analysis().tile_jobs_reused());
  Json stages = Json::array();
  for (const auto& s : r.analysis().stages()) {
    stages.push(Json::object().set("stage", s.stage()).set("seconds", wire::seconds(s.duration())));
  }
  out.set("stages", std::move(stages));
  std::string text = r.id() + " version " + std::to_string(r.version()) + ": +" +
                     std::to_string(r.points_added()) + " -" +
                     std::to_string(r.points_removed()) + " points, " +
                     std::to_string(r.finest_points()) + " in the finest level\n";
  if (r.points_outside_model() > 0) {
    text += std::to_string(r.points_outside_model()) +
            " added points lie outside the model's bounding box (allowed: the model grows there)\n";
  }
  print(g, out, text);
}

}  // namespace

int run_add(const GlobalOptions& g, const AddOptions& o) {
  UploadOptions upload;
  upload.file = o.file;
  upload.raw = o.raw;
  v1::UploadHeader header;
  header.set_add_to(o.id);
  header.set_expected_version(o.expect_version);
  const std::string payload = upload_payload(upload, header);
  Connection connection(g);
  auto context = connection.context(o.id);
  v1::PointsChangeResponse response;
  auto writer = connection.stub().AddPoints(context.get(), &response);
  check(send_upload(*writer, header, payload));
  print_points_change(g, response);
  return 0;
}

int run_erase(const GlobalOptions& g, const EraseOptions& o) {
  v1::ErasePointsRequest request;
  request.set_id(o.id);
  request.set_expected_version(o.expect_version);
  const auto set = [](v1::Vector3* v, const std::vector<double>& c, std::size_t at) {
    v->set_x(c[at]);
    v->set_y(c[at + 1]);
    v->set_z(c[at + 2]);
  };
  if (o.box.size() == 6 && o.sphere.empty()) {
    set(request.mutable_box()->mutable_min(), o.box, 0);
    set(request.mutable_box()->mutable_max(), o.box, 3);
  } else if (o.sphere.size() == 4 && o.box.empty()) {
    set(request.mutable_sphere()->mutable_center(), o.sphere, 0);
    request.mutable_sphere()->set_radius(o.sphere[3]);
  } else {
    throw CommandError("erase needs one region: --box x0,y0,z0,x1,y1,z1 or --sphere cx,cy,cz,r");
  }
  Connection connection(g);
  auto context = connection.context(o.id);
  v1::PointsChangeResponse response;
  check(connection.stub().ErasePoints(context.get(), request, &response));
  print_points_change(g, response);
  return 0;
}

int run_export(const GlobalOptions& g, const ExportOptions& o) {
  Connection connection(g);
  const int level = o.level >= 0 ? o.level : finest_level(connection, o.id, o.version);
  v1::ExportLevelRequest request;
  request.set_id(o.id);
  request.set_version(o.version);
  request.set_level(std::uint32_t(level));
  request.set_ascii(o.ascii);
  v1::ExportLevelResponse message;
  std::string ply;
  std::uint64_t version = 0;
  std::uint64_t points = 0;
  for (int attempt = 0;; ++attempt) {  // a cut-off export is asked for again, whole
    auto context = connection.context(o.id);
    auto reader = connection.stub().ExportLevel(context.get(), request);
    ply.clear();
    while (reader->Read(&message)) {
      ply += message.data();
      version = message.version();
      points = message.point_count();
    }
    const grpc::Status status = reader->Finish();
    if (status.ok() || !connection.retry(status, attempt)) {
      check(status);
      break;
    }
    if (version != 0) request.set_version(version);
  }
  write_file(o.out, ply);
  print(g,
        Json::object()
            .set("id", o.id)
            .set("version", version)
            .set("level", level)
            .set("points", points)
            .set("bytes", ply.size())
            .set("out", o.out),
        "level " + std::to_string(level) + " -> " + o.out + "\n");
  return 0;
}

int run_generate(const GlobalOptions& g, const GenerateOptions& o) {
  PointSet points = generate_shape(o.shape, o.points);
  if (o.colours) add_colour_bands(points);
  const std::string ext = lower_extension(o.out);
  if (ext == ".ply") {
    PlyWriteOptions options;
    options.double_precision = true;
    write_ply(o.out, points, options);
  } else if (ext == ".drc") {
    wire::PointEncoding encoding;
    encoding.precision = wire::Precision::kFloat32;
    for (const PointAttribute& a : points.attributes) encoding.attributes.push_back(a.name);
    write_file(o.out, wire::encode_points(points, encoding));
  } else {
    throw CommandError("--out must end in .ply or .drc");
  }
  print(g, Json::object().set("shape", o.shape).set("points", points.size()).set("out", o.out),
        o.shape + ": " + std::to_string(points.size()) + " points -> " + o.out + "\n");
  return 0;
}

int run_health(const GlobalOptions& g, const std::string& service) {
  Connection connection(g);
  auto stub = grpc::health::v1::Health::NewStub(connection.channel());
  grpc::health::v1::HealthCheckRequest request;
  request.set_service(service);
  grpc::health::v1::HealthCheckResponse response;
  check(connection.with_retries({}, [&](grpc::ClientContext* context) {
    return stub->Check(context, request, &response);
  }));
  const bool serving = response.status() == grpc::health::v1::HealthCheckResponse::SERVING;
  print(g, Json::object().set("serving", serving), serving ? "SERVING\n" : "NOT_SERVING\n");
  return serving ? 0 : 1;
}

int run_render(const GlobalOptions& g, const RenderCommandOptions& o) {
  if (lower_extension(o.out) != ".png") {
    throw CommandError("--out must end in .png, got '" + o.out + "'");
  }
  const auto begin = Clock::now();
  std::vector<PointSet> sets;
  std::vector<int> levels;
  std::uint64_t version = 0;
  const bool local = fs::is_regular_file(o.source);
  if (local) {
    if (!o.levels.empty() || o.version != 0) {
      throw CommandError("--level and --version name levels of a hierarchy, not of a file");
    }
    sets.push_back(read_point_set(o.source));
  } else {
    // One points-mode stream from the coarsest level asked for to the finest.
    Connection connection(g);
    levels = o.levels;
    if (levels.empty()) levels.push_back(finest_level(connection, o.source));
    for (int l : levels) {
      if (l < 0) throw CommandError("--level must be >= 0, got " + std::to_string(l));
    }
    const auto [lo, hi] = std::minmax_element(levels.begin(), levels.end());
    TransferOptions transfer;
    // Colours travel only when asked for, and only a hierarchy that has them can be asked.
    if (!o.shaded && has_colour(connection, o.source, o.version)) {
      transfer.attributes = "positions,normals,colors";
    }
    v1::StreamLevelsRequest request = stream_request(o.source, *lo, *hi, transfer);
    request.set_version(o.version);
    std::map<int, PointSet> received;
    for (int attempt = 0;; ++attempt) {  // a stream cut off resumes after the levels in hand
      auto context = connection.context(o.source);
      auto reader = connection.stub().StreamLevels(context.get(), request);
      wire::StreamAssembler assembler;
      v1::StreamLevelsResponse message;
      try {
        while (reader->Read(&message)) {
          if (auto level = assembler.add(message)) {
            version = level->version;
            received[level->level] = std::move(level->points);
          }
        }
      } catch (const InvalidInput& e) {
        context->TryCancel();
        reader->Finish();
        throw CommandError(std::string("DATA_LOSS: ") + e.what());
      }
      const grpc::Status status = reader->Finish();
      const bool all = !received.empty() && received.rbegin()->first == *hi;
      if (status.ok() || all || !connection.retry(status, attempt)) {
        if (!all) check(status);
        break;
      }
      if (!received.empty()) {
        request.set_version(version);
        request.set_start_level(std::uint32_t(received.rbegin()->first + 1));
      }
    }
    for (int l : levels) {
      const auto it = received.find(l);
      if (it == received.end()) {
        throw CommandError("INTERNAL: the stream ended before level " + std::to_string(l));
      }
      sets.push_back(it->second);
    }
  }
  const double fetch_seconds = ms_since(begin) / 1000;

  const auto draw_start = Clock::now();
  RenderOptions options;
  options.width = o.width;
  options.height = o.height;
  options.azimuth_deg = o.azimuth;
  options.elevation_deg = o.elevation;
  if (o.up != "x" && o.up != "y" && o.up != "z") {
    throw CommandError("--up must be x, y or z, got '" + o.up + "'");
  }
  options.up_axis = o.up[0] - 'x';
  options.colour = !o.shaded;
  // One frame for every picture of a strip, so that the levels line up.
  std::vector<const PointSet*> pointers;
  for (const PointSet& s : sets) pointers.push_back(&s);
  options.frame = fit_frame(pointers);
  std::vector<Image> pictures;
  std::size_t points = 0;
  for (const PointSet& s : sets) {
    pictures.push_back(render_splats(s, options));
    points += s.size();
  }
  const Image image = pictures.size() == 1 ? std::move(pictures.front()) : hstack(pictures);
  write_png(o.out, image);
  const double render_seconds = ms_since(draw_start) / 1000;

  Json level_list = Json::array();
  for (int l : levels) level_list.push(l);
  std::ostringstream text;
  text << (local ? o.source : o.source + " version " + std::to_string(version)) << ": " << points
       << " points drawn in " << render_seconds * 1000 << " ms -> " << o.out << " (" << image.width
       << "x" << image.height << ")\n";
  Json json = Json::object()
                  .set("source", o.source)
                  .set("local", local)
                  .set("points", points)
                  .set("width", image.width)
                  .set("height", image.height)
                  .set("covered_pixels", image.covered)
                  .set("fetch_seconds", fetch_seconds)
                  .set("render_seconds", render_seconds)
                  .set("out", o.out);
  if (!local) json.set("version", version).set("levels", std::move(level_list));
  print(g, json, text.str());
  return 0;
}

std::string printable(std::string_view text) {
  std::string out;
  out.reserve(text.size());
  for (std::size_t i = 0; i < text.size(); ++i) {
    const auto c = static_cast<unsigned char>(text[i]);
    const bool c1 = c == 0xC2 && i + 1 < text.size() &&
                    (static_cast<unsigned char>(text[i + 1]) & 0xE0) == 0x80;
    if (c < 0x20 || c == 0x7F || c1) {
      char code[8];
      std::snprintf(code, sizeof code, "\\x%02x",
                    c1 ? unsigned(static_cast<unsigned char>(text[++i])) : unsigned(c));
      out += code;
    } else if (c == '\\') {
      out += "\\\\";
    } else {
      out += char(c);
    }
  }
  return out;
}

}  // namespace mps::client
