// mps-bench: the paper's Tables 1 and 2 beside our implementation of the multiscale baseline
// (Pauly, Kobbelt, Gross 2006), fidelity and size, scaling with input size (time and peak memory,
// each size in a child process), 1 vs 2 threads, and where the time goes. Markdown on stdout (and
// --markdown FILE), JSON into --json FILE. `mps-bench --help` lists the options.

#include <malloc.h>
#include <unistd.h>

#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <map>
#include <numeric>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "igea_stand_in.h"
#include "knn_internal.h"
#include "mps/error.h"
#include "mps/hierarchy.h"
#include "huge_pages.h"
#include "mps/io.h"
#include "mps/knn.h"
#include "mps/normals.h"
#include "multiscale.h"
#include "pcl_peer.h"
#include "report.h"
#include "sysinfo.h"

namespace fs = std::filesystem;
using namespace mps;
using namespace mps::bench;

namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

const char* const kNotesMarker = "<!-- notes below are hand-written; regenerating keeps them -->";

struct Options {
  std::string data_dir;
  bool use_data_dir = true;
  std::vector<std::string> models;  ///< names (file stems) to keep from the data dir; empty = all
  std::vector<std::string> extra_files;
  bool generated = false;
  std::size_t generated_points = 20000;
  bool igea = true;
  bool igea6 = true;  ///< also the Igea stand-in forced to the paper's 6 levels
  bool baseline = true;
  std::size_t baseline_max_points = 200000;
  bool scaling = true;
  std::vector<double> scaling_fractions{0.1, 0.3, 1.0};
  std::string scaling_model;  ///< path, "generated", or "" = happy-1m when present
  bool threads_run = true;
  std::vector<int> threads_list{1, 2};
  int threads = 0;  ///< for everything but the threads table; 0 = every core
  int repeat = 3;
  bool quick = false;
  /// Alternating pairs (ours, then one PCL MLS pass) on the Igea stand-in and happy-1m; 0: none.
  int pcl_pairs = 3;
  /// Models of the PCL peer: names of models in the run; "igea" is the Igea stand-in.
  std::vector<std::string> pcl_models{"igea", "happy-1m"};
  std::string json_path;
  std::string markdown_path;
  std::string plot_dir;  ///< where time_vs_points.{dat,png} go; "" = no plot
  std::string exe;
};

void usage() {
  std::cout <<
R"(usage: mps-bench [options] [extra.ply ...]
  --data-dir DIR          scans to benchmark (default: $MPS_DATA_DIR, /work/shared/data or
                          <repo>/../shared/data, the first that exists); skipped when absent
  --no-data               do not use the data dir
  --models a,b            only these models of the data dir (file stems, e.g. bunny,fandisk;
                          the Igea stand-in is added unless --no-igea, so --models none
                          leaves only it)
  --generated[=N]         add a generated bumpy sphere of N points (default 20000)
  --no-igea               skip the Igea stand-in (134,345-point subset of happy-1m)
  --no-igea6              skip the Igea stand-in forced to the paper's 6 levels
  --no-baseline           skip the multiscale baseline
  --baseline-max-points N run the baseline on models up to N points (default 200000)
  --no-scaling            skip the scaling runs
  --scaling-fractions f,g fractions of the scaling model (default 0.1,0.3,1)
  --scaling-model PATH    model of the scaling runs (default happy-1m; "generated" allowed)
  --no-threads            skip the 1-vs-2-threads table
  --threads-list a,b      thread counts of that table (default 1,2)
  --threads N             threads of every other run (default 0 = every core)
  --repeat N              timed repetitions, best kept (default 3; 1 above 500k points)
  --quick                 repeat 1, no happy-1m full model, scaling fractions 0.3,1 only
  --pcl-pairs N           alternating pairs of (our analysis and exact synthesis, one PCL
                          MovingLeastSquares pass) on the Igea stand-in and happy-1m, medians
                          of the ratios reported (default 3; 0 or --no-pcl: none; needs a build
                          with PCL)
  --pcl-models a,b        models of the PCL peer (default igea,happy-1m; "igea" = the stand-in)
  --no-pcl                no PCL peer
  --json FILE             write the JSON results
  --markdown FILE         write the Markdown report (text after the notes marker is kept)
  --plot-dir DIR          write time_vs_points.dat/.png there (needs gnuplot)
Like mps-server, mps-bench re-executes itself once with GLIBC_TUNABLES=glibc.malloc.hugetlb=1
(malloc on transparent huge pages; recorded in the results); MPS_NO_HUGE_PAGES=1 or
GLIBC_TUNABLES=glibc.malloc.hugetlb=0 keeps it from doing so.
)";
}

std::vector<std::string> split_list(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream in(s);
  std::string item;
  while (std::getline(in, item, ',')) {
    if (!item.empty()) out.push_back(item);
  }
  return out;
}

std::string default_data_dir() {
  if (const char* env = std::getenv("MPS_DATA_DIR")) return env;
  for (const std::string& d : {std::string("/work/shared/data"), std::string(MPS_BENCH_DEFAULT_DATA_DIR),
                              std::string("../shared/data")}) {
    if (fs::is_directory(d)) return d;
  }
  return MPS_BENCH_DEFAULT_DATA_DIR;
}

Options parse(int argc, char** argv) {
  Options o;
  o.exe = fs::read_symlink("/proc/self/exe").string();
  o.data_dir = default_data_dir();
  auto need = [&](int& i) -> std::string {
    if (i + 1 >= argc) throw InvalidInput(std::string("missing value after ") + argv[i]);
    return argv[++i];
  };
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--help" || a == "-h") { usage(); std::exit(0); }
    else if (a == "--data-dir") o.data_dir = need(i);
    else if (a == "--no-data") o.use_data_dir = false;
    else if (a == "--models") o.models = split_list(need(i));
    else if (a == "--generated") o.generated = true;
    else if (a.rfind("--generated=", 0) == 0) { o.generated = true; o.generated_points = std::stoul(a.substr(12)); }
    else if (a == "--no-igea") o.igea = false;
    else if (a == "--no-igea6") o.igea6 = false;
    else if (a == "--no-baseline") o.baseline = false;
    else if (a == "--baseline-max-points") o.baseline_max_points = std::stoul(need(i));
    else if (a == "--no-scaling") o.scaling = false;
    else if (a == "--scaling-fractions") {
      o.scaling_fractions.clear();
      for (const auto& f : split_list(need(i))) o.scaling_fractions.push_back(std::stod(f));
    }
    else if (a == "--scaling-model") o.scaling_model = need(i);
    else if (a == "--no-threads") o.threads_run = false;
    else if (a == "--threads-list") {
      o.threads_list.clear();
      for (const auto& t : split_list(need(i))) o.threads_list.push_back(std::stoi(t));
    }
    else if (a == "--threads") o.threads = std::stoi(need(i));
    else if (a == "--repeat") o.repeat = std::max(1, std::stoi(need(i)));
    else if (a == "--quick") o.quick = true;
    else if (a == "--pcl-pairs") o.pcl_pairs = std::max(0, std::stoi(need(i)));
    else if (a == "--no-pcl") o.pcl_pairs = 0;
    else if (a == "--pcl-models") o.pcl_models = split_list(need(i));
    else if (a == "--json") o.json_path = need(i);
    else if (a == "--markdown") o.markdown_path = need(i);
    else if (a == "--plot-dir") o.plot_dir = need(i);
    else if (!a.empty() && a[0] == '-') throw InvalidInput("unknown option " + a + " (see --help)");
    else o.extra_files.push_back(a);
  }
  if (o.quick) {
    o.repeat = 1;
    o.pcl_pairs = std::min(o.pcl_pairs, 1);
    o.igea6 = false;
    std::vector<double> kept;
    for (double f : o.scaling_fractions) if (f >= 0.3) kept.push_back(f);
    o.scaling_fractions = kept.empty() ? std::vector<double>{1.0} : kept;
  }
  return o;
}

