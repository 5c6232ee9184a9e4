// mps-region-bench (issue 25): bytes and time to first level of a region stream of one object
// in a generated multi-object scene, against the whole scene's stream and against the object
// analysed alone; and the server's time for a repeated region (its payloads cached). In process
// (stream_version, no network, nothing decoded): the figures are the server's time to make and
// hand out the payloads, and the bytes on the wire.
// A benchmark, not a test. Usage: mps-region-bench [objects] [points_per_object].

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include "logic.h"
#include "mps/wire/convert.h"
#include "payload_cache.h"
#include "stream.h"
#include "stream_plan.h"
#include "sysinfo.h"

namespace {

using namespace mps;
using Clock = std::chrono::steady_clock;

// A bumpy unit sphere of n points (a Fibonacci lattice), centred at `c`.
PointSet bumpy_sphere(std::size_t n, const Vec3& c) {
  PointSet out;
  const double golden = M_PI * (3 - std::sqrt(5.0));
  for (std::size_t i = 0; i < n; ++i) {
    const double z = 1 - 2 * (double(i) + 0.5) / double(n);
    const double r = std::sqrt(1 - z * z), phi = golden * double(i);
    const Vec3 u(r * std::cos(phi), r * std::sin(phi), z);
    const double bump = 1 + 0.05 * std::sin(6 * std::acos(z)) * std::cos(6 * phi);
    out.positions.push_back(c + bump * u);
  }
  return out;
}

struct Figures {
  std::size_t bytes = 0, first_bytes = 0, points = 0, finest_points = 0;
  double first_ms = 0, total_ms = 0;
};

Figures stream(const std::shared_ptr<const Model>& model, const v1::StreamLevelsRequest& request,
               server::PayloadCache* cache) {
  const server::Snapshot snapshot{model, 1};
  const server::StreamPlan plan = server::plan_stream(*model, request);
  Figures f;
  const auto start = Clock::now();
  server::stream_version(
      "h", snapshot, plan,
      [&](const v1::StreamLevelsResponse& m) {
        if (m.has_chunk()) f.bytes += m.chunk().data().size();
        if (m.has_chunk() && m.chunk().level() == 0) f.first_bytes += m.chunk().data().size();
        if (m.has_chunk() && m.chunk().chunk_index() + 1 == m.chunk().chunk_count() &&
            m.chunk().level() == 0) {
          f.first_ms = std::chrono::duration<double, std::milli>(Clock::now() - start).count();
        }
        // The server's side alone: no decoding here (a client's cost, not the server's).
        if (m.has_chunk() && m.chunk().chunk_index() + 1 == m.chunk().chunk_count()) {
          f.points += m.chunk().point_count();
          f.finest_points = m.chunk().point_count();
        }
        return true;
      },
      [] { return false; }, cache);
  f.total_ms = std::chrono::duration<double, std::milli>(Clock::now() - start).count();
  return f;
}

// The fastest of three runs (the machine may be loaded; bytes are the same every run). A warm-up
// run first: the finest level's normals are made on first read (SynthesisOptions::lazy_normals).
Figures best_of_three(const std::shared_ptr<const Model>& model,
                      const v1::StreamLevelsRequest& request, server::PayloadCache* cache) {
  stream(model, request, nullptr);
  Figures best = stream(model, request, cache);
  for (int i = 0; i < 2; ++i) {
    const Figures f = stream(model, request, cache);
    best.first_ms = std::min(best.first_ms, f.first_ms);
    best.total_ms = std::min(best.total_ms, f.total_ms);
  }
  return best;
}

void row(const char* name, const Figures& f, const Figures& alone) {
  std::printf("| %s | %zu | %zu | %.0f | %.2f | %.1f | %.1f | %.2f |\n", name, f.finest_points,
              f.bytes, double(f.first_bytes), double(f.bytes) / double(alone.bytes), f.first_ms,
              f.total_ms, f.first_ms / alone.first_ms);
}

}  // namespace

