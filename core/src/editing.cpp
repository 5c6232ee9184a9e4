#include "mps/editing.h"

#include <Eigen/Geometry>
#include <Eigen/LU>
#include <omp.h>

#include <algorithm>
#include <bit>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <exception>
#include <mutex>
#include <string>
#include <utility>

#include "incremental.h"
#include "mps/attribute_details.h"
#include "normals_internal.h"
#include "mps/error.h"
#include "parallel.h"

// Editing (Sections 5 and 6): a deformation replaces the points of one level; synthesis carries
// the stored details along on the deformed surface. Band scaling multiplies each level's delta.

namespace mps {
namespace {

void check_finite(const Affine3x4& transform, const char* what) {
  if (!transform.allFinite()) throw InvalidInput(std::string(what) + ": non-finite transform");
}

/// After an edit, re-estimates by covariance the normals of the points whose normal_k-
/// neighbourhood holds a moved point (their own normal, Eq. 1, changed); the others keep theirs.
/// Signs follow the old normals.
void refresh_normals(PointSet& points, const std::vector<std::uint8_t>& moved,
                     std::size_t normal_k) {
  if (!points.has_normals() || points.size() < 3) return;
  const KnnIndex index(points.positions);
  const std::ptrdiff_t n = static_cast<std::ptrdiff_t>(points.size());
  std::vector<std::uint8_t> affected(points.size(), 0);
#pragma omp parallel
  {
    std::vector<Index> neighbours;
    std::vector<Scalar> d2;
#pragma omp for schedule(dynamic, 1024)
    for (std::ptrdiff_t si = 0; si < n; ++si) {
      const std::size_t i = static_cast<std::size_t>(si);
      bool hit = moved[i] != 0;
      if (!hit) {
        index.knn(points.positions[i], normal_k, neighbours, d2);
        for (const Index j : neighbours) hit = hit || moved[j] != 0;
      }
      affected[i] = hit ? 1 : 0;
    }
  }
  // Covariance normals of the affected points only (each is a function of its neighbourhood:
  // the same as covariance_normals gives), oriented like their old normals.
  std::vector<Index> which;
  std::vector<Vec3> reference;
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (affected[i] == 0) continue;
    which.push_back(Index(i));
    reference.push_back(points.normals[i]);
  }
  std::vector<Vec3> fresh = points.normals;
  detail::covariance_normals_at(points.positions, index, &which, reference, normal_k, fresh,
                                nullptr);
  for (const Index i : which) {
    if (fresh[i].allFinite()) points.normals[i] = fresh[i];
  }
}

/// w(s) = (1 - s^2)^3 on [0, 1), 0 beyond: C2 at the rim.
Scalar falloff(Scalar s) {
  if (!(s < 1)) return 0;
  const Scalar t = 1 - s * s;
  return t * t * t;
}

/// Level normals for a deformed level given without them: covariance, oriented like the old.
void fill_normals(PointSet& points, const PointSet& old, std::size_t normal_k) {
  if (points.has_normals()) return;
  const KnnIndex index(points.positions);
  points.normals = covariance_normals(points.positions, index, old.normals, normal_k);
}

/// Normalizes the normals of `points` that differ from those of `old` (the same level before the
/// edit). The others are the model's own, unit already: normalizing them again can change their
/// last bit, and with it, through the MLS surfaces, every finer level everywhere, so an edit of a
/// region would no longer be one.
void normalize_changed_normals(PointSet& points, const PointSet& old) {
  const bool comparable = old.normals.size() == points.normals.size();
  for (std::size_t i = 0; i < points.normals.size(); ++i) {
    Vec3& n = points.normals[i];
    if (comparable && std::memcmp(n.data(), old.normals[i].data(), sizeof(Vec3)) == 0) continue;
    const Scalar len = n.norm();
    if (len > 0) n /= len;
  }
}

/// The options of the synthesis of level `level` (its band is level - 1; missing factors are 1).
LevelSynthesisOptions level_options(const Hierarchy& hierarchy, const SynthesisOptions& options,
                                    int level) {
  LevelSynthesisOptions out;
  out.variant = options.variant;
  const std::size_t band = static_cast<std::size_t>(level - 1);
  out.band_factor = band < options.band_factors.size() ? options.band_factors[band] : 1;
  out.scale_attributes = options.scale_attributes;
  out.scaling = hierarchy.scaling;
  out.normal_k = hierarchy.normal_k;
  return out;
}

/// The positions of `points` alone.
PointSet positions_of(const PointSet& points) {
  PointSet out;
  out.positions = points.positions;
  return out;
}

/// Whether two syntheses scale band `band` alike: the same factor, bit for bit (0 and -0 differ
/// in what they make of a zero coordinate), and, unless it is 1, the same scaling of the
/// attribute residuals (issue 26).
bool same_band(const SynthesisOptions& a, const SynthesisOptions& b, std::size_t band) {
  const Scalar fa = band < a.band_factors.size() ? a.band_factors[band] : 1;
  const Scalar fb = band < b.band_factors.size() ? b.band_factors[band] : 1;
  if (std::bit_cast<std::uint64_t>(fa) != std::bit_cast<std::uint64_t>(fb)) return false;
  return a.scale_attributes == b.scale_attributes ||
         std::bit_cast<std::uint64_t>(fa) == std::bit_cast<std::uint64_t>(Scalar(1));
}

/// Whether level `level` is synthesized with lazy normals: the finest, which no finer level's
/// synthesis reads, when asked for.
bool lazy_normals(const SynthesisOptions& options, const Hierarchy& hierarchy, int level) {
  return options.lazy_normals && level == hierarchy.finest_level();
}

/// What synthesize_levels checks of its start: a synthesis from `points` is possible.
void check_start(const PointSet& points, const SynthesisOptions& options) {
  if (!points.has_normals()) throw InvalidInput("synthesis: the start level needs normals");
  validate_point_set(points, 1, "synthesis start level");
  for (const Scalar f : options.band_factors) {
    if (!std::isfinite(f)) throw InvalidInput("synthesis: non-finite band factor");
  }
}

LevelResynthesis level_stats(int level, LevelOrigin origin, std::size_t points,
                             std::size_t synthesized, std::size_t normals, std::size_t changed) {
  LevelResynthesis out;
  out.level = level;
  out.origin = origin;
  out.points = points;
  out.synthesized = synthesized;
  out.normals = normals;
  out.changed = changed;
  return out;
}

}  // namespace

