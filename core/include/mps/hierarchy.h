#pragma once
// The multiresolution point-set surface: analysis of a point set into levels (Section 4) and
// synthesis of the levels back from the coarsest one (Section 5).

#include <cstddef>
#include <functional>
#include <string>
#include <vector>

#include "mps/details.h"
#include "mps/levels.h"
#include "mps/normals.h"
#include "mps/stats.h"
#include "mps/synthesis.h"
#include "mps/tiling.h"

namespace mps {

/// The coarsest level the automatic depth aims at (AnalysisOptions::coarsest_points = 0): at most
/// `coarsest_points` points, or 1 / large_input_divisor of inputs above large_input_points.
struct AutomaticDepth {
  /// 2,000: a coarsest level that streams at once as a preview and is a coarse editing handle
  /// (issue 15; the paper's Igea ends at 500 of 134,345 points).
  std::size_t coarsest_points = 2000;
  /// Above 200,000 input points the target is 1 % of the input: a million-point scan then gets
  /// about six levels at the paper's factor of three per level, as many as the paper's Igea.
  std::size_t large_input_points = 200000;
  std::size_t large_input_divisor = 100;
};

struct AnalysisOptions {
  /// Levels of the hierarchy, the input included. Analysis builds exactly this many, or throws
  /// InvalidInput saying why (a level would have fewer than min_level_points, or the shape cannot
  /// be coarsened further). 0: automatic depth, see coarsest_points.
  int levels = 0;
  /// Automatic depth: coarsen until the coarsest level has at most this many points, and at least
  /// once (where min_level_points allows). 0: automatic_coarsest_points(input size, automatic)
  /// (2,000, or 1 % of the input when it has more than 200,000 points). Setting both this and
  /// `levels` is an error.
  std::size_t coarsest_points = 0;
  AutomaticDepth automatic;
  /// No level is built with fewer points than this: the automatic depth stops above it, and a
  /// requested depth that would need such a level is refused.
  std::size_t min_level_points = 100;
  /// A coarsening that keeps more than 1/min_level_reduction of the finer level's points means
  /// the shape cannot be coarsened any further (its clusters are single points): the automatic
  /// depth stops there, saying so in AnalysisStats::depth, and a requested depth is refused.
  /// Refinement cannot cause it (CoarseningOptions::min_reduction bounds its splits).
  Scalar min_level_reduction = 1.5;
  /// The automatic depth's cap, input included.
  int max_levels = 16;
  /// MLS of the detail extraction and of synthesis (stored in the hierarchy).
  MlsOptions mls;
  CoarseningOptions coarsening;
  /// Normals of inputs that come without them.
  NormalEstimationOptions normal_estimation;
  /// The normals of AnalysisResult::levels.back() (the input level) when the input comes with
  /// normals: false keeps them (normalized); true replaces them by the covariance normals that
  /// synthesis computes for the finest level (one more kNN pass over the input; its cost in
  /// bench/RESULTS.md, "Why the defaults are what they are"). No level is built on the finest one,
  /// so the hierarchy is the same either way. Inputs without normals always get the synthesized
  /// ones, at no cost (the estimate's own fits).
  bool synthesize_input_normals = false;
  DetailOptions details;
  /// Tiles (tiling.h): an input of more than tiling.tile_points points is analysed tile by tile.
  /// The default, 0, analyses the whole model at once.
  TilingOptions tiling;
  /// Worker threads; 0 uses every core. Results do not depend on it.
  int threads = 0;
};

/// What analysis stores: the coarsest level and the details of every finer level. Everything else
/// (the finer levels, their normals) is synthesized from it.
struct Hierarchy {
  PointSet base;                     ///< level 0, with normals
  std::vector<DetailLevel> details;  ///< details[l] builds level l; details[0] is empty
  DetailScaling scaling = DetailScaling::kNone;
  MlsOptions mls;                    ///< the MLS every level's surface is built with
  std::size_t normal_k = 12;         ///< k of synthesized covariance normals

