// mps-service-bench: the service's performance figures of issue 3, measured, not asserted.
// Analyses a model in-process, serves it from an in-process gRPC server on loopback, and streams
// it back through a real channel: time to first level, the whole stream (request to last level
// decoded), bytes per mode, and details-mode bytes against Draco-compressing the input once at
// equal error. Prints JSON, then a Markdown table.
//
// With --edits N (default 20; issue 16 section 3), it measures edits: N region edits of level 0
// that each move about --edit-share (5 %) of it, then N rigid motions of the whole level, each sent
// as an Edit RPC while a follower (lossless, accepting deltas) streams: the RPC's latency, and the
// time from sending the edit to the follower holding the new version's level 0 and its finest
// level (--wait-for-levels: edits answer after their finer levels, as before 2026-12-18); the same
// with a follower of whole levels; the same with a positions-only follower accepting deltas (it
// never waits for the finest level's normals, which the server makes lazily: issue 28); and, in
// the core alone, incremental against full resynthesis.
//
// With --viewers N (default 16), it first measures what each additional viewer costs the server:
// a forked child serves the model (nothing else runs in it), and the child's process CPU time is
// read around one stream and around N concurrent streams (one channel each, points mode at
// --bits); (CPU of N - CPU of 1) / (N - 1) is the cost of an additional viewer.

#include <grpcpp/grpcpp.h>
#include <sys/utsname.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <map>
#include <mutex>
#include <numeric>
#include <optional>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <draco/compression/encode.h>
#include <draco/point_cloud/point_cloud_builder.h>

#include "igea_stand_in.h"
#include "logic.h"
#include "mps/editing.h"
#include "mps/io.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/assembler.h"
#include "mps/wire/convert.h"
#include "registry.h"
#include "service.h"
#include "stream_preparer.h"
#include "sysinfo.h"

namespace {

using Clock = std::chrono::steady_clock;
using namespace mps;

double ms_since(Clock::time_point t) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t).count();
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0 : v[v.size() / 2];
}

// A closed bumpy shape (fallback when the shared data is absent): n points on a sphere with
// radial bumps, in random order.
PointSet bumpy_sphere(std::size_t n) {
  std::mt19937_64 rng(7);
  std::normal_distribution<double> g;
  PointSet out;
  for (std::size_t i = 0; i < n; ++i) {
    Vec3 d(g(rng), g(rng), g(rng));
    d.normalize();
    const double r = 1 + 0.08 * std::sin(7 * d.x()) * std::sin(5 * d.y()) * std::sin(6 * d.z());
    out.positions.push_back(r * d);
  }
  return out;
}

struct StreamRun {
  double first_ms = 0;  // request to first level decoded
  double last_ms = 0;   // request to last level decoded
  std::size_t bytes = 0;
  std::vector<wire::ReceivedLevel> levels;
  std::map<int, std::string> payloads;  // level -> its payload as it came (chunks joined)
};

// `progressive`: positions only, in any order, coarser levels quantized relative to their
// spacing (what a viewer asks for; issue 16 §1).
// `grouped`: details mode with any_order (tuples grouped by t0, encoded in closed loop).
StreamRun stream(v1::Mps::Stub& stub, const std::string& id, v1::TransferMode mode, bool lossless,
                 int bits, bool progressive = false, bool grouped = false) {
  v1::StreamLevelsRequest request;
  request.set_id(id);
  request.set_mode(mode);
  request.mutable_quantization()->set_lossless(lossless);
  if (!lossless) request.mutable_quantization()->set_position_bits(std::uint32_t(bits));
  if (progressive) {
    request.set_positions_only(true);
    request.set_any_order(true);
    request.mutable_quantization()->set_spacing_relative(true);
  }
  if (grouped) request.set_any_order(true);
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::minutes(5));
  StreamRun run;
  const auto start = Clock::now();
  auto reader = stub.StreamLevels(&context, request);
  wire::StreamAssembler assembler;
  v1::StreamLevelsResponse message;
  while (reader->Read(&message)) {
    if (message.has_chunk()) run.payloads[int(message.chunk().level())] += message.chunk().data();
    if (auto level = assembler.add(message)) {
      run.last_ms = ms_since(start);
      if (run.levels.empty()) run.first_ms = run.last_ms;
      run.levels.push_back(std::move(*level));
    }
  }
  const grpc::Status status = reader->Finish();
  if (!status.ok()) throw std::runtime_error("stream failed: " + status.error_message());
  run.bytes = assembler.payload_bytes();
  return run;
}

// Bits per point of each field of each detail level a details-mode run received (issue 28: what
// each field costs), decoded again from the payloads against the coarser level as the client held
// it; levels sent as points show their total alone.
struct LevelFieldBits {
  int level = 0;
  std::size_t points = 0;
  bool details = false;
  wire::DetailFieldBytes fields;
  std::size_t bytes = 0;
};
std::vector<LevelFieldBits> field_bits(const StreamRun& run) {
  std::vector<LevelFieldBits> out;
  for (std::size_t i = 0; i < run.levels.size(); ++i) {
    const wire::ReceivedLevel& received = run.levels[i];
    LevelFieldBits row;
    row.level = received.level;
    row.points = received.points.size();
    row.bytes = received.payload_bytes;
    const auto payload = run.payloads.find(received.level);
    if (received.encoding == v1::LEVEL_ENCODING_DETAILS && i > 0 && payload != run.payloads.end()) {
      const PointSet& coarse = run.levels[i - 1].points;
      wire::decode_details(payload->second, coarse.size(), &row.fields, &coarse);
      row.details = true;
    }
    out.push_back(row);
  }
  return out;
}