void transform_points(PointSet& points, const Affine3x4& transform) {
  check_finite(transform, "transform_points");
  const Mat3 a = transform.leftCols<3>();
  const Vec3 t = transform.col(3);
  const Scalar scale = a.norm();
  const Scalar det = a.determinant();
  // 1e300 I read as "singular": its cubed norm and determinant overflow to infinity.
  if (!std::isfinite(det) || !std::isfinite(scale * scale * scale)) {
    char norm[32];
    std::snprintf(norm, sizeof norm, "%.6g", scale);
    throw InvalidInput(std::string("transform_points: the transform's scale is out of range (its "
                                   "matrix norm is ") +
                       norm + "; its determinant overflows)");
  }
  if (!(std::abs(det) > 1e-12 * scale * scale * scale)) {
    throw InvalidInput("transform_points: singular transform");
  }
  for (Vec3& p : points.positions) p = a * p + t;
  if (points.has_normals()) {
    const Mat3 normal_map = a.inverse().transpose();
    for (Vec3& nrm : points.normals) {
      const Vec3 m = normal_map * nrm;
      const Scalar len = m.norm();
      if (len > 0) nrm = m / len;
    }
  }
}

std::size_t transform_region(PointSet& points, const Affine3x4& transform, const Vec3& center,
                             Scalar radius, std::size_t normal_k) {
  check_finite(transform, "transform_region");
  if (!center.allFinite()) throw InvalidInput("transform_region: non-finite centre");
  if (!(radius > 0) || !std::isfinite(radius)) {
    throw InvalidInput("transform_region: the radius must be positive and finite");
  }
  const Mat3 a = transform.leftCols<3>();
  const Vec3 t = transform.col(3);
  std::vector<std::uint8_t> moved(points.size(), 0);
  std::size_t count = 0;
  for (std::size_t i = 0; i < points.size(); ++i) {
    Vec3& x = points.positions[i];
    const Scalar w = falloff((x - center).norm() / radius);
    if (w <= 0) continue;
    const Vec3 target = a * x + t;
    const Vec3 moved_to = x + w * (target - x);
    if (moved_to != x) {
      x = moved_to;
      moved[i] = 1;
      ++count;
    }
  }
  if (count > 0) refresh_normals(points, moved, normal_k);
  return count;
}

