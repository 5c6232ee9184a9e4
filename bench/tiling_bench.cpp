// mps-tiling-bench: tiled analysis at 1M, 4M and 16M points (issue 29). For each size, a model
// composed of copies of a real scan (happy-1m by default, side by side in a grid) or a generated
// height field is analysed tiled and, up to --whole-max-points, as one tile; each run in a child
// process of its own, so that its peak RSS is its own. Prints a table and JSON: seconds, time
// per point, peak RSS, tiles, tiles per second per core, and the points whose details or normals
// were recomputed over a wider context or over their whole level.

#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "igea_stand_in.h"
#include "mps/hierarchy.h"
#include "mps/io.h"
#include "sysinfo.h"

namespace {

using namespace mps;

struct Options {
  std::vector<std::size_t> sizes = {1'000'000, 4'000'000, 16'000'000};
  std::size_t tile_points = 1'000'000;
  std::size_t whole_max_points = 4'000'000;  ///< untiled runs up to this size
  std::string model = MPS_SHARED_DATA_DIR "/happy-1m.ply";
  bool generated = false;
  int threads = 0;
  std::string json_path;
  TilingOptions tiling;  ///< its halos (tile_points is the field above)
};

struct Run {
  std::size_t points = 0;
  bool tiled = false;
  double seconds = 0;
  double peak_rss_mib = 0;
  double cpu_seconds = 0;  ///< user + system of the child, input generation included
  std::size_t finest_tiles = 0;
  std::size_t all_tiles = 0;
  std::size_t recomputed = 0;
  std::size_t recomputed_wider = 0;
  std::size_t tile_computed = 0;
  int levels = 0;
  std::string error;
};

/// A jittered n-point height field over a square whose side grows with sqrt(n): the same
/// sampling density at every size, like a scan that grows.
PointSet height_field(std::size_t n) {
  const std::size_t side = std::size_t(std::ceil(std::sqrt(double(n))));
  PointSet out;
  out.positions.reserve(n);
  std::uint64_t state = 7;
  for (std::size_t i = 0; i < n; ++i) {
    const double u = double(i % side) + 0.4 * (double(bench::splitmix64(state) >> 11) / 9.0e15 - 0.5);
    const double v = double(i / side) + 0.4 * (double(bench::splitmix64(state) >> 11) / 9.0e15 - 0.5);
    const double z = 3 * std::sin(u * 0.05) * std::cos(v * 0.07) + 0.3 * std::sin(u * 0.9 + v * 0.4);
    out.positions.emplace_back(u, v, z);
  }
  return out;
}

/// `n` points: whole copies of `model` in a grid (each 1.2 bounding boxes from the next), then a
/// seeded subset of one more copy.
PointSet composed(const PointSet& model, std::size_t n) {
  const BoundingBox box = bounding_box(model.positions);
  const Vec3 step = 1.2 * box.extent();
  const std::size_t copies = (n + model.size() - 1) / model.size();
  const std::size_t columns = std::size_t(std::ceil(std::sqrt(double(copies))));
  PointSet out;
  out.positions.reserve(n);
  if (model.has_normals()) out.normals.reserve(n);
  for (std::size_t c = 0; out.size() < n; ++c) {
    const Vec3 shift(step.x() * double(c % columns), step.y() * double(c / columns), 0);
    const std::size_t left = n - out.size();
    const PointSet part =
        left >= model.size() ? model : bench::random_subset(model, left, bench::kSubsetSeed + c);
    for (const Vec3& p : part.positions) out.positions.push_back(p + shift);
    if (model.has_normals()) {
      out.normals.insert(out.normals.end(), part.normals.begin(), part.normals.end());
    }
  }
  return out;
}

Run analyse_once(const Options& o, std::size_t n, bool tiled) {
  Run run;
  run.points = n;
  run.tiled = tiled;
  const PointSet input = o.generated ? height_field(n) : composed(read_point_set(o.model), n);
  AnalysisOptions options;
  options.threads = o.threads;
  options.tiling = o.tiling;
  options.tiling.tile_points = tiled ? o.tile_points : 0;
  const auto start = std::chrono::steady_clock::now();
  const AnalysisResult result = analyze(input, options);
  run.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  run.levels = result.hierarchy.level_count();
  const TileLayout& tiles = result.stats.tiles;
  run.finest_tiles = tiles.finest_tiles();
  for (const auto& level : tiles.levels) {
    for (const LevelTile& t : level) run.all_tiles += t.points > 0;
  }
  run.recomputed = tiles.recomputed_whole;
  run.recomputed_wider = tiles.recomputed_wider;
  run.tile_computed = tiles.tile_computed;
  return run;
}

/// One run in a child process: its peak RSS is its own (wait4's ru_maxrss), and OpenMP starts
/// fresh in it.
Run run_in_child(const Options& o, std::size_t n, bool tiled) {
  int fds[2];
  if (pipe(fds) != 0) std::abort();
  const pid_t pid = fork();
  if (pid == 0) {
    close(fds[0]);
    Run r;
    try {
      r = analyse_once(o, n, tiled);
    } catch (const std::exception& e) {
      r.error = e.what();
    }
    std::ostringstream s;
    s << r.seconds << ' ' << r.finest_tiles << ' ' << r.all_tiles << ' ' << r.recomputed << ' '
      << r.recomputed_wider << ' ' << r.tile_computed << ' ' << r.levels << ' ' << (r.error.empty() ? "-" : r.error);
    const std::string text = s.str();
    if (write(fds[1], text.data(), text.size()) < 0) _exit(3);
    _exit(0);
  }
  close(fds[1]);
  std::string text;
  char buffer[4096];
  for (ssize_t got; (got = read(fds[0], buffer, sizeof buffer)) > 0;) text.append(buffer, std::size_t(got));
  close(fds[0]);
  int status = 0;
  struct rusage usage {};
  wait4(pid, &status, 0, &usage);
  Run r;
  r.points = n;
  r.tiled = tiled;
  std::istringstream s(text);
  s >> r.seconds >> r.finest_tiles >> r.all_tiles >> r.recomputed >> r.recomputed_wider >>
      r.tile_computed >> r.levels;
  std::getline(s >> std::ws, r.error);
  if (r.error == "-") r.error.clear();
  if (text.empty()) r.error = "the child ended with status " + std::to_string(status);
  r.peak_rss_mib = double(usage.ru_maxrss) / 1024.0;
  r.cpu_seconds = double(usage.ru_utime.tv_sec + usage.ru_stime.tv_sec) +
                  1e-6 * double(usage.ru_utime.tv_usec + usage.ru_stime.tv_usec);
  return r;
}

std::vector<std::size_t> sizes_of(const std::string& list) {
  std::vector<std::size_t> out;
  std::stringstream s(list);
  for (std::string item; std::getline(s, item, ',');) out.push_back(std::stoul(item));
  return out;
}

Options parse(int argc, char** argv) {
  Options o;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const auto value = [&] {
      if (i + 1 >= argc) throw std::invalid_argument(a + " needs a value");
      return std::string(argv[++i]);
    };
    if (a == "--points") o.sizes = sizes_of(value());
    else if (a == "--tile-points") o.tile_points = std::stoul(value());
    else if (a == "--whole-max-points") o.whole_max_points = std::stoul(value());
    else if (a == "--model") o.model = value();
    else if (a == "--coarsening-halo") o.tiling.coarsening_halo = std::stod(value());
    else if (a == "--detail-halo") o.tiling.detail_halo = std::stod(value());
    else if (a == "--generated") o.generated = true;
    else if (a == "--threads") o.threads = std::stoi(value());
    else if (a == "--tile-threads") o.tiling.tile_threads = std::stoi(value());
    else if (a == "--clustering-grid") o.tiling.clustering_grid = std::stod(value());
    else if (a == "--json") o.json_path = value();
    else if (a == "--help" || a == "-h") {
      std::printf(
          "mps-tiling-bench [--points N,N,...] [--tile-points N] [--whole-max-points N]\n"
          "                 [--model FILE | --generated] [--threads N] [--tile-threads N]\n"
          "                 [--json FILE] [--coarsening-halo H] [--detail-halo H]\n"
          "                 [--clustering-grid G]\n"
          "Tiled analysis of models of each size (copies of FILE, default happy-1m, or a\n"
          "generated height field), and untiled up to --whole-max-points (default 4000000).\n"
          "--tile-threads: tiles analysed at once, sharing the threads (default 1).\n"
          "--clustering-grid: TilingOptions::clustering_grid (default 8; 0: top-down).\n");
      std::exit(0);
    } else {
      throw std::invalid_argument("unknown option " + a + " (see --help)");
    }
  }
  return o;
}

}  // namespace