void print_field_bits(const std::string& name, const std::vector<LevelFieldBits>& rows) {
  std::printf("\n%s: bits per point of each field, per level\n\n| level | points | total | header "
              "| t0 | t1 | t2 | beta1 | beta2 | delta | delta_tilde | corrections |\n"
              "|---|---|---|---|---|---|---|---|---|---|---|---|\n",
              name.c_str());
  for (const LevelFieldBits& r : rows) {
    const double per = r.points ? 8.0 / double(r.points) : 0;
    if (!r.details) {
      std::printf("| %d | %zu | %.2f | (points) | | | | | | | | |\n", r.level, r.points,
                  per * double(r.bytes));
      continue;
    }
    const wire::DetailFieldBytes& f = r.fields;
    std::printf("| %d | %zu | %.2f | %.3f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.3f |\n",
                r.level, r.points, per * double(f.total()), per * double(f.header), per * double(f.t0),
                per * double(f.t1), per * double(f.t2), per * double(f.beta1), per * double(f.beta2),
                per * double(f.delta), per * double(f.delta_tilde), per * double(f.corrections));
  }
}

struct DracoPoint {
  int bits = 0;
  std::size_t bytes = 0;
  double rms = 0;  // bbox-normalized, 3D: half a quantization step
};

// Draco once over the input positions (float32, as Draco stores them), kd-tree (reorders the
// points: Draco's best) or sequential (keeps the order, as every payload of the service must).
std::vector<DracoPoint> draco_single_shot(const PointSet& input, bool kd_tree) {
  std::vector<DracoPoint> out;
  draco::PointCloudBuilder builder;
  builder.Start(static_cast<draco::PointIndex::ValueType>(input.size()));
  const int position =
      builder.AddAttribute(draco::GeometryAttribute::POSITION, 3, draco::DT_FLOAT32);
  for (std::size_t i = 0; i < input.size(); ++i) {
    const float v[3] = {float(input.positions[i].x()), float(input.positions[i].y()),
                        float(input.positions[i].z())};
    builder.SetAttributeValueForPoint(position, draco::PointIndex(draco::PointIndex::ValueType(i)),
                                      v);
  }
  const auto cloud = builder.Finalize(false);
  for (int bits = 8; bits <= 20; ++bits) {
    draco::Encoder encoder;
    encoder.SetAttributeQuantization(draco::GeometryAttribute::POSITION, bits);
    encoder.SetSpeedOptions(0, 0);
    encoder.SetEncodingMethod(kd_tree ? draco::POINT_CLOUD_KD_TREE_ENCODING
                                      : draco::POINT_CLOUD_SEQUENTIAL_ENCODING);
    draco::EncoderBuffer buffer;
    if (!encoder.EncodePointCloudToBuffer(*cloud, &buffer).ok()) continue;
    out.push_back({bits, buffer.size(), 0.5 / double((1 << bits) - 1)});
  }
  return out;
}

// Draco's bytes at a given RMS, interpolated linearly in log2(RMS) between quantization bits.
double draco_bytes_at(const std::vector<DracoPoint>& curve, double rms) {
  for (std::size_t i = 1; i < curve.size(); ++i) {
    if (rms >= curve[i].rms) {
      const double a = std::log2(curve[i - 1].rms), b = std::log2(curve[i].rms);
      const double t = std::clamp((std::log2(rms) - a) / (b - a), 0.0, 1.0);
      return double(curve[i - 1].bytes) + t * (double(curve[i].bytes) - double(curve[i - 1].bytes));
    }
  }
  return curve.empty() ? 0 : double(curve.back().bytes);
}

// --- the server's CPU per additional viewer, from a forked child that serves the model --------

std::int64_t process_cpu_ns() {
  timespec t{};
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
  return std::int64_t(t.tv_sec) * 1'000'000'000 + t.tv_nsec;
}

bool read_all(int fd, void* data, std::size_t n) {
  auto* p = static_cast<char*>(data);
  while (n > 0) {
    const ssize_t got = read(fd, p, n);
    if (got <= 0) return false;
    p += got;
    n -= std::size_t(got);
  }
  return true;
}

struct ViewerCost {
  int viewers = 0;
  int rounds = 0;
  double cold_first_ms = 0;  // server CPU of the very first stream (encodes everything)
  double one_ms = 0;         // server CPU of one stream, median over rounds
  double many_ms = 0;        // server CPU of `viewers` concurrent streams, median
  double per_viewer_ms = 0;  // median of (many - one) / (viewers - 1)
  double many_wall_ms = 0;   // wall time of the concurrent streams, median
};

// Streams every level in points mode; reads the messages without decoding them (the client's
// CPU is not what is measured). Returns the payload bytes received.
std::size_t drain_stream(v1::Mps::Stub& stub, const std::string& id, int bits) {
  v1::StreamLevelsRequest request;
  request.set_id(id);
  request.mutable_quantization()->set_position_bits(std::uint32_t(bits));
  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::minutes(5));
  auto reader = stub.StreamLevels(&context, request);
  v1::StreamLevelsResponse message;
  std::size_t bytes = 0;
  while (reader->Read(&message)) {
    if (message.has_chunk()) bytes += message.chunk().data().size();
  }
  const grpc::Status status = reader->Finish();
  if (!status.ok()) throw std::runtime_error("stream failed: " + status.error_message());
  return bytes;
}