void set_positions(PointSet& points, const std::vector<Index>& indices,
                   const std::vector<Vec3>& positions, std::size_t normal_k) {
  if (indices.size() != positions.size()) {
    throw InvalidInput("set_positions: " + std::to_string(indices.size()) + " indices but " +
                       std::to_string(positions.size()) + " positions");
  }
  std::vector<std::uint8_t> moved(points.size(), 0);
  for (std::size_t j = 0; j < indices.size(); ++j) {
    const Index i = indices[j];
    if (i >= points.size()) {
      throw InvalidInput("set_positions: index " + std::to_string(i) + " out of range (" +
                         std::to_string(points.size()) + " points)");
    }
    if (moved[i]) throw InvalidInput("set_positions: index " + std::to_string(i) + " repeated");
    if (!positions[j].allFinite()) {
      throw InvalidInput("set_positions: non-finite position for index " + std::to_string(i));
    }
    moved[i] = 1;
  }
  for (std::size_t j = 0; j < indices.size(); ++j) points.positions[indices[j]] = positions[j];
  if (!indices.empty()) refresh_normals(points, moved, normal_k);
}

namespace detail {

/// The finer levels of a deferred model: made, coarsest first, by `job` (run once, by whoever
/// claims it: finish() on the caller's thread, or the first reader), read by everyone else as
/// they appear.
struct PendingLevels {
  std::mutex mutex;
  std::condition_variable made;
  int first = 0;  ///< the level of levels[0]
  std::vector<std::shared_ptr<const detail::LevelState>> levels;
  std::vector<LevelResynthesis> resynthesis;  ///< every level's, complete once done
  std::vector<std::size_t> estimated_bytes;   ///< per level from `first`, until it is made
  std::exception_ptr error;                   ///< of level first + levels.size(), once done
  bool claimed = false;
  bool done = false;
  /// Appends the levels (publish) and returns their stats; throws where a level fails.
  std::function<void(PendingLevels&)> job;

  void publish(std::shared_ptr<const detail::LevelState> level, const LevelResynthesis& stats) {
    {
      std::lock_guard lock(mutex);
      levels.push_back(std::move(level));
      resynthesis.push_back(stats);
    }
    made.notify_all();
  }
  /// Runs the job if nobody has; then waits until level `level` is made or the job is done.
  void run_or_wait(std::unique_lock<std::mutex>& lock, int level) {
    if (!claimed) {
      claimed = true;
      std::function<void(PendingLevels&)> work = std::move(job);
      lock.unlock();
      std::exception_ptr failed;
      try {
        work(*this);
      } catch (...) {
        failed = std::current_exception();
      }
      work = nullptr;  // what it captured (the model it derives from) goes now
      lock.lock();
      error = failed;
      done = true;
      made.notify_all();
    }
    made.wait(lock, [&] { return level - first < int(levels.size()) || done; });
  }
};

}  // namespace detail