  /// Levels, level 0 included (L + 1).
  int level_count() const { return static_cast<int>(details.size()); }
  int finest_level() const { return level_count() - 1; }
  std::size_t point_count(int level) const;
  /// Bytes of level 0 (positions and normals, as float32) plus every detail tuple.
  std::size_t structure_bytes() const;
};

/// Progress of a long computation; the callback returns false to cancel (the computation then
/// throws Cancelled).
struct Progress {
  std::string stage;  ///< e.g. "normals", "coarsen", "details", "synthesize"
  int level = 0;
  double fraction = 0;  ///< of the whole computation, 0..1
  /// A tiled analysis (tiling.h): the tiles of this stage and level done so far, of `tiles`
  /// (0 and 0 otherwise).
  std::size_t tiles_done = 0;
  std::size_t tiles = 0;
};
using ProgressCallback = std::function<bool(const Progress&)>;

/// The paper's algorithm alone: clusters split by size only, refinement without a budget on every
/// failing cluster of 2+ points, plain centroids, the base triangle of Section 4.2.2 without the
/// exhaustive search or the wide retry, no fallbacks beyond Sections 4.2.1-4.2.3, Eq. 15 without
/// its fallback (MlsOptions::intersection_fallback, kept in the hierarchy for its synthesis) and
/// no corrections (DetailOptions::correction_tolerance < 0). For comparisons: on noisy scans it
/// reconstructs only to the paper's tolerance, and it gives shallower hierarchies.
AnalysisOptions paper_analysis_options();

/// The coarsest level size the automatic depth aims at for an input of `input_points` (see
/// AnalysisOptions::coarsest_points).
std::size_t automatic_coarsest_points(std::size_t input_points, const AutomaticDepth& rule = {});

struct AnalysisResult {
  Hierarchy hierarchy;
  /// Every level as analysed: positions and normals as synthesis reproduces them, except the
  /// normals of levels.back() (the input positions), see AnalysisOptions::synthesize_input_normals.
  std::vector<PointSet> levels;
  AnalysisStats stats;
};

/// Analyses `input` (normals optional: estimated when absent). Throws InvalidInput on NaN/Inf,
/// fewer than max(mls.k, 16) points, or inconsistent normals.
AnalysisResult analyze(const PointSet& input, const AnalysisOptions& options = {},
                       const ProgressCallback& progress = {});

struct SynthesisOptions {
  SynthesisVariant variant = SynthesisVariant::kExact;
  /// Band scaling, coarsest band first: band_factors[i] multiplies delta of the details that build
  /// level i + 1 from level i. Missing entries are 1.
  std::vector<Scalar> band_factors;
  /// Issue 26: band_factors also multiply the attribute residuals (a band scaling of colour
  /// detail). false: attributes are rebuilt exactly, whatever the band factors.
  bool scale_attributes = false;
  /// Worker threads; 0 uses every core.
  int threads = 0;
  /// Model (editing.h) only: the finest level's normals are computed when someone first asks
  /// for them (Model::level), not as it is synthesized; positions-only readers
  /// (Model::positions_ptr) never wait for them. The normals are the same bit for bit.
  bool lazy_normals = false;
};

/// Called with each synthesized level, coarse to fine; return false to stop early.
using LevelCallback = std::function<bool(int level, const PointSet& points)>;

/// Synthesizes levels start_level + 1 .. last_level from `start_points` (level start_level, with
/// normals; possibly deformed). last_level = -1 means the finest. Returns the synthesized levels in
/// order (start_level excluded). Throws InvalidInput on a bad level range or a start_points size
/// that does not match the hierarchy.
std::vector<PointSet> synthesize_levels(const Hierarchy& hierarchy, int start_level,
                                        const PointSet& start_points,
                                        const SynthesisOptions& options = {}, int last_level = -1,
                                        const LevelCallback& on_level = {},
                                        SynthesisStats* stats = nullptr);

/// All levels 0 .. last_level from the stored base.
std::vector<PointSet> synthesize(const Hierarchy& hierarchy, const SynthesisOptions& options = {},
                                 int last_level = -1, SynthesisStats* stats = nullptr);

}  // namespace mps
