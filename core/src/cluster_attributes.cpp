// A coarse level's attributes (issue 26): each centroid's the mean of its cluster's members',
// with the weights its position gets. Centroids are plain means of their members' (smoothed)
// positions (cluster_split.cpp), so every member weighs 1 / |cluster|; a boundary centroid moved
// to its cluster's outer extent (ClusteringOptions::boundary_gap) still takes the plain mean, as
// it represents the same members.

#include <cstddef>
#include <string>
#include <vector>

#include "mps/clustering.h"
#include "mps/error.h"

namespace mps {
namespace {

/// Colour components as they are averaged: sRGB decoded to linear light, alpha (the fourth)
/// as it is, so that a red and a green point give the colour their mixed light has.
double colour_to_linear(double v, int component, bool eight_bit) {
  const double unit = eight_bit ? v / 255 : v;
  return component == 3 ? unit : srgb_to_linear(unit);
}

double colour_from_linear(double v, int component, bool eight_bit) {
  const double unit = component == 3 ? v : linear_to_srgb(v);
  return eight_bit ? 255 * unit : unit;
}

PointAttribute channel_means(const PointAttribute& fine, const std::vector<Index>& cluster_of,
                             const std::vector<std::size_t>& members, std::size_t clusters) {
  const std::size_t m = std::size_t(fine.components);
  const bool eight_bit = fine.type == AttributeType::kUint8;
  std::vector<double> sums(clusters * m, 0.0);
  for (std::size_t i = 0; i < cluster_of.size(); ++i) {
    for (std::size_t c = 0; c < m; ++c) {
      const double v = fine.values[i * m + c];
      sums[cluster_of[i] * m + c] += fine.is_color() ? colour_to_linear(v, int(c), eight_bit) : v;
    }
  }
  PointAttribute out{fine.name, fine.type, fine.components, std::move(sums)};
  for (std::size_t k = 0; k < clusters; ++k) {
    for (std::size_t c = 0; c < m; ++c) {
      double mean = out.values[k * m + c] / double(members[k]);
      if (fine.is_color()) mean = colour_from_linear(mean, int(c), eight_bit);
      out.values[k * m + c] = to_storage(mean, fine.type);
    }
  }
  return out;
}

}  // namespace

PointAttributes cluster_attribute_means(const PointAttributes& fine,
                                        const std::vector<Index>& cluster_of,
                                        std::size_t clusters) {
  validate_attributes(fine, cluster_of.size(), "cluster_attribute_means input");
  std::vector<std::size_t> members(clusters, 0);
  for (const Index c : cluster_of) {
    if (c >= clusters) {
      throw InvalidInput("cluster_attribute_means: cluster " + std::to_string(c) + " of " +
                         std::to_string(clusters));
    }
    ++members[c];
  }
  for (std::size_t k = 0; k < clusters; ++k) {
    if (members[k] == 0) {
      throw InvalidInput("cluster_attribute_means: cluster " + std::to_string(k) + " is empty");
    }
  }
  PointAttributes out;
  out.reserve(fine.size());
  for (const PointAttribute& a : fine) {
    out.push_back(channel_means(a, cluster_of, members, clusters));
  }
  return out;
}

PointAttributes cluster_attribute_means(const PointAttributes& fine,
                                        const ClusteringResult& clustering) {
  return cluster_attribute_means(fine, clustering.cluster_of, clustering.centroids.size());
}

}  // namespace mps
