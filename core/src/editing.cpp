#include "mps/editing.h"

#include <Eigen/Geometry>
#include <Eigen/LU>
#include <omp.h>

#include <cmath>
#include <string>
#include <utility>

#include "mps/error.h"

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
  const std::vector<Vec3> fresh =
      covariance_normals(points.positions, index, points.normals, normal_k);
  const std::ptrdiff_t n = static_cast<std::ptrdiff_t>(points.size());
#pragma omp parallel
  {
    std::vector<Index> neighbours;
    std::vector<Scalar> d2;
#pragma omp for schedule(dynamic, 1024)
    for (std::ptrdiff_t si = 0; si < n; ++si) {
      const std::size_t i = static_cast<std::size_t>(si);
      bool affected = moved[i] != 0;
      if (!affected) {
        index.knn(points.positions[i], normal_k, neighbours, d2);
        for (const Index j : neighbours) affected = affected || moved[j] != 0;
      }
      if (affected && fresh[i].allFinite()) points.normals[i] = fresh[i];
    }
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

/// Appends to `levels` (which ends at the anchor) the levels synthesized above the anchor.
void synthesize_above(const Hierarchy& hierarchy, const SynthesisOptions& options, int anchor,
                      std::vector<std::shared_ptr<const PointSet>>& levels) {
  std::vector<PointSet> finer =
      synthesize_levels(hierarchy, anchor, *levels[static_cast<std::size_t>(anchor)], options);
  for (PointSet& p : finer) levels.push_back(std::make_shared<const PointSet>(std::move(p)));
}

}  // namespace

void transform_points(PointSet& points, const Affine3x4& transform) {
  check_finite(transform, "transform_points");
  const Mat3 a = transform.leftCols<3>();
  const Vec3 t = transform.col(3);
  const Scalar scale = a.norm();
  const Scalar det = a.determinant();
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

Model::Model(std::shared_ptr<const Hierarchy> hierarchy, SynthesisOptions synthesis)
    : hierarchy_(std::move(hierarchy)), synthesis_(std::move(synthesis)) {
  if (!hierarchy_ || hierarchy_->level_count() < 1) throw InvalidInput("Model: empty hierarchy");
  levels_.push_back(std::make_shared<const PointSet>(hierarchy_->base));
  synthesize_above(*hierarchy_, synthesis_, anchor_level_, levels_);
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
  Model out;
  out.hierarchy_ = std::move(hierarchy);
  out.synthesis_ = std::move(synthesis);
  for (std::size_t l = 0; l < levels.size(); ++l) {
    if (levels[l].size() != out.hierarchy_->point_count(int(l))) {
      throw InvalidInput("Model::restored: level " + std::to_string(l) + " has " +
                         std::to_string(levels[l].size()) + " points, the hierarchy " +
                         std::to_string(out.hierarchy_->point_count(int(l))));
    }
    out.levels_.push_back(std::make_shared<const PointSet>(std::move(levels[l])));
  }
  out.anchor_level_ = int(out.levels_.size()) - 1;
  synthesize_above(*out.hierarchy_, out.synthesis_, out.anchor_level_, out.levels_);
  return out;
}

const PointSet& Model::level(int level) const { return *level_ptr(level); }

std::shared_ptr<const PointSet> Model::level_ptr(int level) const {
  if (level < 0 || level >= level_count()) {
    throw InvalidInput("Model: level " + std::to_string(level) + " out of range 0.." +
                       std::to_string(level_count() - 1));
  }
  return levels_[static_cast<std::size_t>(level)];
}

Model Model::deformed(int level, PointSet points) const {
  const std::size_t expected = hierarchy_->point_count(level);  // throws on a bad level
  if (points.size() != expected) {
    throw InvalidInput("Model::deformed: level " + std::to_string(level) + " has " +
                       std::to_string(expected) + " points, got " +
                       std::to_string(points.size()));
  }
  if (points.has_normals() && points.normals.size() != points.size()) {
    throw InvalidInput("Model::deformed: normals and positions of different counts");
  }
  validate_point_set(points, 1, "deformed level");
  fill_normals(points, *levels_[static_cast<std::size_t>(level)], hierarchy_->normal_k);
  normalize_normals(points);
  Model out = *this;
  out.levels_.resize(static_cast<std::size_t>(level));  // coarser levels are shared
  out.levels_.push_back(std::make_shared<const PointSet>(std::move(points)));
  out.anchor_level_ = level;
  synthesize_above(*hierarchy_, out.synthesis_, out.anchor_level_, out.levels_);
  return out;
}

Model Model::with_band_factors(std::vector<Scalar> factors) const {
  for (const Scalar f : factors) {
    if (!std::isfinite(f)) throw InvalidInput("Model::with_band_factors: non-finite factor");
  }
  Model out = *this;
  out.synthesis_.band_factors = std::move(factors);
  out.levels_.resize(static_cast<std::size_t>(anchor_level_) + 1);
  synthesize_above(*hierarchy_, out.synthesis_, out.anchor_level_, out.levels_);
  return out;
}

}  // namespace mps