int main(int argc, char** argv) {
  Options o;
  try {
    o = parse(argc, argv);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "mps-tiling-bench: %s\n", e.what());
    return 2;
  }
  const mps::bench::SystemInfo system = mps::bench::collect_system_info();
  const unsigned cores = o.threads > 0 ? unsigned(o.threads) : std::thread::hardware_concurrency();
  std::printf("machine: %s, %u logical CPUs; load before: %s\n", system.cpu_model.c_str(),
              system.logical_cpus, mps::bench::load_average().c_str());
  std::printf("%10s %6s %8s %8s %9s %10s %8s %9s %12s %s\n", "points", "tiled", "seconds",
              "cpu s", "us/point",
              "peak MiB", "tiles", "tiles/s/c", "recomputed", "levels");
  std::ostringstream json;
  json << "{\"machine\":\"" << system.cpu_model << "\",\"cpus\":" << system.logical_cpus
       << ",\"commit\":\"" << system.commit << "\",\"date\":\"" << system.date_utc
       << "\",\"tile_points\":" << o.tile_points << ",\"tile_threads\":" << o.tiling.tile_threads << ",\"clustering_grid\":" << o.tiling.clustering_grid << ",\"input\":\""
       << (o.generated ? "generated height field" : o.model) << "\",\"runs\":[";
  bool first = true;
  for (const std::size_t n : o.sizes) {
    for (const bool tiled : {false, true}) {
      if (!tiled && n > o.whole_max_points) continue;
      const Run r = run_in_child(o, n, tiled);
      if (!r.error.empty()) {
        std::printf("%10zu %6s failed: %s\n", n, tiled ? "yes" : "no", r.error.c_str());
        continue;
      }
      const double per_point = 1e6 * r.seconds / double(n);
      const double tiles_per_core =
          r.all_tiles == 0 ? 0 : double(r.all_tiles) / r.seconds / double(cores);
      std::printf("%10zu %6s %8.1f %8.1f %9.2f %10.0f %8zu %9.3f %12zu %d\n", n,
                  tiled ? "yes" : "no", r.seconds, r.cpu_seconds, per_point, r.peak_rss_mib, r.finest_tiles, tiles_per_core,
                  r.recomputed, r.levels);
      std::fflush(stdout);
      json << (first ? "" : ",") << "{\"points\":" << n << ",\"tiled\":" << (tiled ? "true" : "false")
           << ",\"seconds\":" << r.seconds << ",\"cpu_seconds\":" << r.cpu_seconds
           << ",\"us_per_point\":" << per_point
           << ",\"peak_rss_mib\":" << r.peak_rss_mib << ",\"finest_tiles\":" << r.finest_tiles
           << ",\"tiles\":" << r.all_tiles << ",\"tiles_per_second_per_core\":" << tiles_per_core
           << ",\"recomputed_whole\":" << r.recomputed << ",\"recomputed_wider\":"
           << r.recomputed_wider << ",\"tile_computed\":" << r.tile_computed
           << ",\"levels\":" << r.levels << "}";
      first = false;
    }
  }
  json << "],\"load_after\":\"" << mps::bench::load_average() << "\"}";
  std::printf("%s\n", json.str().c_str());
  if (!o.json_path.empty()) std::ofstream(o.json_path) << json.str() << "\n";
  return 0;
}