int main(int argc, char** argv) {
  const int objects = argc > 1 ? std::atoi(argv[1]) : 6;
  const std::size_t per_object = argc > 2 ? std::size_t(std::atoll(argv[2])) : 60000;
  const bench::SystemInfo info = bench::collect_system_info();
  std::printf("machine: %s, %s; commit %s; load before: %s\n", info.cpu_model.c_str(),
              info.hostname.c_str(), info.commit.c_str(), bench::load_average().c_str());
  PointSet scene;
  for (int i = 0; i < objects; ++i) {
    const PointSet o = bumpy_sphere(per_object, Vec3(3.0 * (i % 3), 3.0 * (i / 3), 0));
    scene.positions.insert(scene.positions.end(), o.positions.begin(), o.positions.end());
  }
  const PointSet object = bumpy_sphere(per_object, Vec3::Zero());
  v1::AnalysisOptions options;
  options.set_tile_points(per_object / 2);
  auto t = Clock::now();
  const server::AnalysisOutcome whole = server::run_analysis(scene, options);
  const double scene_s = std::chrono::duration<double>(Clock::now() - t).count();
  t = Clock::now();
  const server::AnalysisOutcome alone = server::run_analysis(object, options);
  const double alone_s = std::chrono::duration<double>(Clock::now() - t).count();
  std::printf("scene: %d objects x %zu points, %d levels, %zu finest tiles, analysed in %.1f s; "
              "object alone: %d levels, analysed in %.1f s\n",
              objects, per_object, whole.model->level_count(), whole.stats.tiles.finest_tiles(),
              scene_s, alone.model->level_count(), alone_s);

  v1::StreamLevelsRequest plain;  // quantized Draco, 14 bits, points mode
  v1::StreamLevelsRequest region = plain;
  v1::BoundingBox* box = region.mutable_region()->mutable_box();
  wire::to_proto(Vec3(-1.1, -1.1, -1.1), box->mutable_min());
  wire::to_proto(Vec3(1.1, 1.1, 1.1), box->mutable_max());
  server::PayloadCache cache;
  cache.set_room([] { return std::size_t(4) << 30; });
  cache.set_current("h", 1);
  const Figures alone_f = best_of_three(alone.model, plain, nullptr);
  const Figures whole_f = best_of_three(whole.model, plain, nullptr);
  const Figures region_cold = best_of_three(whole.model, region, nullptr);
  const Figures region_warm = best_of_three(whole.model, region, &cache);
  std::printf("\n| stream | finest points | bytes | level-0 bytes | bytes / alone | first level "
              "ms | total ms | first / alone |\n|---|---|---|---|---|---|---|---|\n");
  row("object analysed alone, whole stream", alone_f, alone_f);
  row("scene, whole stream", whole_f, alone_f);
  row("scene, region of the object (no cache: filtered and encoded)", region_cold, alone_f);
  row("scene, region of the object (repeated: cached payloads)", region_warm, alone_f);
  // Details mode (quantized, the default steps; and lossless): the region's closure.
  for (const bool lossless : {false, true}) {
    v1::StreamLevelsRequest details;
    details.set_mode(v1::TRANSFER_MODE_DETAILS);
    details.mutable_quantization()->set_lossless(lossless);
    v1::StreamLevelsRequest details_region = details;
    *details_region.mutable_region() = region.region();
    const Figures d_alone = best_of_three(alone.model, details, nullptr);
    const Figures d_whole = best_of_three(whole.model, details, nullptr);
    const Figures d_region = best_of_three(whole.model, details_region, nullptr);
    const Figures p_region = [&] {
      v1::StreamLevelsRequest r = region;
      r.mutable_quantization()->set_lossless(lossless);
      return best_of_three(whole.model, r, nullptr);
    }();
    std::printf("\n%s (bytes / alone: against the object's whole stream in the same mode; "
                "finest points: the last level's details or points sent, before the client's "
                "cut to the box)\n",
                lossless ? "lossless" : "quantized (default bits)");
    row("object analysed alone, whole details stream", d_alone, d_alone);
    row("scene, whole details stream", d_whole, d_alone);
    row("scene, details region of the object", d_region, d_alone);
    row("scene, points region of the object (same quantization)", p_region, d_alone);
  }
  std::printf("\nload after: %s\n", bench::load_average().c_str());
  return 0;
}