struct Model::State {
  std::shared_ptr<const Hierarchy> hierarchy;
  SynthesisOptions synthesis;
  int anchor_level = 0;
  /// Levels 0..levels.size() - 1; the finer ones are pending's (null when there are none).
  std::vector<std::shared_ptr<const detail::LevelState>> levels;
  std::vector<LevelResynthesis> resynthesis;
  std::shared_ptr<detail::PendingLevels> pending;

  int level_count() const { return hierarchy->level_count(); }
  std::size_t point_count(int level) const { return hierarchy->point_count(level); }
  /// Level `level`'s state, waiting for (or making) a deferred one.
  std::shared_ptr<const detail::LevelState> state(int level) const;
  /// Index bytes of one level, or the estimate of a deferred one (never waits).
  std::size_t level_index_bytes(int level) const;
  /// Levels anchor_level + 1 .. finest synthesized in full from levels[from - 1] on, from = the
  /// first of them (levels holds from levels).
  void synthesize_from(int from, const LevelCheck& check = {});
};

Model::Model(std::unique_ptr<State> state) : s_(std::move(state)) {}
Model::Model(const Model& other) : s_(std::make_unique<State>(*other.s_)) {}
Model::Model(Model&& other) noexcept = default;
Model& Model::operator=(const Model& other) {
  if (this != &other) s_ = std::make_unique<State>(*other.s_);
  return *this;
}
Model& Model::operator=(Model&& other) noexcept = default;
Model::~Model() = default;

const Hierarchy& Model::hierarchy() const { return *s_->hierarchy; }
std::shared_ptr<const Hierarchy> Model::hierarchy_ptr() const { return s_->hierarchy; }
int Model::level_count() const { return s_->level_count(); }
std::size_t Model::point_count(int level) const { return s_->point_count(level); }
int Model::anchor_level() const { return s_->anchor_level; }
const SynthesisOptions& Model::synthesis_options() const { return s_->synthesis; }

Model::Model(std::shared_ptr<const Hierarchy> hierarchy, SynthesisOptions synthesis)
    : s_(std::make_unique<State>()) {
  s_->hierarchy = std::move(hierarchy);
  s_->synthesis = std::move(synthesis);
  if (!s_->hierarchy || s_->hierarchy->level_count() < 1) {
    throw InvalidInput("Model: empty hierarchy");
  }
  check_start(s_->hierarchy->base, s_->synthesis);
  const detail::ScopedThreads threads(s_->synthesis.threads);
  s_->levels.push_back(detail::given_level(s_->hierarchy->base, true));
  s_->resynthesis.push_back(level_stats(0, LevelOrigin::kGiven, s_->hierarchy->base.size(), 0, 0,
                                        s_->hierarchy->base.size()));
  s_->synthesize_from(1);
}

Model Model::restored(std::shared_ptr<const Hierarchy> hierarchy, SynthesisOptions synthesis,
                      std::vector<PointSet> levels) {
  if (!hierarchy || hierarchy->level_count() < 1) {
    throw InvalidInput("Model::restored: empty hierarchy");
  }
  if (levels.empty() || int(levels.size()) > hierarchy->level_count()) {
    throw InvalidInput("Model::restored: " + std::to_string(levels.size()) +
                       " stored levels for a hierarchy of " +
                       std::to_string(hierarchy->level_count()));
  }
  Model out(std::make_unique<State>());
  out.s_->hierarchy = std::move(hierarchy);
  out.s_->synthesis = std::move(synthesis);
  for (std::size_t l = 0; l < levels.size(); ++l) {
    if (levels[l].size() != out.s_->hierarchy->point_count(int(l))) {
      throw InvalidInput("Model::restored: level " + std::to_string(l) + " has " +
                         std::to_string(levels[l].size()) + " points, the hierarchy " +
                         std::to_string(out.s_->hierarchy->point_count(int(l))));
    }
  }
  check_start(levels.back(), out.s_->synthesis);
  const detail::ScopedThreads threads(out.s_->synthesis.threads);
  for (std::size_t l = 0; l < levels.size(); ++l) {
    const std::size_t n = levels[l].size();
    // Only the anchor's tree is queried (by the next level's surface, and by its next edit).
    out.s_->levels.push_back(detail::given_level(std::move(levels[l]), l + 1 == levels.size()));
    out.s_->resynthesis.push_back(level_stats(int(l), LevelOrigin::kGiven, n, 0, 0, n));
  }
  out.s_->anchor_level = int(out.s_->levels.size()) - 1;
  out.s_->synthesize_from(out.s_->anchor_level + 1);
  return out;
}