// ---------------------------------------------------------------------------------------------
// Inputs

/// A closed bumpy sphere on a Fibonacci lattice, without normals (so analysis estimates them).
PointSet generated_shape(std::size_t n) {
  PointSet p;
  p.positions.reserve(n);
  const Scalar golden = M_PI * (3 - std::sqrt(Scalar(5)));
  for (std::size_t i = 0; i < n; ++i) {
    const Scalar z = 1 - 2 * (Scalar(i) + Scalar(0.5)) / Scalar(n);
    const Scalar r = std::sqrt(std::max(Scalar(0), 1 - z * z));
    const Scalar phi = golden * Scalar(i);
    const Vec3 d(r * std::cos(phi), r * std::sin(phi), z);
    const Scalar bump = 1 + 0.05 * std::sin(6 * d.x()) * std::sin(6 * d.y()) * std::sin(6 * d.z());
    p.positions.push_back(bump * d);
  }
  return p;
}

struct ModelInput {
  std::string name;
  std::string source;  ///< path, or how it was made
  PointSet points;
  /// Analysis options of this entry (threads are set by the harness).
  AnalysisOptions analysis;
};

/// Loads a model spec: a path, "generated:N", or "igea:<happy path>".
PointSet load_spec(const std::string& spec) {
  if (spec.rfind("generated:", 0) == 0) return generated_shape(std::stoul(spec.substr(10)));
  return read_point_set(spec);
}

// ---------------------------------------------------------------------------------------------
// Measurements

/// Wall-clock and process CPU seconds since construction (CPU time sums every thread: it shows the
/// work done even when other jobs share the cores and inflate the wall-clock time).
struct Stopwatch {
  Clock::time_point wall = Clock::now();
  double cpu = process_cpu_seconds();
  static double process_cpu_seconds() {
    timespec t{};
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
    return double(t.tv_sec) + 1e-9 * double(t.tv_nsec);
  }
};

struct Timed {
  double best = INFINITY;
  std::vector<double> runs;
  std::vector<double> cpu_runs;
  /// Least CPU seconds of the runs.
  double best_cpu() const {
    return cpu_runs.empty() ? NAN : *std::min_element(cpu_runs.begin(), cpu_runs.end());
  }
  void add(const Stopwatch& w) {
    runs.push_back(seconds_since(w.wall));
    cpu_runs.push_back(Stopwatch::process_cpu_seconds() - w.cpu);
    best = std::min(best, runs.back());
  }
};

Json timed_json(const Timed& t) {
  Json j = Json::object();
  j["best_seconds"] = t.best;
  Json runs = Json::array();
  for (double r : t.runs) runs.push(r);
  j["runs_seconds"] = runs;
  Json cpu = Json::array();
  for (double r : t.cpu_runs) cpu.push(r);
  j["runs_cpu_seconds"] = cpu;
  j["best_cpu_seconds"] = t.best_cpu();
  return j;
}

Json stages_json(const std::vector<StageTime>& stages, std::size_t points) {
  Json arr = Json::array();
  for (const StageTime& s : stages) {
    Json j = Json::object();
    j["stage"] = s.stage;
    j["seconds"] = s.seconds;
    j["input_points_per_second"] = s.seconds > 0 ? double(points) / s.seconds : 0.0;
    arr.push(j);
  }
  return arr;
}

Json outcomes_json(const DetailOutcomeCounts& c) {
  Json j = Json::object();
#define MPS_OUTCOME_JSON(name) j[#name] = c.name;
  MPS_DETAIL_OUTCOMES(MPS_OUTCOME_JSON)
#undef MPS_OUTCOME_JSON
  return j;
}

/// Input with normals, estimated (and timed) when the file has none: both representations are
/// timed from the same oriented input.
struct Prepared {
  PointSet input;
  bool had_normals = false;
  double normals_seconds = 0;
  Scalar unit = 1;  ///< bounding box's largest side
};

Prepared prepare(const PointSet& raw, int threads) {
  Prepared p;
  p.input = raw;
  p.had_normals = raw.has_normals();
  p.unit = bounding_box(raw.positions).largest_side();
  if (!p.had_normals) {
    (void)threads;  // estimate_normals has no thread option: it uses OpenMP's current count
    const auto start = Clock::now();
    estimate_normals(p.input);
    p.normals_seconds = seconds_since(start);
  }
  return p;
}

struct OursRun {
  AnalysisResult analysis;
  Timed analysis_time;
  std::size_t analysis_knn = 0;
  Timed synthesis_time[2];  ///< [0] exact, [1] fast
  std::size_t synthesis_knn[2] = {0, 0};
  SynthesisStats synthesis_stats[2];
  PointError error[2];
  std::vector<Vec3> finest[2];  ///< synthesized finest level (kept for the thread check)
};

OursRun run_ours(const Prepared& p, AnalysisOptions ao, int threads, int repeat, bool keep_finest) {
  OursRun run;
  ao.threads = threads;
  for (int r = 0; r < repeat; ++r) {
    detail::reset_total_knn_query_count();
    const Stopwatch watch;
    AnalysisResult result = analyze(p.input, ao);
    run.analysis_time.add(watch);
    run.analysis_knn = detail::total_knn_query_count();
    if (r + 1 == repeat) run.analysis = std::move(result);
  }
  for (int v = 0; v < 2; ++v) {
    SynthesisOptions so;
    so.variant = v == 0 ? SynthesisVariant::kExact : SynthesisVariant::kFast;
    so.threads = threads;
    for (int r = 0; r < repeat; ++r) {
      detail::reset_total_knn_query_count();
      SynthesisStats stats;
      const Stopwatch watch;
      std::vector<PointSet> levels = synthesize(run.analysis.hierarchy, so, -1, &stats);
      run.synthesis_time[v].add(watch);
      run.synthesis_knn[v] = detail::total_knn_query_count();
      if (r + 1 == repeat) {
        run.synthesis_stats[v] = stats;
        run.error[v] = point_error(p.input.positions, levels.back().positions, p.unit);
        if (keep_finest) run.finest[v] = std::move(levels.back().positions);
      }
    }
  }
  return run;
}

struct BaselineRun {
  MultiscaleAnalysis analysis;
  Timed analysis_time;
  Timed synthesis_time;
  std::size_t analysis_knn = 0, synthesis_knn = 0;
  std::vector<StageTime> synthesis_stages;
  PointError error;
  bool reproduces_analysis = false;  ///< synthesis == what analysis predicted, bit for bit
  std::vector<Vec3> finest;
};

MultiscaleOptions baseline_options(const Hierarchy& h, const AnalysisOptions& ao, int threads) {
  MultiscaleOptions mo;
  mo.levels = h.level_count();
  mo.clustering = ao.coarsening.clustering;
  mo.smoothing = ao.coarsening.smoothing;
  mo.mls = ao.mls;
  mo.threads = threads;
  return mo;
}