// Must run before this process starts gRPC: the child serves, the parent only connects.
ViewerCost measure_viewers(const PointSet& input, const server::AnalysisOutcome& outcome,
                           int viewers, int bits, int rounds) {
  int to_child[2], from_child[2];
  if (pipe(to_child) != 0 || pipe(from_child) != 0) throw std::runtime_error("pipe failed");
  const pid_t pid = fork();
  if (pid < 0) throw std::runtime_error("fork failed");
  if (pid == 0) {
    close(to_child[1]);
    close(from_child[0]);
    server::Limits limits;
    server::Registry registry(limits);
    const std::string id = registry.add("bench", input);
    registry.install(id, 0, outcome.model, outcome.stats);
    server::MpsService service(registry);
    grpc::ServerBuilder builder;
    int port = 0;
    builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    builder.SetMaxSendMessageSize(int(limits.max_message_bytes));
    builder.RegisterService(&service);
    const std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
    if (write(from_child[1], &port, sizeof port) != sizeof port) _exit(1);
    char command = 0;
    while (read(to_child[0], &command, 1) == 1 && command == 'c') {
      const std::int64_t ns = process_cpu_ns();
      if (write(from_child[1], &ns, sizeof ns) != sizeof ns) break;
    }
    server->Shutdown();
    _exit(0);
  }
  close(to_child[0]);
  close(from_child[1]);
  int port = 0;
  if (!read_all(from_child[0], &port, sizeof port)) throw std::runtime_error("child failed");
  const auto server_cpu_ms = [&] {
    const char c = 'c';
    std::int64_t ns = 0;
    if (write(to_child[1], &c, 1) != 1 || !read_all(from_child[0], &ns, sizeof ns)) {
      throw std::runtime_error("the serving child is gone");
    }
    return double(ns) / 1e6;
  };
  const std::string id = "h1";
  std::vector<std::unique_ptr<v1::Mps::Stub>> stubs;
  for (int v = 0; v < viewers; ++v) {
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(8 << 20);
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);  // a connection per viewer
    stubs.push_back(v1::Mps::NewStub(grpc::CreateCustomChannel(
        "127.0.0.1:" + std::to_string(port), grpc::InsecureChannelCredentials(), args)));
  }
  ViewerCost cost;
  cost.viewers = viewers;
  cost.rounds = rounds;
  double t0 = server_cpu_ms();
  drain_stream(*stubs[0], id, bits);
  cost.cold_first_ms = server_cpu_ms() - t0;
  for (auto& stub : stubs) drain_stream(*stub, id, bits);  // connections up
  std::vector<double> one, many, per, wall;
  for (int r = 0; r < rounds; ++r) {
    t0 = server_cpu_ms();
    drain_stream(*stubs[0], id, bits);
    const double a = server_cpu_ms() - t0;
    t0 = server_cpu_ms();
    const auto start = Clock::now();
    std::vector<std::thread> threads;
    for (auto& stub : stubs) {
      threads.emplace_back([&, s = stub.get()] { drain_stream(*s, id, bits); });
    }
    for (auto& t : threads) t.join();
    wall.push_back(ms_since(start));
    const double b = server_cpu_ms() - t0;
    one.push_back(a);
    many.push_back(b);
    per.push_back((b - a) / std::max(viewers - 1, 1));
  }
  const char quit = 'q';
  if (write(to_child[1], &quit, 1) != 1) {
    // the child exits on the closed pipe anyway
  }
  close(to_child[1]);
  close(from_child[0]);
  waitpid(pid, nullptr, 0);
  cost.one_ms = median(one);
  cost.many_ms = median(many);
  cost.per_viewer_ms = median(per);
  cost.many_wall_ms = median(wall);
  return cost;
}

// --- edits (issue 16 section 3) ---------------------------------------------------------------

/// The value below which a share q of `v` lies (nearest rank).
double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const std::size_t rank = std::size_t(std::ceil(q * double(v.size())));
  return v[std::min(v.size() - 1, rank > 0 ? rank - 1 : 0)];
}

/// A follower on a channel of its own: streams every level, lossless, and records when it holds
/// each version's finest level.
class Follower {
 public:
  Follower(const std::string& address, const std::string& id, bool deltas,
           bool positions_only = false) {
    grpc::ChannelArguments args;
    args.SetMaxReceiveMessageSize(64 << 20);
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    stub_ = v1::Mps::NewStub(
        grpc::CreateCustomChannel(address, grpc::InsecureChannelCredentials(), args));
    thread_ = std::thread([this, id, deltas, positions_only] { run(id, deltas, positions_only); });
  }
  ~Follower() {
    context_.TryCancel();
    thread_.join();
  }
  /// When the finest level of `version` (or a later one) was held; throws after 60 s.
  Clock::time_point held(std::uint64_t version) {
    std::unique_lock lock(mutex_);
    if (!changed_.wait_for(lock, std::chrono::seconds(60), [&] {
          return !held_.empty() && held_.rbegin()->first >= version;
        })) {
      throw std::runtime_error("the follower did not receive version " + std::to_string(version) +
                               (error_.empty() ? "" : ": " + error_));
    }
    return held_.lower_bound(version)->second;
  }
  /// When level 0 of `version` was held (after held(version) returned).
  Clock::time_point first_held(std::uint64_t version) {
    std::lock_guard lock(mutex_);
    const auto it = first_held_.find(version);
    return it == first_held_.end() ? Clock::time_point{} : it->second;
  }
  std::size_t delta_levels() const { return delta_levels_; }
  std::size_t bytes() const { return bytes_; }