void Model::State::synthesize_from(int from, const LevelCheck& check) {
  for (int l = from; l < hierarchy->level_count(); ++l) {
    const std::size_t ul = static_cast<std::size_t>(l);
    levels.push_back(detail::synthesize_level_state(
        *levels[ul - 1], hierarchy->details[ul], level_options(*hierarchy, synthesis, l),
        hierarchy->mls, lazy_normals(synthesis, *hierarchy, l)));
    if (check) check(l, levels.back()->points);  // a lazy level: positions only
    const std::size_t n = levels.back()->points.size();
    resynthesis.push_back(level_stats(l, LevelOrigin::kFull, n, n, n, n));
  }
}

std::shared_ptr<const detail::LevelState> Model::State::state(int level) const {
  if (level < 0 || level >= level_count()) {
    throw InvalidInput("Model: level " + std::to_string(level) + " out of range 0.." +
                       std::to_string(level_count() - 1));
  }
  const std::size_t ul = static_cast<std::size_t>(level);
  if (ul < levels.size()) return levels[ul];
  detail::PendingLevels& p = *pending;
  std::unique_lock lock(p.mutex);
  p.run_or_wait(lock, level);
  const std::size_t at = std::size_t(level - p.first);
  if (at < p.levels.size()) return p.levels[at];
  if (p.error) std::rethrow_exception(p.error);
  throw std::logic_error("Model: a deferred level was never made");
}

void Model::finish() const {
  if (!s_->pending) return;
  std::unique_lock lock(s_->pending->mutex);
  s_->pending->run_or_wait(lock, level_count());
}

bool Model::level_ready(int level) const {
  if (level >= 0 && std::size_t(level) < s_->levels.size()) return true;
  if (!s_->pending || level < 0 || level >= level_count()) return false;
  std::lock_guard lock(s_->pending->mutex);
  return level - s_->pending->first < int(s_->pending->levels.size()) || s_->pending->done;
}

const std::vector<LevelResynthesis>& Model::resynthesis() const {
  if (!s_->pending) return s_->resynthesis;
  finish();
  return s_->pending->resynthesis;  // complete: nobody appends any more
}

const PointSet& Model::level(int level) const { return *level_ptr(level); }

std::shared_ptr<const PointSet> Model::level_ptr(int level) const {
  std::shared_ptr<const detail::LevelState> s = s_->state(level);
  const PointSet* points = &s->with_normals();
  return std::shared_ptr<const PointSet>(std::move(s), points);
}

std::shared_ptr<const std::vector<Vec3>> Model::positions_ptr(int level) const {
  std::shared_ptr<const detail::LevelState> s = s_->state(level);
  const std::vector<Vec3>* positions = &s->points.positions;
  return std::shared_ptr<const std::vector<Vec3>>(std::move(s), positions);
}

std::shared_ptr<const PointAttributes> Model::attributes_ptr(int level) const {
  std::shared_ptr<const detail::LevelState> s = s_->state(level);
  const PointAttributes* attributes = &s->points.attributes;  // set before the level is published
  return std::shared_ptr<const PointAttributes>(std::move(s), attributes);
}

std::shared_ptr<const std::vector<float>> Model::synthesis_reach(int level) const {
  std::shared_ptr<const detail::LevelState> s = s_->state(level);
  const std::vector<float>* reach = &s->reach;
  return std::shared_ptr<const std::vector<float>>(std::move(s), reach);
}