BaselineRun run_baseline(const Prepared& p, const MultiscaleOptions& mo, int repeat) {
  BaselineRun run;
  for (int r = 0; r < repeat; ++r) {
    detail::reset_total_knn_query_count();
    const Stopwatch watch;
    MultiscaleAnalysis a = analyze_multiscale(p.input, mo);
    run.analysis_time.add(watch);
    run.analysis_knn = detail::total_knn_query_count();
    if (r + 1 == repeat) run.analysis = std::move(a);
  }
  for (int r = 0; r < repeat; ++r) {
    detail::reset_total_knn_query_count();
    std::vector<StageTime> stages;
    const Stopwatch watch;
    PointSet finest = synthesize_multiscale(run.analysis.representation, mo, &stages);
    run.synthesis_time.add(watch);
    run.synthesis_knn = detail::total_knn_query_count();
    if (r + 1 == repeat) {
      run.synthesis_stages = stages;
      run.error = point_error(p.input.positions, finest.positions, p.unit);
      run.reproduces_analysis = finest.positions == run.analysis.reconstructed.positions;
      run.finest = std::move(finest.positions);
    }
  }
  return run;
}

// ---------------------------------------------------------------------------------------------
// One model: Table 1, fidelity and size, Table 2, stages.

struct ModelReport {
  std::string name;
  Json json = Json::object();
  // For the Markdown tables.
  std::size_t points = 0;
  std::vector<std::size_t> level_points;
  PointError error[2];
  double elements_ratio = NAN, bytes_ratio = NAN, outside_fraction = NAN;
  double normals_seconds = 0;
  double ours_analysis = NAN, ours_synthesis[2] = {NAN, NAN};
  double ours_analysis_cpu = NAN, ours_synthesis_cpu = NAN, base_analysis_cpu = NAN,
         base_synthesis_cpu = NAN;  ///< process CPU seconds (exact synthesis)
  double base_analysis = NAN, base_synthesis = NAN;
  PointError base_error{NAN, NAN};
  double base_bytes_ratio = NAN;
  double base_plain_analysis = NAN;  ///< baseline with Lambda's refinement rounds off
  double knn_analysis_per_point = NAN, knn_synthesis_per_point = NAN;
  std::vector<StageTime> analysis_stages, synthesis_stages, base_analysis_stages,
      base_synthesis_stages;
  std::string error_message;
};

ModelReport run_model(const ModelInput& model, const Options& o, bool plain_lambda_too) {
  ModelReport rep;
  rep.name = model.name;
  rep.points = model.points.size();
  Json& j = rep.json;
  j["name"] = model.name;
  j["source"] = model.source;
  j["points"] = model.points.size();
  const int repeat = model.points.size() > 500000 ? 1 : o.repeat;
  j["repeat"] = repeat;
  std::cerr << "[mps-bench] " << model.name << " (" << model.points.size() << " points, repeat "
            << repeat << ")\n";
  try {
    const Prepared p = prepare(model.points, o.threads);
    rep.normals_seconds = p.normals_seconds;
    j["had_normals"] = p.had_normals;
    j["normal_estimation_seconds"] = p.normals_seconds;
    j["bbox_largest_side"] = p.unit;

    OursRun ours = run_ours(p, model.analysis, o.threads, repeat, false);
    const Hierarchy& h = ours.analysis.hierarchy;
    const AnalysisStats& st = ours.analysis.stats;
    Json levels = Json::array();
    std::size_t elements = 0;
    for (int l = 0; l <= h.finest_level(); ++l) {
      rep.level_points.push_back(h.point_count(l));
      levels.push(h.point_count(l));
    }
    elements = h.base.size();
    for (const DetailLevel& d : h.details) elements += d.size();
    const DetailOutcomeCounts totals = st.totals();
    const std::size_t detail_points = elements - h.base.size();

    Json& our = j["ours"];
    our["level_points"] = levels;
    our["levels"] = h.level_count();
    our["analysis"] = timed_json(ours.analysis_time);
    our["analysis_stats_total_seconds"] = st.total_seconds;
    our["analysis_stages"] = stages_json(st.stages, model.points.size());
    our["analysis_knn_queries"] = ours.analysis_knn;
    our["analysis_knn_queries_per_input_point"] = double(ours.analysis_knn) / double(model.points.size());
    our["outcomes"] = outcomes_json(totals);
    our["outside_triangle_fraction"] =
        detail_points > 0 ? double(totals.outside_triangle) / double(detail_points) : 0.0;
    our["structure_elements"] = elements;
    our["structure_elements_ratio"] = double(elements) / double(model.points.size());
    our["structure_bytes"] = st.structure_bytes;
    our["input_bytes"] = st.input_bytes;
    our["structure_bytes_ratio"] = st.input_bytes > 0 ? double(st.structure_bytes) / double(st.input_bytes) : 0.0;
    for (int v = 0; v < 2; ++v) {
      Json& s = our[v == 0 ? "synthesis_exact" : "synthesis_fast"];
      s = timed_json(ours.synthesis_time[v]);
      s["stats_total_seconds"] = ours.synthesis_stats[v].total_seconds;
      s["stages"] = stages_json(ours.synthesis_stats[v].stages, model.points.size());
      s["intersection_failures"] = ours.synthesis_stats[v].intersection_failures;
      s["knn_queries"] = ours.synthesis_knn[v];
      s["knn_queries_per_output_point"] = double(ours.synthesis_knn[v]) / double(model.points.size());
      s["rms_error"] = ours.error[v].rms;
      s["max_error"] = ours.error[v].max;
      rep.error[v] = ours.error[v];
      rep.ours_synthesis[v] = ours.synthesis_time[v].best;
    }
    rep.ours_analysis = ours.analysis_time.best;
    rep.ours_analysis_cpu = ours.analysis_time.best_cpu();
    rep.ours_synthesis_cpu = ours.synthesis_time[0].best_cpu();
    rep.elements_ratio = double(elements) / double(model.points.size());
    rep.bytes_ratio = st.input_bytes > 0 ? double(st.structure_bytes) / double(st.input_bytes) : NAN;
    rep.outside_fraction = detail_points > 0 ? double(totals.outside_triangle) / double(detail_points) : NAN;
    rep.knn_analysis_per_point = double(ours.analysis_knn) / double(model.points.size());
    rep.knn_synthesis_per_point = double(ours.synthesis_knn[0]) / double(model.points.size());
    rep.analysis_stages = st.stages;
    rep.synthesis_stages = ours.synthesis_stats[0].stages;

    if (o.baseline && h.level_count() < 2) {
      j["multiscale"]["skipped"] = "our hierarchy has a single level: nothing to compare";
    } else if (o.baseline && model.points.size() <= o.baseline_max_points) {
      const MultiscaleOptions mo = baseline_options(h, model.analysis, o.threads);
      BaselineRun base = run_baseline(p, mo, repeat);
      Json& b = j["multiscale"];
      b["levels"] = mo.levels;
      Json sets = Json::array();
      for (std::size_t n : base.analysis.smoothing_set_points) sets.push(n);
      b["smoothing_set_points"] = sets;
      b["analysis"] = timed_json(base.analysis_time);
      b["analysis_stages"] = stages_json(base.analysis.stages, model.points.size());
      b["analysis_knn_queries_per_input_point"] = double(base.analysis_knn) / double(model.points.size());
      b["synthesis"] = timed_json(base.synthesis_time);
      b["synthesis_stages"] = stages_json(base.synthesis_stages, model.points.size());
      b["synthesis_knn_queries_per_output_point"] = double(base.synthesis_knn) / double(model.points.size());
      b["rms_error"] = base.error.rms;
      b["max_error"] = base.error.max;
      b["synthesis_reproduces_analysis"] = base.reproduces_analysis;
      b["structure_elements"] = base.analysis.representation.elements();
      b["structure_bytes"] = base.analysis.representation.bytes();
      rep.base_analysis = base.analysis_time.best;
      rep.base_synthesis = base.synthesis_time.best;
      rep.base_analysis_cpu = base.analysis_time.best_cpu();
      rep.base_synthesis_cpu = base.synthesis_time.best_cpu();
      rep.base_error = base.error;
      rep.base_bytes_ratio = st.input_bytes > 0 ? double(base.analysis.representation.bytes()) / double(st.input_bytes) : NAN;
      rep.base_analysis_stages = base.analysis.stages;
      rep.base_synthesis_stages = base.synthesis_stages;
      if (plain_lambda_too) {
        // Pauly et al.'s own downsampling does not enforce the neighbourhood condition (paper,
        // Section 6): the same baseline with Lambda's refinement rounds off, a cheaper baseline.
        MultiscaleOptions plain = mo;
        plain.clustering.max_refinement_rounds = 0;
        Timed t;
        for (int r = 0; r < repeat; ++r) {
          const Stopwatch watch;
          (void)analyze_multiscale(p.input, plain);
          t.add(watch);
        }
        b["analysis_without_refinement"] = timed_json(t);
        rep.base_plain_analysis = t.best;
      }
      Json& ratio = j["ratio_ours_over_multiscale"];
      ratio["analysis"] = rep.ours_analysis / rep.base_analysis;
      ratio["synthesis_exact"] = rep.ours_synthesis[0] / rep.base_synthesis;
      ratio["synthesis_fast"] = rep.ours_synthesis[1] / rep.base_synthesis;
      ratio["analysis_cpu"] = rep.ours_analysis_cpu / rep.base_analysis_cpu;
      ratio["synthesis_exact_cpu"] = rep.ours_synthesis_cpu / rep.base_synthesis_cpu;
    }
  } catch (const std::exception& e) {
    rep.error_message = e.what();
    j["error"] = e.what();
    std::cerr << "[mps-bench]   failed: " << e.what() << "\n";
  }
  return rep;
}