 private:
  void run(const std::string& id, bool deltas, bool positions_only) {
    v1::StreamLevelsRequest request;
    request.set_id(id);
    request.set_follow(true);
    request.set_accept_deltas(deltas);
    request.set_positions_only(positions_only);
    request.mutable_quantization()->set_lossless(true);
    context_.set_deadline(std::chrono::system_clock::now() + std::chrono::hours(1));
    auto reader = stub_->StreamLevels(&context_, request);
    wire::StreamAssembler assembler;
    v1::StreamLevelsResponse message;
    try {
      while (reader->Read(&message)) {
        auto level = assembler.add(message);
        if (!level) continue;
        if (level->delta_base_version != 0) ++delta_levels_;
        bytes_ += level->payload_bytes;
        if (level->level == 0) {
          const auto now = Clock::now();
          std::lock_guard lock(mutex_);
          first_held_[level->version] = now;
        }
        if (level->level + 1 == int(assembler.header().level_count())) {
          const auto now = Clock::now();
          std::lock_guard lock(mutex_);
          held_[level->version] = now;
          changed_.notify_all();
        }
      }
    } catch (const std::exception& e) {
      std::lock_guard lock(mutex_);
      error_ = e.what();
    }
    reader->Finish();
  }

  std::unique_ptr<v1::Mps::Stub> stub_;
  grpc::ClientContext context_;
  std::thread thread_;
  std::mutex mutex_;
  std::condition_variable changed_;
  std::map<std::uint64_t, Clock::time_point> held_;
  std::map<std::uint64_t, Clock::time_point> first_held_;  ///< level 0 of each version
  std::string error_;
  std::atomic<std::size_t> delta_levels_{0};
  std::atomic<std::size_t> bytes_{0};
};

struct EditSeries {
  std::string name;
  std::vector<double> rpc_ms;           ///< client: Edit sent to its answer
  std::vector<double> server_ms;        ///< EditResponse.resynthesis_duration
  std::vector<double> follower_ms;      ///< Edit sent to the delta follower holding the finest level
  std::vector<double> follower_first_ms;  ///< the same, holding the edited level 0
  std::vector<double> whole_follower_ms;  ///< the same, a follower of whole levels
  /// The same, a positions-only follower with deltas (never waits for the finest level's
  /// normals, which the server makes lazily).
  std::vector<double> positions_follower_ms;
  std::vector<double> moved_share;      ///< of level 0
  std::vector<double> synthesized_share;  ///< of the finer levels' points, synthesized again
  std::size_t delta_bytes = 0, whole_bytes = 0;  ///< received by the followers
};

/// The i-th edit of a series: a region around a point of level 0 that holds about `share` of it,
/// lifted along its normal by a tenth of the radius, or a small rotation of the whole level about
/// its centre (alternating in sign, so the model stays in place).
v1::EditRequest edit_request(const std::string& id, const Model& model, std::uint64_t version,
                             int i, bool rigid, double share) {
  v1::EditRequest request;
  request.set_id(id);
  request.set_expected_version(version);
  const PointSet& level = model.level(0);
  if (rigid) {
    const Vec3 c = bounding_box(level.positions).center();
    const double angle = (i % 2 == 0 ? 1 : -1) * 0.02;
    Affine3x4 m = identity_affine();
    m(0, 0) = std::cos(angle);
    m(0, 1) = -std::sin(angle);
    m(1, 0) = std::sin(angle);
    m(1, 1) = std::cos(angle);
    m.col(3) = c - m.leftCols<3>() * c;
    request.mutable_affine()->set_level(0);
    wire::to_proto(m, request.mutable_affine()->mutable_transform());
    return request;
  }
  const std::size_t at = std::size_t(i) * 7919 % level.size();
  const Vec3 center = level.positions[at];
  std::vector<double> d(level.size());
  for (std::size_t j = 0; j < level.size(); ++j) d[j] = (level.positions[j] - center).norm();
  const std::size_t k = std::min(level.size() - 1, std::size_t(share * double(level.size())));
  std::nth_element(d.begin(), d.begin() + std::ptrdiff_t(k), d.end());
  const double radius = d[k];  // points strictly closer move: at most `share` of the level
  Affine3x4 m = identity_affine();
  m.col(3) = 0.1 * radius * level.normals[at];
  v1::RegionEdit* region = request.mutable_region();
  region->set_level(0);
  wire::to_proto(m, region->mutable_transform());
  wire::to_proto(center, region->mutable_center());
  region->set_radius(radius);
  return request;
}

/// `edits` edits through `stub`, each followed by both followers holding its finest level.
EditSeries run_edits(const std::string& name, v1::Mps::Stub& stub, server::Registry& registry,
                     const std::string& id, const std::string& address, int edits, bool rigid,
                     double share, bool wait_for_levels) {
  EditSeries out;
  out.name = name;
  for (const int kind : {0, 1, 2}) {  // deltas, whole levels, positions only with deltas
    const bool deltas = kind != 1;
    // One follower at a time: two would share the two cores with the edit they measure.
    Follower follower(address, id, deltas, kind == 2);
    follower.held(registry.snapshot(id).version);
    for (int i = 0; i < edits; ++i) {
      const server::Snapshot before = registry.snapshot(id);
      v1::EditRequest request = edit_request(id, *before.model, before.version, i, rigid, share);
      request.set_wait_for_levels(wait_for_levels);
      grpc::ClientContext context;
      context.set_deadline(std::chrono::system_clock::now() + std::chrono::minutes(1));
      v1::EditResponse response;
      const auto sent = Clock::now();
      const grpc::Status status = stub.Edit(&context, request, &response);
      const double rpc = ms_since(sent);
      if (!status.ok()) throw std::runtime_error("edit failed: " + status.error_message());
      const double follower_ms =
          std::chrono::duration<double, std::milli>(follower.held(response.version()) - sent)
              .count();
      if (kind != 0) {
        (kind == 1 ? out.whole_follower_ms : out.positions_follower_ms).push_back(follower_ms);
        continue;
      }
      out.rpc_ms.push_back(rpc);
      out.server_ms.push_back(1000 * wire::seconds(response.resynthesis_duration()));
      out.follower_ms.push_back(follower_ms);
      out.follower_first_ms.push_back(
          std::chrono::duration<double, std::milli>(follower.first_held(response.version()) - sent)
              .count());
      const Model& after = *registry.snapshot(id).model;
      out.moved_share.push_back(double(response.points_moved()) / double(after.level(0).size()));
      std::size_t synthesized = 0, points = 0;
      for (const LevelResynthesis& r : after.resynthesis()) {
        if (r.level == 0) continue;
        synthesized += r.synthesized;
        points += r.points;
      }
      out.synthesized_share.push_back(double(synthesized) / double(std::max<std::size_t>(points, 1)));
    }
    if (kind != 2) (deltas ? out.delta_bytes : out.whole_bytes) = follower.bytes();
  }
  return out;
}

