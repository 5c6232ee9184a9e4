// Attributes through the hierarchy (issue 26): coarse levels are the weighted cluster means
// (against a brute-force oracle), details rebuild them exactly, deformations keep them, band
// scaling leaves them alone unless asked.

#include <gtest/gtest.h>

#include <cmath>
#include <memory>
#include <vector>

#include "mps/attribute_details.h"
#include "mps/editing.h"
#include "mps/error.h"
#include "mps/hierarchy.h"
#include "mps/levels.h"
#include "shapes.h"

namespace mps {
namespace {

PointSet coloured_model() {
  PointSet s = test::bumpy_sphere(6000, 0.05, 6);
  test::add_test_attributes(s);
  return s;
}

const AnalysisResult& analysed() {
  static const AnalysisResult result = [] {
    AnalysisOptions options;
    options.levels = 3;
    return analyze(coloured_model(), options);
  }();
  return result;
}

/// The oracle: for cluster k, scan every point for its members and average them with the
/// textbook sRGB formulas, in long double. Colour comes back unrounded (0..255): means of two
/// dark values often land on a half in sRGB's linear segment, where double and long double may
/// round either way.
std::vector<double> brute_force_means(const PointAttribute& fine, const std::vector<Index>& of,
                                      std::size_t clusters) {
  const int m = fine.components;
  std::vector<double> out;
  for (std::size_t k = 0; k < clusters; ++k) {
    for (int c = 0; c < m; ++c) {
      long double sum = 0;
      double scalar_sum = 0;  // in index order, as the float32 mean must match to the bit
      long count = 0;
      for (std::size_t i = 0; i < of.size(); ++i) {
        if (of[i] != k) continue;
        const long double v = fine.values[i * std::size_t(m) + std::size_t(c)];
        if (fine.is_color()) {
          const long double u = v / 255;
          sum += u <= 0.04045L ? u / 12.92L : std::pow((u + 0.055L) / 1.055L, 2.4L);
        } else {
          scalar_sum += double(v);
        }
        ++count;
      }
      long double mean = sum / count;
      if (fine.is_color()) {
        mean = mean <= 0.0031308L ? 12.92L * mean : 1.055L * std::pow(mean, 1 / 2.4L) - 0.055L;
        out.push_back(double(255 * mean));  // unrounded: see the comparison
      } else {
        out.push_back(double(float(scalar_sum / double(count))));  // intensity is float32
      }
    }
  }
  return out;
}

TEST(AttributeMeans, RedAndGreenMixInLinearLight) {
  // One cluster of a red and a green point: linear light gives (188, 188, 0), not the (128, 128,
  // 0) of averaging the encoded values.
  const PointAttributes fine = {{"color", AttributeType::kUint8, 3, {255, 0, 0, 0, 255, 0}}};
  const PointAttributes coarse = cluster_attribute_means(fine, std::vector<Index>{0, 0}, 1);
  EXPECT_EQ(coarse[0].values, (std::vector<double>{188, 188, 0}));
  EXPECT_THROW(cluster_attribute_means(fine, std::vector<Index>{0, 2}, 2), InvalidInput);
  EXPECT_THROW(cluster_attribute_means(fine, std::vector<Index>{0, 0}, 2), InvalidInput);
}

TEST(AttributeMeans, CoarseLevelsAreTheBruteForceClusterMeans) {
  const AnalysisResult& result = analysed();
  const std::vector<PointSet>& levels = result.levels;
  ASSERT_EQ(levels.size(), 3u);
  // The analysis coarsens the input (its normals kept) exactly as coarsen() does here.
  const CoarseningResult step = coarsen(levels[2], AnalysisOptions{}.coarsening);
  ASSERT_EQ(step.coarse.centroids.size(), levels[1].size());
  ASSERT_EQ(levels[1].attributes.size(), 2u);
  for (std::size_t k = 0; k < 2; ++k) {
    const std::vector<double> oracle = brute_force_means(
        levels[2].attributes[k], step.coarse.cluster_of, step.coarse.centroids.size());
    const std::vector<double>& got = levels[1].attributes[k].values;
    ASSERT_EQ(got.size(), oracle.size());
    for (std::size_t v = 0; v < got.size(); ++v) {
      if (levels[1].attributes[k].is_color()) {
        // The nearest 8-bit value (a half either way).
        ASSERT_LE(std::abs(got[v] - oracle[v]), 0.5 + 1e-9) << "colour value " << v;
        ASSERT_EQ(got[v], std::round(got[v]));
      } else {
        ASSERT_EQ(got[v], oracle[v]) << levels[1].attributes[k].name << " value " << v;
      }
    }
  }
  for (const PointSet& level : levels) validate_point_set(level, 1);
}

TEST(AttributeDetails, SynthesisRebuildsEveryLevelBitForBit) {
  const AnalysisResult& result = analysed();
  const std::vector<PointSet> synthesized = synthesize(result.hierarchy);
  ASSERT_EQ(synthesized.size(), result.levels.size());
  for (std::size_t l = 0; l < synthesized.size(); ++l) {
    ASSERT_EQ(synthesized[l].attributes.size(), 2u) << l;
    for (std::size_t k = 0; k < 2; ++k) {
      EXPECT_EQ(synthesized[l].attributes[k].values, result.levels[l].attributes[k].values) << l;
    }
  }
  // The finest level is the input's colour and intensity, bit for bit.
  const PointSet input = coloured_model();
  EXPECT_EQ(synthesized.back().attributes[0].values, input.attributes[0].values);
  EXPECT_EQ(synthesized.back().attributes[1].values, input.attributes[1].values);
}

TEST(AttributeDetails, Float64ChannelsComeBackExactly) {
  PointSet s = test::bumpy_sphere(3000, 0.05, 6);
  PointAttribute precise{"precise", AttributeType::kFloat64, 1, {}};
  for (std::size_t i = 0; i < s.size(); ++i) precise.values.push_back(std::sqrt(double(i) + 0.1));
  s.attributes = {precise};
  AnalysisOptions options;
  options.levels = 2;
  const AnalysisResult result = analyze(s, options);
  EXPECT_EQ(synthesize(result.hierarchy).back().attributes[0].values, precise.values);
}

TEST(AttributeDetails, DeformationKeepsColours) {
  const AnalysisResult& result = analysed();
  const Model m(std::make_shared<const Hierarchy>(result.hierarchy));
  PointSet moved = m.level(1);
  moved.attributes.clear();  // a deformation that sends positions only
  Affine3x4 motion = identity_affine();
  motion(0, 0) = 1.5;
  motion.col(3) = Vec3(0.3, -1, 2);
  transform_points(moved, motion);
  const Model d = m.deformed(1, moved);
  for (int l = 1; l < d.level_count(); ++l) {
    ASSERT_EQ(d.level(l).attributes.size(), 2u);
    EXPECT_EQ(d.level(l).attributes[0].values, result.levels[std::size_t(l)].attributes[0].values);
  }
  EXPECT_NE(d.level(2).positions, m.level(2).positions);
}

TEST(AttributeDetails, BandScalingLeavesAttributesUnlessAsked) {
  const AnalysisResult& result = analysed();
  SynthesisOptions flat;
  flat.band_factors = {0, 0};
  const std::vector<PointSet> kept = synthesize(result.hierarchy, flat);
  EXPECT_EQ(kept.back().attributes[0].values, result.levels.back().attributes[0].values);
  flat.scale_attributes = true;
  const std::vector<PointSet> smoothed = synthesize(result.hierarchy, flat);
  // A factor of 0 leaves only the interpolation of the coarser level: no longer the input.
  EXPECT_NE(smoothed.back().attributes[0].values, result.levels.back().attributes[0].values);
  validate_point_set(smoothed.back(), 1);
}

TEST(AttributeDetails, HostileResidualsAreInvalidInput) {
  const AnalysisResult& result = analysed();
  DetailLevel details = result.hierarchy.details[1];
  details.attribute_residuals[0].pop_back();
  EXPECT_THROW(synthesize_attributes(result.levels[0].attributes, details), InvalidInput);
  details = result.hierarchy.details[1];
  details.attribute_residuals.pop_back();
  EXPECT_THROW(synthesize_attributes(result.levels[0].attributes, details), InvalidInput);
  details = result.hierarchy.details[1];
  details.attribute_residuals[1][5] = std::nan("");
  EXPECT_THROW(synthesize_attributes(result.levels[0].attributes, details), InvalidInput);
  details = result.hierarchy.details[1];
  // Details stored before attributes existed: no residuals, no attributes, no error.
  details.attribute_residuals.clear();
  EXPECT_TRUE(synthesize_attributes(result.levels[0].attributes, details).empty());
}

}  // namespace
}  // namespace mps