// ---------------------------------------------------------------------------------------------
// Threads: the same model at each thread count; results must be identical.

struct ThreadsRow {
  int threads = 0;
  double ours_analysis = NAN, ours_synthesis = NAN, base_analysis = NAN, base_synthesis = NAN;
  bool identical = true;
};

std::vector<ThreadsRow> run_threads(const ModelInput& model, const Options& o, Json& out) {
  std::vector<ThreadsRow> rows;
  out["model"] = model.name;
  out["points"] = model.points.size();
  Json arr = Json::array();
  std::cerr << "[mps-bench] threads on " << model.name << "\n";
  try {
    const Prepared p = prepare(model.points, 0);
    std::vector<Vec3> reference, base_reference;
    for (int t : o.threads_list) {
      ThreadsRow row;
      row.threads = t;
      OursRun ours = run_ours(p, model.analysis, t, o.repeat, true);
      row.ours_analysis = ours.analysis_time.best;
      row.ours_synthesis = ours.synthesis_time[0].best;
      if (reference.empty()) reference = ours.finest[0];
      row.identical = ours.finest[0] == reference;
      Json j = Json::object();
      j["threads"] = t;
      j["ours_analysis_seconds"] = row.ours_analysis;
      j["ours_synthesis_exact_seconds"] = row.ours_synthesis;
      if (o.baseline && ours.analysis.hierarchy.level_count() >= 2) {
        BaselineRun base = run_baseline(p, baseline_options(ours.analysis.hierarchy, model.analysis, t), o.repeat);
        row.base_analysis = base.analysis_time.best;
        row.base_synthesis = base.synthesis_time.best;
        if (base_reference.empty()) base_reference = base.finest;
        row.identical = row.identical && base.finest == base_reference;
        j["multiscale_analysis_seconds"] = row.base_analysis;
        j["multiscale_synthesis_seconds"] = row.base_synthesis;
      }
      j["identical_to_first"] = row.identical;
      arr.push(j);
      rows.push_back(row);
    }
  } catch (const std::exception& e) {
    out["error"] = e.what();
    std::cerr << "[mps-bench]   failed: " << e.what() << "\n";
  }
  out["runs"] = arr;
  return rows;
}

// ---------------------------------------------------------------------------------------------
// Scaling: each size in a child process, so that its peak memory is its own.

using KeyValues = std::map<std::string, std::string>;

/// The child: loads the spec, keeps `fraction` of it, analyses and synthesizes, prints key value
/// lines. Peak memory is VmHWM, reset (clear_refs) after loading so that the full file read for a
/// 10% subset does not count.
int child_scaling(const std::string& spec, double fraction, int threads) {
  PointSet input;
  {
    PointSet full = load_spec(spec);
    const auto count = static_cast<std::size_t>(std::llround(fraction * double(full.size())));
    input = fraction >= 1 ? std::move(full) : random_subset(full, count, kSubsetSeed);
  }
  malloc_trim(0);
  std::cout << "points " << input.size() << "\n";
  const std::size_t rss_input = current_rss_bytes();
  const bool reset = reset_peak_rss();
  const Prepared p = prepare(input, threads);
  input = PointSet{};
  std::cout << "normal_estimation_seconds " << p.normals_seconds << "\n";
  AnalysisOptions ao;
  ao.threads = threads;
  detail::reset_total_knn_query_count();
  auto start = Clock::now();
  AnalysisResult a = analyze(p.input, ao);
  std::cout << "analysis_seconds " << seconds_since(start) << "\n";
  std::cout << "analysis_knn_queries_per_input_point "
            << double(detail::total_knn_query_count()) / double(p.input.size()) << "\n";
  std::cout << "peak_rss_analysis_bytes " << peak_rss_bytes() << "\n";
  std::cout << "levels " << a.hierarchy.level_count() << "\n";
  Hierarchy h = std::move(a.hierarchy);
  a = AnalysisResult{};
  malloc_trim(0);
  reset_peak_rss();
  for (int v = 0; v < 2; ++v) {
    SynthesisOptions so;
    so.variant = v == 0 ? SynthesisVariant::kExact : SynthesisVariant::kFast;
    so.threads = threads;
    start = Clock::now();
    std::vector<PointSet> levels = synthesize(h, so);
    std::cout << (v == 0 ? "synthesis_exact_seconds " : "synthesis_fast_seconds ")
              << seconds_since(start) << "\n";
  }
  std::cout << "peak_rss_synthesis_bytes " << peak_rss_bytes() << "\n";
  std::cout << "rss_after_load_bytes " << rss_input << "\n";
  std::cout << "peak_reset_supported " << (reset ? 1 : 0) << "\n";
  std::cout << "ok 1\n";
  return 0;
}