std::shared_ptr<const std::vector<float>> Model::normal_reach(int level) const {
  std::shared_ptr<const detail::LevelState> s = s_->state(level);
  s->with_normals();  // a lazy level makes its normal_reach with its normals
  const std::vector<float>* reach = &s->normal_reach;
  return std::shared_ptr<const std::vector<float>>(std::move(s), reach);
}

bool Model::normals_ready(int level) const {
  if (!level_ready(level)) return false;
  return s_->state(level)->normals_ready();
}

std::size_t Model::lazy_normals_made() { return detail::lazy_normals_made(); }

std::size_t Model::State::level_index_bytes(int level) const {
  const std::size_t ul = static_cast<std::size_t>(level);
  if (ul < levels.size()) return levels[ul]->bytes();
  std::lock_guard lock(pending->mutex);
  const std::size_t at = std::size_t(level - pending->first);
  return at < pending->levels.size() ? pending->levels[at]->bytes()
                                      : pending->estimated_bytes[at];
}

std::size_t Model::index_bytes() const {
  std::size_t bytes = 0;
  for (int l = 0; l < level_count(); ++l) bytes += s_->level_index_bytes(l);
  return bytes;
}

Model Model::deformed(int level, PointSet points) const {
  Model out = deformed_deferred(level, std::move(points));
  // The same work on this thread: the model comes out complete, or throws what it threw.
  for (int l = level + 1; l < level_count(); ++l) out.s_->levels.push_back(out.s_->state(l));
  if (!out.s_->pending) return out;  // the finest level was edited: nothing finer to make
  out.finish();
  out.s_->resynthesis = out.s_->pending->resynthesis;
  out.s_->pending.reset();
  return out;
}