struct CoreTimes {
  std::vector<double> incremental_ms, full_ms;
  std::vector<double> speedup;  ///< full / incremental of each edit, measured back to back
  bool identical = true;
};

/// The core alone: Model::deformed (incremental) against a full synthesis of the same edited
/// level 0 (Model::restored from it), for `edits` region edits of `model`; checks they agree.
CoreTimes core_resynthesis(const Model& model, int edits, double share) {
  CoreTimes out;
  for (int i = 0; i < edits; ++i) {
    const v1::EditRequest request = edit_request("", model, 0, i, false, share);
    PointSet level = model.level(0);
    transform_region(level, wire::affine(request.region().transform()),
                     wire::vec3(request.region().center(), true, "center"),
                     request.region().radius(), model.hierarchy().normal_k);
    auto t = Clock::now();
    const Model incremental = model.deformed(0, level);
    out.incremental_ms.push_back(ms_since(t));
    t = Clock::now();
    const Model full =
        Model::restored(model.hierarchy_ptr(), model.synthesis_options(), {incremental.level(0)});
    out.full_ms.push_back(ms_since(t));
    out.speedup.push_back(out.full_ms.back() / out.incremental_ms.back());
    for (int l = 0; l < model.level_count(); ++l) {
      const PointSet& a = incremental.level(l);
      const PointSet& b = full.level(l);
      out.identical = out.identical && a.positions.size() == b.positions.size() &&
                      std::memcmp(a.positions.data(), b.positions.data(),
                                  a.positions.size() * sizeof(Vec3)) == 0 &&
                      std::memcmp(a.normals.data(), b.normals.data(),
                                  a.normals.size() * sizeof(Vec3)) == 0;
    }
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"mps-service-bench: streaming figures of the mps service (issue 3)"};
  std::string model_path = std::string(MPS_SHARED_DATA_DIR) + "/happy-1m.ply";
  std::size_t every = 8;
  std::size_t generated = 134000;
  int bits = 14;
  int repeats = 7;
  app.add_option("--model", model_path, "PLY/Draco model; every --every-th point is kept")
      ->capture_default_str();
  app.add_option("--every", every, "keep every n-th point of the model")->capture_default_str();
  app.add_option("--generate", generated, "points of the generated model when --model is absent")
      ->capture_default_str();
  app.add_option("--bits", bits, "position bits of the quantized streams")->capture_default_str();
  app.add_option("--repeats", repeats, "streams per measurement (the median is reported)")
      ->capture_default_str();
  int viewers = 16;
  int viewer_rounds = 5;
  app.add_option("--viewers", viewers,
                 "concurrent points-mode streams of the server-CPU-per-viewer measurement (0: "
                 "skip it)")
      ->capture_default_str();
  app.add_option("--viewer-rounds", viewer_rounds, "rounds of that measurement (median)")
      ->capture_default_str();
  std::size_t max_cluster_size = 0;
  app.add_option("--max-cluster-size", max_cluster_size,
                 "clusters of the analysis end between about half this and this size (0: the "
                 "default, 5, about 1/3 of the points per level; 8 gives about 1/4): what the "
                 "level ratio costs in bytes (issue 28)")
      ->capture_default_str();
  int edits = 20;
  double edit_share = 0.05;
  bool igea = false;
  bool streams = true;
  app.add_option("--edits", edits,
                 "edits per series of the edit measurement (region, then rigid; 0: skip it)")
      ->capture_default_str();
  app.add_option("--edit-share", edit_share, "share of level 0 a region edit moves (at most)")
      ->capture_default_str();
  app.add_flag("--igea", igea,
               "the Igea stand-in of mps-bench (134,345 points of --model, seeded subset) "
               "instead of every --every-th point");
  app.add_flag("!--no-streams", streams, "skip the stream table (time to levels, bytes)");
  bool wait_for_levels = false;
  app.add_flag("--wait-for-levels", wait_for_levels,
               "edits answer after every level is made (EditRequest.wait_for_levels)");
  CLI11_PARSE(app, argc, argv);

  PointSet input;
  std::string model_name;
  if (std::filesystem::exists(model_path)) {
    const PointSet full = read_point_set(model_path);
    if (igea) {
      input = bench::random_subset(full, bench::kIgeaPoints, bench::kSubsetSeed);
      model_name = std::filesystem::path(model_path).filename().string() +
                   ", Igea stand-in (134,345-point seeded subset)";
    } else {
      for (std::size_t i = 0; i < full.size(); i += std::max<std::size_t>(every, 1)) {
        input.positions.push_back(full.positions[i]);
        if (full.has_normals()) input.normals.push_back(full.normals[i]);
      }
      model_name = std::filesystem::path(model_path).filename().string() + " every " +
                   std::to_string(every) + "th point";
    }
  } else {
    input = bumpy_sphere(generated);
    model_name = "generated bumpy sphere";
  }
  std::fprintf(stderr, "%s: %zu points; analysing...\n", model_name.c_str(), input.size());

  const auto analysis_start = Clock::now();
  AnalysisOptions analysis_options = wire::analysis_options(v1::AnalysisOptions{});
  if (max_cluster_size > 0) analysis_options.coarsening.clustering.max_cluster_size = max_cluster_size;
  server::AnalysisOutcome outcome = server::run_analysis(
      input, analysis_options, wire::synthesis_variant(v1::SYNTHESIS_VARIANT_UNSPECIFIED));
  const double analysis_s = ms_since(analysis_start) / 1000;
  const Model& model = *outcome.model;
  const int finest = model.level_count() - 1;

  ViewerCost viewer_cost;
  if (viewers > 1) {
    std::fprintf(stderr, "server CPU of 1 and of %d concurrent streams...\n", viewers);
    viewer_cost = measure_viewers(input, outcome, viewers, bits, std::max(viewer_rounds, 1));
  }

  server::Limits limits;
  server::Registry registry(limits);
  const std::string id = registry.add("bench", input);
  std::uint64_t version = registry.install(id, 0, outcome.model, outcome.stats);
  server::MpsService service(registry);
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
  builder.SetMaxReceiveMessageSize(int(limits.max_message_bytes));
  builder.SetMaxSendMessageSize(int(limits.max_message_bytes));
  builder.RegisterService(&service);
  const std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  grpc::ChannelArguments channel_args;
  channel_args.SetMaxReceiveMessageSize(int(limits.max_message_bytes));
  const auto channel = grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port),
                                                 grpc::InsecureChannelCredentials(), channel_args);
  const auto stub = v1::Mps::NewStub(channel);

  const Scalar finest_side = bounding_box(model.level(finest).positions).largest_side();
  struct Row {
    std::string name;
    v1::TransferMode mode;
    bool lossless;
    bool progressive = false;
    bool grouped = false;
    /// Its payloads were prepared in the background (StreamPreparer) before it asked; prepare_ms
    /// is the time from the version's install to the preparation's end (median).
    bool prepared = false;
    double prepare_ms = 0;
    double first_ms = 0, last_ms = 0;
    std::size_t bytes = 0;
    double rms_server = 0, rms_input = 0;
    std::vector<LevelFieldBits> fields = {};  // details mode: per level and field
    std::vector<double> later_ms = {};        // later viewers of the same version (cached)
  };
  std::vector<Row> rows = {{"points, quantized", v1::TRANSFER_MODE_POINTS, false},
                           {"details, quantized", v1::TRANSFER_MODE_DETAILS, false},
                           {"points, lossless", v1::TRANSFER_MODE_POINTS, true},
                           {"details, lossless", v1::TRANSFER_MODE_DETAILS, true},
                           {"points, positions, any order, spacing bits", v1::TRANSFER_MODE_POINTS,
                            false, true},
                           {"details, quantized, any order (grouped, closed loop)",
                            v1::TRANSFER_MODE_DETAILS, false, false, true},
                           {"the same, prepared in the background (--prepare-streams)",
                            v1::TRANSFER_MODE_DETAILS, false, false, true, true}};
  stream(*stub, id, v1::TRANSFER_MODE_POINTS, false, bits);  // warm the channel
  if (!streams) rows.clear();
  for (Row& row : rows) {
    std::vector<double> first, last, prepare;
    StreamRun run;
    std::optional<server::StreamPreparer> preparer;
    if (row.prepared) preparer.emplace(registry, server::prepared_stream_requests({"any-order-details"}));
    for (int r = 0; r < std::max(repeats, 1); ++r) {
      // A new version of the same model before each stream: its payloads are not cached yet,
      // so every stream measures a first viewer (encoding included), as before the cache.
      const auto installed = Clock::now();
      registry.install(id, version, outcome.model);
      ++version;
      if (preparer) {
        preparer->wait_idle();
        prepare.push_back(std::chrono::duration<double, std::milli>(Clock::now() - installed).count());
      }
      run = stream(*stub, id, row.mode, row.lossless, bits, row.progressive, row.grouped);
      first.push_back(run.first_ms);
      last.push_back(run.last_ms);
    }
    // Later viewers of the last version: every payload comes from the cache.
    for (int r = 0; r < std::max(repeats, 1); ++r) {
      row.later_ms.push_back(
          stream(*stub, id, row.mode, row.lossless, bits, row.progressive, row.grouped).last_ms);
    }
    if (row.mode == v1::TRANSFER_MODE_DETAILS) row.fields = field_bits(run);
    row.first_ms = median(first);
    row.last_ms = median(last);
    if (!prepare.empty()) row.prepare_ms = median(prepare);
    row.bytes = run.bytes;
    const PointSet& got = run.levels.back().points;
    // Reordered: no point-to-point error (see the budget below and tests/service/byte_budget_test).
    if (row.progressive || row.grouped) continue;
    row.rms_server = point_error(got.positions, model.level(finest).positions, finest_side).rms;
    row.rms_input = point_error(got.positions, input.positions, finest_side).rms;
  }
  // One download of the finest level at the same bits: draco_encoder -point_cloud -qp BITS -cl 7
  // (positions, kd-tree), the reference of the progressive budget.
  wire::PointEncoding single;
  single.position_bits = bits;
  single.with_normals = false;
  single.any_order = true;
  single.speed = 3;
  const std::size_t single_shot = wire::encode_points(model.level(finest), single).size();
  const std::size_t progressive_bytes = rows.size() > 4 ? rows[4].bytes : 0;  // 0: --no-streams
  // Edits: the core alone first (on the analysed model), then through the server.
  CoreTimes core;
  std::vector<EditSeries> series;
  if (edits > 0) {
    std::fprintf(stderr, "core: %d region edits, incremental and full...\n", edits);
    core = core_resynthesis(model, edits, edit_share);
    const std::string address = "127.0.0.1:" + std::to_string(port);
    std::fprintf(stderr, "edits through the server...\n");
    series.push_back(run_edits("region, <= " + std::to_string(int(edit_share * 100 + 0.5)) +
                                   " % of level 0",
                               *stub, registry, id, address, edits, false, edit_share,
                               wait_for_levels));
    series.push_back(run_edits("rigid, all of level 0", *stub, registry, id, address, edits,
                               true, 0, wait_for_levels));
  }
  server->Shutdown();

  const auto kd = draco_single_shot(input, true);
  const auto seq = draco_single_shot(input, false);
  const Row details = rows.size() > 1 ? rows[1] : Row{};
  const double kd_eq = rows.empty() ? 1 : draco_bytes_at(kd, details.rms_server);
  const double seq_eq = rows.empty() ? 1 : draco_bytes_at(seq, details.rms_server);

  utsname un{};
  uname(&un);
  std::string levels_json, levels_md;
  for (int l = 0; l <= finest; ++l) {
    levels_json += (l ? "," : "") + std::to_string(model.level(l).size());
    levels_md += (l ? ", " : "") + std::to_string(model.level(l).size());
  }
  std::printf("{\n  \"model\": \"%s\", \"points\": %zu, \"levels\": [%s], \"analysis_s\": %.2f,\n",
              model_name.c_str(), input.size(), levels_json.c_str(), analysis_s);
  std::printf("  \"machine\": {\"nproc\": %u, \"cpu\": \"%s\", \"kernel\": \"%s\", "
              "\"compiler\": \"%s\"},\n  \"bits\": %d, \"repeats\": %d,\n  \"streams\": [\n",
              std::thread::hardware_concurrency(), mps::bench::cpu_model().c_str(), un.release, __VERSION__,
              bits, repeats);
  for (std::size_t i = 0; i < rows.size(); ++i) {
    const Row& r = rows[i];
    char rms[96] = "\"finest_rms_vs_server\": null, \"finest_rms_vs_input\": null";  // reordered
    if (!r.progressive && !r.grouped) {
      std::snprintf(rms, sizeof rms, "\"finest_rms_vs_server\": %.3g, \"finest_rms_vs_input\": %.3g",
                    r.rms_server, r.rms_input);
    }
    std::printf("    {\"stream\": \"%s\", \"first_level_ms\": %.2f, \"last_level_ms\": %.2f, "
                "\"bytes\": %zu, \"later_viewer_last_level_ms\": %.2f, \"prepared_in_ms\": %.1f, "
                "%s}%s\n",
                r.name.c_str(), r.first_ms, r.last_ms, r.bytes, median(r.later_ms), r.prepare_ms,
                rms,
                i + 1 < rows.size() ? "," : "");
  }
  std::printf("  ],\n  \"server_cpu_per_viewer\": {\"viewers\": %d, \"rounds\": %d, "
              "\"cold_first_stream_ms\": %.2f, \"one_stream_ms\": %.2f, \"concurrent_ms\": %.2f, "
              "\"per_additional_viewer_ms\": %.2f, \"concurrent_wall_ms\": %.1f},\n",
              viewer_cost.viewers, viewer_cost.rounds, viewer_cost.cold_first_ms,
              viewer_cost.one_ms, viewer_cost.many_ms, viewer_cost.per_viewer_ms,
              viewer_cost.many_wall_ms);
  std::printf("  \"single_shot_finest_positions_bytes\": %zu, \"progressive_over_single_shot\": "
              "%.3f, \"bits_per_point\": {\"single_shot\": %.2f, \"progressive_stream\": %.2f},\n",
              single_shot, double(progressive_bytes) / double(single_shot),
              8.0 * double(single_shot) / double(model.level(finest).size()),
              8.0 * double(progressive_bytes) / double(model.level(finest).size()));
  std::printf("  \"draco_single_shot_at_details_error\": {\"kd_tree_bytes\": %.0f, "
              "\"sequential_bytes\": %.0f, \"details_over_kd_tree\": %.3f, "
              "\"details_over_sequential\": %.3f},\n",
              kd_eq, seq_eq, double(details.bytes) / kd_eq, double(details.bytes) / seq_eq);
  std::printf("  \"core_region_edit\": {\"edits\": %d, \"incremental_ms_p50\": %.1f, "
              "\"incremental_ms_p95\": %.1f, \"full_ms_p50\": %.1f, \"full_ms_p95\": %.1f, "
              "\"speedup_p50\": %.2f, \"bit_identical\": %s},\n  \"edits\": [\n",
              edits, percentile(core.incremental_ms, 0.5), percentile(core.incremental_ms, 0.95),
              percentile(core.full_ms, 0.5), percentile(core.full_ms, 0.95),
              percentile(core.speedup, 0.5), core.identical ? "true" : "false");
  for (std::size_t i = 0; i < series.size(); ++i) {
    const EditSeries& e = series[i];
    std::printf("    {\"edit\": \"%s\", \"count\": %zu, \"moved_share_p50\": %.4f, "
                "\"synthesized_share_p50\": %.4f, \"rpc_ms_p50\": %.1f, \"rpc_ms_p95\": %.1f, "
                "\"server_resynthesis_ms_p50\": %.1f, \"follower_level0_ms_p50\": %.1f, "
                "\"follower_ms_p50\": %.1f, "
                "\"follower_ms_p95\": %.1f, \"whole_level_follower_ms_p50\": %.1f, "
                "\"whole_level_follower_ms_p95\": %.1f, "
                "\"positions_only_follower_ms_p50\": %.1f, "
                "\"positions_only_follower_ms_p95\": %.1f, \"delta_follower_bytes\": %zu, "
                "\"whole_level_follower_bytes\": %zu}%s\n",
                e.name.c_str(), e.rpc_ms.size(), percentile(e.moved_share, 0.5),
                percentile(e.synthesized_share, 0.5), percentile(e.rpc_ms, 0.5),
                percentile(e.rpc_ms, 0.95), percentile(e.server_ms, 0.5),
                percentile(e.follower_first_ms, 0.5), percentile(e.follower_ms, 0.5),
                percentile(e.follower_ms, 0.95), percentile(e.whole_follower_ms, 0.5),
                percentile(e.whole_follower_ms, 0.95), percentile(e.positions_follower_ms, 0.5),
                percentile(e.positions_follower_ms, 0.95), e.delta_bytes, e.whole_bytes,
                i + 1 < series.size() ? "," : "");
  }
  std::printf("  ]\n}\n");

  std::printf("\n%s, %zu points, levels %s (analysis %.1f s, not part of the streams)\n\n",
              model_name.c_str(), input.size(), levels_md.c_str(), analysis_s);
  std::printf("| stream (%d bits when quantized) | first level | last level decoded | later viewer, "
              "last level | bytes | finest RMS vs server | vs input |\n"
              "|---|---|---|---|---|---|---|\n", bits);
  for (const Row& r : rows) {
    if (r.progressive || r.grouped) {
      std::printf("| %s | %.1f ms | %.1f ms | %.1f ms | %zu | reordered | reordered |\n",
                  r.name.c_str(), r.first_ms, r.last_ms, median(r.later_ms), r.bytes);
      if (r.prepared) {
        std::printf("| (its preparation, from the version's install) | | %.1f ms | | | | |\n",
                    r.prepare_ms);
      }
      continue;
    }
    std::printf("| %s | %.1f ms | %.1f ms | %.1f ms | %zu | %.3g | %.3g |\n", r.name.c_str(),
                r.first_ms, r.last_ms, median(r.later_ms), r.bytes, r.rms_server, r.rms_input);
  }
  for (const Row& r : rows) {
    if (!r.fields.empty() && !r.prepared) print_field_bits(r.name, r.fields);
  }
  std::printf("\n| the whole stream against one download of the finest level (%d bits, positions, "
              "kd-tree, -cl 7: %zu bytes, %.2f bits per point) | bytes | ratio |\n|---|---|---|\n",
              bits, single_shot, 8.0 * double(single_shot) / double(model.level(finest).size()));
  for (const Row& r : rows) {
    std::printf("| %s | %zu | %.2f |\n", r.name.c_str(), r.bytes,
                double(r.bytes) / double(single_shot));
  }
  std::printf("\n| Draco once over the input (positions) at details mode's RMS %.3g | bytes | "
              "details / Draco |\n|---|---|---|\n", details.rms_server);
  std::printf("| kd-tree (reorders points) | %.0f | %.2f |\n", kd_eq, double(details.bytes) / kd_eq);
  std::printf("| sequential (keeps order) | %.0f | %.2f |\n", seq_eq,
              double(details.bytes) / seq_eq);
  if (!series.empty()) {
    std::printf("\n| core, %d region edits of level 0 | p50 | p95 |\n|---|---|---|\n", edits);
    std::printf("| incremental (Model::deformed) | %.1f ms | %.1f ms |\n",
                percentile(core.incremental_ms, 0.5), percentile(core.incremental_ms, 0.95));
    std::printf("| full synthesis of the same level 0 | %.1f ms | %.1f ms |\n",
                percentile(core.full_ms, 0.5), percentile(core.full_ms, 0.95));
    std::printf("| full / incremental, edit by edit | %.2f | |\n", percentile(core.speedup, 0.5));
    std::printf("| bit-identical | %s | |\n", core.identical ? "yes" : "NO");
    std::printf("\n| edit, %d each | moved | synthesized again | edit RPC p50 / p95 | server, "
                "before answering, p50 | follower (deltas) holds level 0 p50 | follower (deltas) "
                "holds finest p50 / p95 | follower (whole levels) p50 / p95 | positions-only "
                "follower (deltas) p50 / p95 |\n"
                "|---|---|---|---|---|---|---|---|---|\n",
                edits);
    for (const EditSeries& e : series) {
      std::printf("| %s | %.1f %% | %.1f %% | %.1f / %.1f ms | %.1f ms | %.1f ms | %.1f / %.1f ms "
                  "| %.1f / %.1f ms | %.1f / %.1f ms |\n",
                  e.name.c_str(), 100 * percentile(e.moved_share, 0.5),
                  100 * percentile(e.synthesized_share, 0.5), percentile(e.rpc_ms, 0.5),
                  percentile(e.rpc_ms, 0.95), percentile(e.server_ms, 0.5),
                  percentile(e.follower_first_ms, 0.5), percentile(e.follower_ms, 0.5),
                  percentile(e.follower_ms, 0.95),
                  percentile(e.whole_follower_ms, 0.5), percentile(e.whole_follower_ms, 0.95),
                  percentile(e.positions_follower_ms, 0.5),
                  percentile(e.positions_follower_ms, 0.95));
    }
  }
  if (viewer_cost.viewers > 1) {
    std::printf("\n| server CPU, points mode at %d bits | first stream (cold) | one stream | %d "
                "concurrent | per additional viewer | wall of the %d |\n"
                "|---|---|---|---|---|---|\n",
                bits, viewer_cost.viewers, viewer_cost.viewers);
    std::printf("| median of %d rounds | %.1f ms | %.1f ms | %.1f ms | %.2f ms | %.0f ms |\n",
                viewer_cost.rounds, viewer_cost.cold_first_ms, viewer_cost.one_ms,
                viewer_cost.many_ms, viewer_cost.per_viewer_ms, viewer_cost.many_wall_ms);
  }
  return 0;
}