KeyValues run_child(const Options& o, const std::string& spec, double fraction) {
  std::ostringstream cmd;
  cmd << "'" << o.exe << "' --child-scaling '" << spec << "' " << fraction << " " << o.threads;
  const std::string out = run_command(cmd.str());
  KeyValues kv;
  std::istringstream in(out);
  std::string key, value;
  while (in >> key >> value) kv[key] = value;
  return kv;
}

double num(const KeyValues& kv, const std::string& key) {
  const auto it = kv.find(key);
  return it == kv.end() ? NAN : std::stod(it->second);
}

// ---------------------------------------------------------------------------------------------
// The PCL peer (issue 15): ratios to one pcl::MovingLeastSquares pass, measured side by side.

double median(std::vector<double> v) {
  if (v.empty()) return NAN;
  std::sort(v.begin(), v.end());
  const std::size_t h = v.size() / 2;
  return v.size() % 2 ? v[h] : (v[h - 1] + v[h]) / 2;
}

struct PeerReport {
  std::string name;
  std::size_t points = 0;
  Scalar spacing = 0, radius = 0;
  std::vector<double> analysis, synthesis, pcl, normals;  ///< seconds, one per pair
  double analysis_ratio = NAN, analysis_without_normals_ratio = NAN, synthesis_ratio = NAN;
  std::string error_message;
};

/// `pairs` alternating pairs on the raw input, as a user brings it: our full analysis (normals
/// estimated inside it when the file has none) and exact synthesis of every level, and one PCL
/// MLS pass (order 1, radius 3.5 x the mean nearest-neighbour spacing, 2 threads). Ours runs on
/// the same thread count. Even pairs run ours first, odd ones PCL first, so that a drift of the
/// machine's speed over the run weighs on both sides alike; the ratios are the medians of the
/// pairs' ratios.
PeerReport run_pcl_peer(const ModelInput& model, int pairs, Json& out) {
  PeerReport rep;
  rep.name = model.name;
  rep.points = model.points.size();
  const PclMlsSettings settings;
  out["model"] = model.name;
  out["points"] = model.points.size();
  out["pcl"] = pcl_version();
  out["polynomial_order"] = settings.polynomial_order;
  out["threads"] = settings.threads;
  out["compute_normals"] = settings.compute_normals;
  std::cerr << "[mps-bench] PCL peer on " << model.name << " (" << pairs << " pairs)\n";
  try {
    rep.spacing = mean_spacing(model.points);
    rep.radius = settings.radius_in_spacings * rep.spacing;
    out["mean_nearest_neighbour_spacing"] = rep.spacing;
    out["search_radius"] = rep.radius;
    AnalysisOptions ao = model.analysis;
    ao.threads = settings.threads;
    SynthesisOptions so;
    so.threads = settings.threads;
    Json runs = Json::array();
    std::vector<double> analysis_ratio, bare_ratio, synthesis_ratio;
    for (int pair = 0; pair < pairs; ++pair) {
      double analysis = 0, synthesis = 0, normals = 0;
      PclMlsRun pcl;
      const auto ours = [&] {
        auto start = Clock::now();
        AnalysisResult a = analyze(model.points, ao);
        analysis = seconds_since(start);
        for (const StageTime& st : a.stats.stages) {
          if (st.stage == "normals") normals = st.seconds;
        }
        Hierarchy h = std::move(a.hierarchy);
        a = AnalysisResult{};
        start = Clock::now();
        (void)synthesize(h, so);
        synthesis = seconds_since(start);
      };
      if (pair % 2 == 0) ours();
      pcl = run_pcl_mls(model.points, rep.radius, settings);
      if (pair % 2 == 1) ours();
      rep.analysis.push_back(analysis);
      rep.synthesis.push_back(synthesis);
      rep.pcl.push_back(pcl.seconds);
      rep.normals.push_back(normals);
      analysis_ratio.push_back(analysis / pcl.seconds);
      bare_ratio.push_back((analysis - normals) / pcl.seconds);
      synthesis_ratio.push_back(synthesis / pcl.seconds);
      Json j = Json::object();
      j["order"] = pair % 2 == 0 ? "ours first" : "PCL first";
      j["analysis_seconds"] = analysis;
      j["analysis_normals_seconds"] = normals;
      j["synthesis_exact_seconds"] = synthesis;
      j["pcl_mls_seconds"] = pcl.seconds;
      j["pcl_mls_cpu_seconds"] = pcl.cpu_seconds;
      j["pcl_output_points"] = pcl.output_points;
      runs.push(j);
      std::cerr << "[mps-bench]   pair " << pair << ": analysis " << analysis << " s, synthesis "
                << synthesis << " s, PCL MLS " << pcl.seconds << " s\n";
    }
    out["pairs"] = runs;
    rep.analysis_ratio = median(analysis_ratio);
    rep.analysis_without_normals_ratio = median(bare_ratio);
    rep.synthesis_ratio = median(synthesis_ratio);
    out["median_ratio_analysis"] = rep.analysis_ratio;
    out["median_ratio_analysis_without_normal_estimation"] = rep.analysis_without_normals_ratio;
    out["median_ratio_synthesis_exact"] = rep.synthesis_ratio;
  } catch (const std::exception& e) {
    rep.error_message = e.what();
    out["error"] = e.what();
    std::cerr << "[mps-bench]   failed: " << e.what() << "\n";
  }
  return rep;
}

// ---------------------------------------------------------------------------------------------
// Markdown

std::string stage_table(const std::vector<StageTime>& stages, std::size_t points) {
  double total = 0;
  for (const StageTime& s : stages) total += s.seconds;
  MarkdownTable t({"stage", "seconds", "share", "input points / s"});
  for (const StageTime& s : stages) {
    t.add({s.stage, fmt("%.3f", s.seconds), fmt("%.0f %%", total > 0 ? 100 * s.seconds / total : 0),
           s.seconds > 0 ? thousands(static_cast<std::size_t>(double(points) / s.seconds)) : "—"});
  }
  t.add({"**sum**", fmt("%.3f", total), "100 %", total > 0 ? thousands(static_cast<std::size_t>(double(points) / total)) : "—"});
  return t.str();
}

std::string join_levels(const std::vector<std::size_t>& v) {
  std::string s;
  for (std::size_t i = 0; i < v.size(); ++i) s += (i ? " · " : "") + thousands(v[i]);
  return s;
}

std::string mean_factor(const std::vector<std::size_t>& v) {
  if (v.size() < 2) return "—";
  return fmt("%.2f", std::pow(double(v.back()) / double(v.front()), 1.0 / double(v.size() - 1)));
}

void write_markdown_file(const std::string& path, const std::string& generated) {
  std::string notes;
  {
    std::ifstream in(path);
    if (in) {
      std::stringstream buf;
      buf << in.rdbuf();
      const std::string old = buf.str();
      const auto at = old.find(kNotesMarker);
      if (at != std::string::npos) notes = old.substr(at);
    }
  }
  std::ofstream out(path);
  out << generated;
  if (!notes.empty()) out << "\n" << notes;
}

}  // namespace