Model Model::deformed_deferred(int level, PointSet points, LevelCheck check) const {
  const std::size_t expected = s_->hierarchy->point_count(level);  // throws on a bad level
  if (points.size() != expected) {
    throw InvalidInput("Model::deformed: level " + std::to_string(level) + " has " +
                       std::to_string(expected) + " points, got " +
                       std::to_string(points.size()));
  }
  if (points.has_normals() && points.normals.size() != points.size()) {
    throw InvalidInput("Model::deformed: normals and positions of different counts");
  }
  validate_point_set(points, 1, "deformed level");
  const std::shared_ptr<const detail::LevelState> old = s_->state(level);
  const PointSet& old_points = old->with_normals();
  fill_normals(points, old_points, s_->hierarchy->normal_k);
  normalize_changed_normals(points, old_points);
  // A deformation moves points; what they carry stays (issue 26), unless the caller sets it.
  if (points.attributes.empty()) points.attributes = old_points.attributes;
  check_start(points, s_->synthesis);
  const detail::ScopedThreads threads(s_->synthesis.threads);

  // This model's finer levels were synthesized from this level when the anchor is at or below
  // it: then each finer level only needs what depends on the change (detail::LevelChange).
  const bool incremental = s_->anchor_level <= level;
  detail::LevelChange change = detail::level_change(old_points, points);
  Model out(std::make_unique<State>());
  out.s_->hierarchy = s_->hierarchy;
  out.s_->synthesis = s_->synthesis;
  for (int l = 0; l < level; ++l) {
    out.s_->levels.push_back(s_->state(l));  // coarser levels are shared
    out.s_->resynthesis.push_back(level_stats(l, LevelOrigin::kKept, point_count(l), 0, 0, 0));
  }
  out.s_->resynthesis.push_back(
      level_stats(level, LevelOrigin::kGiven, points.size(), 0, 0, change.changed.size()));
  out.s_->levels.push_back(detail::given_level(std::move(points), true, old.get(), &change));
  out.s_->anchor_level = level;
  if (level + 1 == level_count()) return out;

  auto pending = std::make_shared<detail::PendingLevels>();
  pending->first = level + 1;
  pending->resynthesis = out.s_->resynthesis;
  for (int l = level + 1; l < level_count(); ++l) {
    pending->estimated_bytes.push_back(s_->level_index_bytes(l));
  }
  // The job holds a copy of this model (its levels are what the incremental steps read, made or
  // deferred) and of the given level.
  pending->job = [previous = *this, given = out.s_->levels.back(), level, incremental,
                  change = std::move(change), check = std::move(check),
                  synthesis = out.s_->synthesis](detail::PendingLevels& sink) mutable {
    const detail::ScopedThreads job_threads(synthesis.threads);
    const Hierarchy& hierarchy = *previous.s_->hierarchy;
    std::shared_ptr<const detail::LevelState> coarse = given;
    bool still_incremental = incremental;
    for (int l = level + 1; l < previous.level_count(); ++l) {
      const std::size_t ul = static_cast<std::size_t>(l);
      const std::size_t n = hierarchy.point_count(l);
      // The previous model's levels, when its levels are of use; one that failed (a deferred
      // level whose check threw) leaves this level and the finer ones to full synthesis.
      std::shared_ptr<const detail::LevelState> old_coarse, old_fine;
      if (still_incremental) {
        try {
          old_coarse = previous.s_->state(l - 1);
          old_fine = previous.s_->state(l);
        } catch (...) {
          still_incremental = false;
        }
      }
      std::shared_ptr<const detail::LevelState> made;
      LevelResynthesis stats;
      if (still_incremental && change.changed.empty()) {
        // Nothing this level reads changed.
        made = old_fine;
        stats = level_stats(l, LevelOrigin::kKept, n, 0, 0, 0);
      } else {
        const LevelSynthesisOptions options = level_options(hierarchy, synthesis, l);
        const bool lazy = lazy_normals(synthesis, hierarchy, l);
        const DetailLevel& details = hierarchy.details[ul];
        if (still_incremental) {
          detail::LevelStep step =
              detail::resynthesize_level_state(*old_coarse, *coarse, change, old_fine, details,
                                               options, hierarchy.mls, lazy);
          if (step.level) {
            step.stats.level = l;
            made = std::move(step.level);
            stats = step.stats;
            change = std::move(step.change);
          }
        }
        if (!made) {
          // Most of the level depends on the change (a rigid motion of the whole coarser
          // level, say), or the previous model's level was not synthesized from the edited
          // one: in full, as a new model.
          made = detail::synthesize_level_state(*coarse, details, options, hierarchy.mls, lazy);
          std::size_t changed = n;
          if (still_incremental) {
            // A lazy level's change is of its positions alone: nothing finer reads it.
            change = lazy ? detail::level_change(positions_of(old_fine->points),
                                                 positions_of(made->points))
                          : detail::level_change(old_fine->points, made->points);
            changed = change.changed.size();
          }
          stats = level_stats(l, LevelOrigin::kFull, n, n, n, changed);
        }
      }
      if (check) check(l, made->points);  // a lazy level: positions only (unpublished yet)
      sink.publish(made, stats);
      coarse = std::move(made);
    }
  };
  out.s_->pending = std::move(pending);
  return out;
}

Model Model::with_band_factors(std::vector<Scalar> factors, const LevelCheck& check) const {
  return with_band_scaling(std::move(factors), s_->synthesis.scale_attributes, check);
}