int main(int argc, char** argv) {
  // As mps-server does: malloc on transparent huge pages (see core/process/huge_pages.h). The scaling
  // children inherit the setting.
  const bool huge_pages = mps::use_malloc_huge_pages(argv);
  if (argc == 5 && std::string(argv[1]) == "--child-scaling") {
    try {
      return child_scaling(argv[2], std::stod(argv[3]), std::stoi(argv[4]));
    } catch (const std::exception& e) {
      std::cout << "error " << std::quoted(e.what()) << "\n";
      return 1;
    }
  }
  Options o;
  try {
    o = parse(argc, argv);
  } catch (const std::exception& e) {
    std::cerr << "mps-bench: " << e.what() << "\n";
    return 2;
  }

  const SystemInfo sys = collect_system_info();
  const std::string load_before = load_average();
  const auto run_start = Clock::now();
  Json root = Json::object();
  {
    Json& m = root["machine"];
    m["cpu_model"] = sys.cpu_model;
    m["logical_cpus"] = sys.logical_cpus;
    m["memory_bytes"] = sys.memory_bytes;
    m["hostname"] = sys.hostname;
    Json& b = root["build"];
    b["compiler"] = sys.compiler;
    b["cxx_flags"] = sys.cxx_flags;
    b["build_type"] = sys.build_type;
    root["commit"] = sys.commit;
    root["uncommitted_changes_in_core_or_bench"] = sys.local_changes;
    root["date_utc"] = sys.date_utc;
    const char* wait_policy = std::getenv("OMP_WAIT_POLICY");
    root["omp_wait_policy"] = wait_policy != nullptr ? wait_policy : "(unset: libgomp spins, then sleeps)";
    root["malloc_huge_pages"] = huge_pages;
    root["threads"] = o.threads;
    root["repeat"] = o.repeat;
    root["quick"] = o.quick;
  }

  // Models: the data dir (sorted), the Igea stand-in, extra files, a generated shape.
  std::vector<ModelInput> models;
  std::string happy_path;
  const bool have_data = o.use_data_dir && fs::is_directory(o.data_dir);
  root["data_dir"] = have_data ? o.data_dir : std::string();
  if (have_data) {
    std::vector<fs::path> files;
    for (const auto& e : fs::directory_iterator(o.data_dir)) {
      if (e.path().extension() == ".ply") files.push_back(e.path());
    }
    std::sort(files.begin(), files.end());
    for (const auto& f : files) {
      const std::string stem = f.stem().string();
      if (stem == "happy-1m") happy_path = f.string();
      if (!o.models.empty() && std::find(o.models.begin(), o.models.end(), stem) == o.models.end()) continue;
      if (o.quick && stem == "happy-1m") continue;
      try {
        models.push_back({stem, f.string(), read_point_set(f.string()), {}});
      } catch (const std::exception& e) {
        std::cerr << "[mps-bench] skipping " << f << ": " << e.what() << "\n";
      }
    }
  } else {
    std::cerr << "[mps-bench] no data dir (" << o.data_dir << "): scans skipped\n";
  }
  int igea_index = -1;
  if (o.igea && !happy_path.empty()) {
    try {
      ModelInput igea{"happy-134k (Igea stand-in)",
                      "seeded random subset (splitmix64 seed " + std::to_string(kSubsetSeed) +
                          ") of 134,345 points of " + happy_path,
                      random_subset(read_point_set(happy_path), kIgeaPoints, kSubsetSeed), {}};
      // The paper's level count: the same subset with 6 levels as in Table 1 (the baseline's cost
      // grows with L).
      ModelInput igea6{"happy-134k, 6 levels", igea.source + "; AnalysisOptions::levels = 6",
                       igea.points, {}};
      igea6.analysis.levels = 6;
      models.push_back(std::move(igea));
      igea_index = static_cast<int>(models.size()) - 1;
      if (o.igea6) models.push_back(std::move(igea6));
    } catch (const std::exception& e) {
      std::cerr << "[mps-bench] no Igea stand-in: " << e.what() << "\n";
    }
  }
  for (const std::string& f : o.extra_files) {
    try {
      models.push_back({fs::path(f).stem().string(), f, read_point_set(f), {}});
    } catch (const std::exception& e) {
      std::cerr << "[mps-bench] skipping " << f << ": " << e.what() << "\n";
    }
  }
  if (o.generated) {
    models.push_back({"generated-bumpy-sphere",
                      "generated: Fibonacci bumpy sphere, " + std::to_string(o.generated_points) + " points, no normals",
                      generated_shape(o.generated_points), {}});
  }

  std::vector<ModelReport> reports;
  Json models_json = Json::array();
  for (const ModelInput& m : models) {
    const bool is_igea = igea_index >= 0 && &m == &models[static_cast<std::size_t>(igea_index)];
    reports.push_back(run_model(m, o, is_igea));
    models_json.push(reports.back().json);
  }
  root["models"] = models_json;
  const ModelReport* igea = igea_index >= 0 ? &reports[static_cast<std::size_t>(igea_index)] : nullptr;

  // Threads table on the Igea stand-in, else on the largest model of at most 200k points.
  std::vector<ThreadsRow> threads_rows;
  std::string threads_model;
  if (o.threads_run && !models.empty()) {
    const ModelInput* pick = igea_index >= 0 ? &models[static_cast<std::size_t>(igea_index)] : nullptr;
    if (pick == nullptr) {
      for (const ModelInput& m : models) {
        if (m.points.size() <= 200000 && (pick == nullptr || m.points.size() > pick->points.size())) pick = &m;
      }
    }
    if (pick != nullptr) {
      threads_model = pick->name;
      threads_rows = run_threads(*pick, o, root["threads_scaling"]);
    }
  }

  // The PCL peer on the Igea stand-in and happy-1m.
  std::vector<PeerReport> peers;
  if (o.pcl_pairs > 0 && !pcl_available()) {
    root["pcl_peer"]["skipped"] = std::string("PCL: ") + pcl_version();
  } else if (o.pcl_pairs > 0) {
    Json arr = Json::array();
    for (const ModelInput& m : models) {
      const bool is_igea = igea_index >= 0 && &m == &models[static_cast<std::size_t>(igea_index)];
      const auto wanted = [&](const std::string& name) {
        return std::find(o.pcl_models.begin(), o.pcl_models.end(), name) != o.pcl_models.end();
      };
      if (!(is_igea && wanted("igea")) && !wanted(m.name)) continue;
      Json j = Json::object();
      peers.push_back(run_pcl_peer(m, o.pcl_pairs, j));
      arr.push(j);
    }
    root["pcl_peer"]["models"] = arr;
  }

  // Scaling.
  struct ScalingRow { double fraction; KeyValues kv; };
  std::vector<ScalingRow> scaling_rows;
  std::string scaling_spec = o.scaling_model;
  if (scaling_spec.empty()) scaling_spec = happy_path;
  if (scaling_spec == "generated") scaling_spec = "generated:" + std::to_string(o.generated_points);
  if (o.scaling && !scaling_spec.empty()) {
    Json& s = root["scaling"];
    s["model"] = scaling_spec;
    s["subset"] = "seeded random subset, splitmix64 seed " + std::to_string(kSubsetSeed);
    s["peak_memory"] = "VmHWM of a child process, reset after loading (clear_refs); includes the input";
    Json arr = Json::array();
    for (double f : o.scaling_fractions) {
      std::cerr << "[mps-bench] scaling " << f << " of " << scaling_spec << "\n";
      KeyValues kv = run_child(o, scaling_spec, f);
      Json j = Json::object();
      j["fraction"] = f;
      if (kv.count("ok") == 0) {
        j["error"] = kv.count("error") ? kv["error"] : std::string("child failed");
      }
      for (const auto& [k, v] : kv) {
        if (k == "ok" || k == "error") continue;
        j[k] = std::stod(v);
      }
      arr.push(j);
      scaling_rows.push_back({f, kv});
    }
    s["runs"] = arr;
  }
  root["load_average_before"] = load_before;
  root["load_average_after"] = load_average();
  root["wall_seconds"] = seconds_since(run_start);

  // ----------------------------------------------------------------------------- Markdown
  std::ostringstream md;
  md << "# mps benchmark results\n\n";
  md << "Generated by `mps-bench` (bench/main.cpp); the tables above the notes marker are "
        "regenerated on every run.\n\n";
  md << "| | |\n|---|---|\n";
  md << "| machine | " << sys.cpu_model << ", " << sys.logical_cpus << " logical CPUs, "
     << mib(sys.memory_bytes) << " |\n";
  md << "| compiler | " << sys.compiler << ", " << sys.build_type << " `" << sys.cxx_flags << "` |\n";
  md << "| commit | `" << sys.commit << "`"
     << (sys.local_changes.empty() ? "" : " (uncommitted: `" + sys.local_changes + "`)") << " |\n";
  md << "| date | " << sys.date_utc << " |\n";
  md << "| load average (1/5/15 min) | before " << load_before << ", after " << load_average() << " |\n";
  md << "| threads | " << (o.threads == 0 ? std::string("all (") + std::to_string(sys.logical_cpus) + ")" : std::to_string(o.threads))
     << ", best of " << o.repeat << " runs (1 above 500k points)" << (o.quick ? ", quick mode" : "") << " |\n";
  {
    const char* wait_policy = std::getenv("OMP_WAIT_POLICY");
    md << "| OMP_WAIT_POLICY | " << (wait_policy != nullptr ? wait_policy : "unset") << " |\n";
    md << "| malloc on transparent huge pages (core/process/huge_pages.h) | "
       << (huge_pages ? "yes" : "no") << " |\n\n";
  }

  md << "## Table 1: points per level (level 0 = coarsest)\n\n";
  {
    MarkdownTable t({"model", "input points", "levels", "points per level, 0 → finest", "mean factor"});
    for (const ModelReport& r : reports) {
      if (!r.error_message.empty()) { t.add({r.name, thousands(r.points), "—", "failed: " + r.error_message, "—"}); continue; }
      t.add({r.name, thousands(r.points), std::to_string(r.level_points.size()), join_levels(r.level_points), mean_factor(r.level_points)});
    }
    t.add({"*paper: Igea*", "134,345", "6", "500 · 1,512 · 4,551 · 14,503 · 43,636 · 134,345", "3.06"});
    t.add({"*paper: Armadillo*", "172,974", "4", "6,510 · 15,218 · 48,312 · 172,974", "2.98"});
    md << t.str() << "\n";
  }

  md << "## Fidelity and size\n\n"
        "Errors are |input − synthesized| over the bounding box's largest side. Size: level 0 plus "
        "every detail tuple, against the input (elements = points or tuples; bytes as stored in "
        "memory, input as float32 positions and normals).\n\n";
  {
    MarkdownTable t({"model", "RMS exact", "max exact", "RMS fast", "max fast", "elements", "bytes",
                     "r outside T", "multiscale RMS", "multiscale bytes"});
    for (const ModelReport& r : reports) {
      if (!r.error_message.empty()) continue;
      t.add({r.name, fmt("%.2e", r.error[0].rms), fmt("%.2e", r.error[0].max), fmt("%.2e", r.error[1].rms),
             fmt("%.2e", r.error[1].max), fmt("%.0f %%", 100 * r.elements_ratio), fmt("%.0f %%", 100 * r.bytes_ratio),
             fmt("%.2f %%", 100 * r.outside_fraction), fmt("%.2e", r.base_error.rms), fmt("%.0f %%", 100 * r.base_bytes_ratio)});
    }
    t.add({"*paper*", "9.5e-5 … 4.9e-4", "", "", "", "≈ 133 %", "", "≤ 2 %", "", ""});
    md << t.str() << "\n";
  }

  md << "## Table 2: analysis and synthesis seconds, ours beside the multiscale baseline\n\n"
        "Both from the same input with oriented normals (estimated once when the file has none: "
        "the \"normals\" column, not included in either). Multiscale = our implementation of Pauly, "
        "Kobbelt, Gross 2006 (bench/multiscale.h): all points on every level, same levels, Λ, k and "
        "MlsSurface. Seconds are wall-clock, best of the runs; the last column divides process CPU "
        "seconds (all threads), which other jobs on the cores disturb less.\n\n";
  {
    MarkdownTable t({"model", "points", "normals s", "analysis ours", "analysis multiscale", "ratio",
                     "synthesis ours exact", "synthesis ours fast", "synthesis multiscale", "ratio exact", "ratio fast",
                     "CPU-time ratio analysis / exact synthesis"});
    for (const ModelReport& r : reports) {
      if (!r.error_message.empty()) continue;
      t.add({r.name, thousands(r.points), fmt("%.3f", r.normals_seconds), fmt("%.3f", r.ours_analysis),
             fmt("%.3f", r.base_analysis), fmt("%.2f", r.ours_analysis / r.base_analysis),
             fmt("%.3f", r.ours_synthesis[0]), fmt("%.3f", r.ours_synthesis[1]), fmt("%.3f", r.base_synthesis),
             fmt("%.2f", r.ours_synthesis[0] / r.base_synthesis), fmt("%.2f", r.ours_synthesis[1] / r.base_synthesis),
             fmt("%.2f", r.ours_analysis_cpu / r.base_analysis_cpu) + " / " + fmt("%.2f", r.ours_synthesis_cpu / r.base_synthesis_cpu)});
    }
    t.add({"*paper: Igea (2008 laptop)*", "134,345", "", "27.4", "60.1", "0.46", "7.6", "", "12.2", "0.62", "", ""});
    t.add({"*paper: Armadillo*", "172,974", "", "137.4", "—", "", "9.5", "", "—", "", ""});
    md << t.str() << "\n";
    for (const ModelReport& r : reports) {
      if (std::isfinite(r.base_plain_analysis)) {
        md << "Multiscale analysis of " << r.name << " with Λ's refinement rounds off (Pauly et al.'s "
              "downsampling does not enforce the neighbourhood condition): "
           << fmt("%.3f", r.base_plain_analysis) << " s, ratio ours / that "
           << fmt("%.2f", r.ours_analysis / r.base_plain_analysis) << ".\n\n";
      }
    }
    md << "Targets (issues 2 and 4): on 134k–200k points analysis ≤ 1.0 s and synthesis ≤ 0.25 s; "
          "ratio ours / multiscale ≤ 0.4 (analysis) and ≤ 0.5 (synthesis).\n\n";
  }

  if (!peers.empty()) {
    md << "## Beside one PCL MovingLeastSquares pass (" << pcl_version() << ")\n\n"
          "Alternating pairs on the raw input: our full analysis (normal estimation included when "
          "the file has none) and exact synthesis of every level, then one `pcl::MovingLeastSquares` "
          "pass (polynomial order 1, search radius 3.5 × the mean nearest-neighbour spacing, normals "
          "computed, kd-tree build included); both on 2 threads, the order swapped every pair. "
          "Ratios are medians of the pairs' ratios. Targets (issue 15): analysis ≤ 1.5, synthesis ≤ 0.5.\n\n";
    MarkdownTable t({"model", "points", "radius", "pairs", "analysis s", "synthesis s", "PCL MLS s",
                     "analysis / PCL", "(without normals)", "synthesis / PCL"});
    auto list = [](const std::vector<double>& v) {
      std::string s;
      for (std::size_t i = 0; i < v.size(); ++i) s += (i ? ", " : "") + fmt("%.2f", v[i]);
      return s;
    };
    for (const PeerReport& r : peers) {
      if (!r.error_message.empty()) { t.add({r.name, thousands(r.points), "failed: " + r.error_message}); continue; }
      t.add({r.name, thousands(r.points), fmt("%.3g", r.radius), std::to_string(r.pcl.size()), list(r.analysis),
             list(r.synthesis), list(r.pcl), fmt("%.2f", r.analysis_ratio), fmt("%.2f", r.analysis_without_normals_ratio),
             fmt("%.2f", r.synthesis_ratio)});
    }
    md << t.str() << "\n";
  }

  if (!scaling_rows.empty()) {
    md << "## Scaling with input size\n\n"
          "Each row in its own child process (" << scaling_spec << ", seeded random subsets). Peak "
          "memory: VmHWM, reset after loading the file, so it counts the input, its normals and the "
          "computation.\n\n";
    MarkdownTable t({"fraction", "points", "normals s", "analysis s", "µs / point", "synthesis exact s",
                     "synthesis fast s", "peak analysis", "peak synthesis", "kNN / point"});
    for (const ScalingRow& r : scaling_rows) {
      if (r.kv.count("ok") == 0) {
        t.add({fmt("%.0f %%", 100 * r.fraction), "failed", r.kv.count("error") ? r.kv.at("error") : ""});
        continue;
      }
      const double pts = num(r.kv, "points");
      t.add({fmt("%.0f %%", 100 * r.fraction), thousands(static_cast<std::size_t>(pts)),
             fmt("%.3f", num(r.kv, "normal_estimation_seconds")), fmt("%.3f", num(r.kv, "analysis_seconds")),
             fmt("%.2f", 1e6 * num(r.kv, "analysis_seconds") / pts), fmt("%.3f", num(r.kv, "synthesis_exact_seconds")),
             fmt("%.3f", num(r.kv, "synthesis_fast_seconds")), mib(static_cast<std::size_t>(num(r.kv, "peak_rss_analysis_bytes"))),
             mib(static_cast<std::size_t>(num(r.kv, "peak_rss_synthesis_bytes"))), fmt("%.1f", num(r.kv, "analysis_knn_queries_per_input_point"))});
    }
    md << t.str() << "\nTarget (issue 2): happy-1m analysed in ≤ 10 s with peak memory ≤ 1 GiB.\n\n";
  }

  if (!threads_rows.empty()) {
    md << "## Threads (" << threads_model << ")\n\nBest of " << o.repeat << " runs per cell.\n\n";
    MarkdownTable t({"threads", "analysis ours", "synthesis ours exact", "analysis multiscale",
                     "synthesis multiscale", "speed-up ours (analysis / synthesis)", "output identical to 1 thread"});
    for (const ThreadsRow& r : threads_rows) {
      const ThreadsRow& first = threads_rows.front();
      t.add({std::to_string(r.threads), fmt("%.3f", r.ours_analysis), fmt("%.3f", r.ours_synthesis),
             fmt("%.3f", r.base_analysis), fmt("%.3f", r.base_synthesis),
             fmt("%.2f", first.ours_analysis / r.ours_analysis) + " / " + fmt("%.2f", first.ours_synthesis / r.ours_synthesis),
             r.identical ? "yes" : "**no**"});
    }
    md << t.str() << "\n";
  }

  const ModelReport* focus = igea;
  if (focus == nullptr) {
    for (const ModelReport& r : reports) if (r.error_message.empty() && (focus == nullptr || r.points > focus->points)) focus = &r;
  }
  if (focus != nullptr && focus->error_message.empty()) {
    md << "## Where the time goes (" << focus->name << ")\n\n";
    md << "kNN queries per input point: analysis " << fmt("%.1f", focus->knn_analysis_per_point)
       << ", exact synthesis " << fmt("%.1f", focus->knn_synthesis_per_point) << " (per synthesized finest point).\n\n";
    md << "### Ours, analysis (AnalysisStats::stages)\n\n" << stage_table(focus->analysis_stages, focus->points) << "\n";
    md << "### Ours, exact synthesis (SynthesisStats::stages)\n\n" << stage_table(focus->synthesis_stages, focus->points) << "\n";
    if (!focus->base_analysis_stages.empty()) {
      md << "### Multiscale baseline, analysis\n\n" << stage_table(focus->base_analysis_stages, focus->points) << "\n";
      md << "### Multiscale baseline, synthesis\n\n" << stage_table(focus->base_synthesis_stages, focus->points) << "\n";
    }
    md << "Per-stage figures of every model are in the JSON file.\n\n";
  }

  std::cout << md.str();
  if (!o.markdown_path.empty()) write_markdown_file(o.markdown_path, md.str());
  if (!o.json_path.empty()) {
    std::ofstream out(o.json_path);
    out << root.dump();
    if (!out) { std::cerr << "mps-bench: cannot write " << o.json_path << "\n"; return 1; }
  }

  // Plot: time against points (scaling runs, and every model's analysis, ours and baseline).
  if (!o.plot_dir.empty()) {
    fs::create_directories(o.plot_dir);
    const std::string scaling_dat = o.plot_dir + "/time_vs_points_scaling.dat";
    const std::string models_dat = o.plot_dir + "/time_vs_points_models.dat";
    {
      std::ofstream s(scaling_dat);
      s << "# points analysis_s synthesis_exact_s synthesis_fast_s peak_analysis_MiB\n";
      for (const ScalingRow& r : scaling_rows) {
        if (r.kv.count("ok") == 0) continue;
        s << num(r.kv, "points") << ' ' << num(r.kv, "analysis_seconds") << ' ' << num(r.kv, "synthesis_exact_seconds")
          << ' ' << num(r.kv, "synthesis_fast_seconds") << ' ' << num(r.kv, "peak_rss_analysis_bytes") / (1 << 20) << "\n";
      }
      std::ofstream m(models_dat);
      m << "# points ours_analysis_s ours_synthesis_exact_s multiscale_analysis_s multiscale_synthesis_s name\n";
      for (const ModelReport& r : reports) {
        if (!r.error_message.empty()) continue;
        auto v = [](double x) { return std::isfinite(x) ? std::to_string(x) : std::string("NaN"); };
        std::string name = r.name.substr(0, r.name.find(' '));
        m << r.points << ' ' << v(r.ours_analysis) << ' ' << v(r.ours_synthesis[0]) << ' ' << v(r.base_analysis)
          << ' ' << v(r.base_synthesis) << ' ' << name << "\n";
      }
    }
    const std::string script = std::string(MPS_BENCH_SOURCE_DIR) + "/bench/plot.gnuplot";
    const std::string png = o.plot_dir + "/time_vs_points.png";
    const std::string cmd = "gnuplot -e \"scaling='" + scaling_dat + "'; models='" + models_dat +
                            "'; outfile='" + png + "'\" '" + script + "' 2>&1";
    if (std::system(cmd.c_str()) != 0) std::cerr << "[mps-bench] gnuplot failed or missing; no plot\n";
  }
  return 0;
}