Model Model::with_band_scaling(std::vector<Scalar> factors, bool scale_attributes,
                               const LevelCheck& check) const {
  for (const Scalar f : factors) {
    if (!std::isfinite(f)) throw InvalidInput("Model::with_band_factors: non-finite factor");
  }
  const detail::ScopedThreads threads(s_->synthesis.threads);
  Model out(std::make_unique<State>());
  out.s_->hierarchy = s_->hierarchy;
  out.s_->synthesis = s_->synthesis;
  out.s_->anchor_level = s_->anchor_level;
  out.s_->synthesis.band_factors = std::move(factors);
  out.s_->synthesis.scale_attributes = scale_attributes;
  for (int l = 0; l <= s_->anchor_level; ++l) {
    out.s_->levels.push_back(s_->state(l));
    out.s_->resynthesis.push_back(level_stats(l, LevelOrigin::kKept, point_count(l), 0, 0, 0));
  }
  // The levels up to the first band whose factor changed are this model's.
  int first = level_count();
  for (int l = s_->anchor_level + 1; l < level_count(); ++l) {
    if (!same_band(s_->synthesis, out.s_->synthesis, std::size_t(l - 1))) {
      first = l;
      break;
    }
    out.s_->levels.push_back(s_->state(l));  // a deferred one is waited for
    out.s_->resynthesis.push_back(level_stats(l, LevelOrigin::kKept, point_count(l), 0, 0, 0));
  }
  out.s_->synthesize_from(first, check);
  return out;
}

namespace {

// Throws unless `given` has the layout of `level`'s attributes and values it can hold.
void check_attribute_layout(const PointAttributes& level, const PointAttributes& given,
                            std::size_t points) {
  bool same = level.size() == given.size();
  for (std::size_t k = 0; same && k < level.size(); ++k) {
    same = level[k].name == given[k].name && level[k].type == given[k].type &&
           level[k].components == given[k].components;
  }
  if (!same) {
    throw InvalidInput("Model::with_attributes: the attributes' channels differ from the level's");
  }
  validate_attributes(given, points, "Model::with_attributes");
}

// Whether two levels' channels hold the same values, bit for bit.
bool same_values(const PointAttributes& a, const PointAttributes& b) {
  if (a.size() != b.size()) return false;
  for (std::size_t k = 0; k < a.size(); ++k) {
    if (a[k].values.size() != b[k].values.size() ||
        std::memcmp(a[k].values.data(), b[k].values.data(),
                    a[k].values.size() * sizeof(double)) != 0) {
      return false;
    }
  }
  return true;
}

}  // namespace

Model Model::with_attributes(int level, PointAttributes attributes) const {
  const std::size_t n = s_->hierarchy->point_count(level);  // throws on a bad level
  const std::shared_ptr<const detail::LevelState> edited = s_->state(level);
  check_attribute_layout(edited->points.attributes, attributes, n);
  Model out(std::make_unique<State>());
  out.s_->hierarchy = s_->hierarchy;
  out.s_->synthesis = s_->synthesis;
  out.s_->anchor_level = std::max(s_->anchor_level, level);
  for (int l = 0; l < level; ++l) {
    out.s_->levels.push_back(s_->state(l));  // coarser levels are shared
    out.s_->resynthesis.push_back(level_stats(l, LevelOrigin::kKept, point_count(l), 0, 0, 0));
  }
  out.s_->levels.push_back(detail::with_level_attributes(edited, std::move(attributes)));
  out.s_->resynthesis.push_back(level_stats(level, LevelOrigin::kGiven, n, 0, 0, 0));
  for (int l = level + 1; l < level_count(); ++l) {
    // Attributes depend on the coarser level's and the residuals alone, not on positions.
    const LevelSynthesisOptions options = level_options(*s_->hierarchy, s_->synthesis, l);
    PointAttributes made = synthesize_attributes(
        out.s_->levels.back()->points.attributes, s_->hierarchy->details[std::size_t(l)],
        options.scale_attributes ? options.band_factor : 1);
    std::shared_ptr<const detail::LevelState> old = s_->state(l);
    // A level whose values come out as they were (no point of it reads an edited one) is shared.
    out.s_->levels.push_back(same_values(old->points.attributes, made)
                                 ? std::move(old)
                                 : detail::with_level_attributes(old, std::move(made)));
    out.s_->resynthesis.push_back(level_stats(l, LevelOrigin::kKept, point_count(l), 0, 0, 0));
  }
  return out;
}

}  // namespace mps
