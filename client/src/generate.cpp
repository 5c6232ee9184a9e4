#include "generate.h"

#include <algorithm>
#include <cmath>
#include <numbers>
#include <random>

#include "mps/error.h"

namespace mps::client {
namespace {
constexpr Scalar kPi = std::numbers::pi_v<Scalar>;
}

PointSet bumpy_surface(std::size_t points, std::uint64_t seed) {
  const auto n = static_cast<std::size_t>(std::max(4.0, std::round(std::sqrt(double(points)))));
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<Scalar> jitter(-0.3, 0.3);
  const Scalar a = 0.12;
  const Scalar b = 0.02;
  PointSet out;
  out.positions.reserve(n * n);
  out.normals.reserve(n * n);
  const Scalar step = 2 / Scalar(n - 1);
  for (std::size_t i = 0; i < n; ++i) {
    for (std::size_t j = 0; j < n; ++j) {
      const Scalar x = std::clamp(-1 + (Scalar(i) + jitter(rng)) * step, Scalar(-1), Scalar(1));
      const Scalar y = std::clamp(-1 + (Scalar(j) + jitter(rng)) * step, Scalar(-1), Scalar(1));
      // Two bands: a large wave and small bumps.
      const Scalar z = a * std::sin(3 * kPi * x) * std::cos(2 * kPi * y) +
                       b * std::sin(11 * kPi * x) * std::sin(11 * kPi * y);
      const Scalar dzdx = a * 3 * kPi * std::cos(3 * kPi * x) * std::cos(2 * kPi * y) +
                          b * 11 * kPi * std::cos(11 * kPi * x) * std::sin(11 * kPi * y);
      const Scalar dzdy = -a * 2 * kPi * std::sin(3 * kPi * x) * std::sin(2 * kPi * y) +
                          b * 11 * kPi * std::sin(11 * kPi * x) * std::cos(11 * kPi * y);
      out.positions.emplace_back(x, y, z);
      out.normals.push_back(Vec3(-dzdx, -dzdy, 1).normalized());
    }
  }
  return out;
}

PointSet detailed_blob(std::size_t points) {
  // r(d) = 1 + 0.08 f5(d) + 0.02 f17(d), f_k(d) = sin(k x) sin(k y) sin(k z) on the unit
  // direction d; the surface is F(p) = |p| - r(p / |p|) = 0 and its normal is grad F.
  const auto radius = [](const Vec3& d) {
    return 1 + 0.08 * std::sin(5 * d.x()) * std::sin(5 * d.y()) * std::sin(5 * d.z()) +
           0.02 * std::sin(17 * d.x()) * std::sin(17 * d.y()) * std::sin(17 * d.z());
  };
  const Scalar golden = kPi * (3 - std::sqrt(Scalar(5)));
  PointSet out;
  out.positions.reserve(points);
  out.normals.reserve(points);
  for (std::size_t i = 0; i < points; ++i) {
    const Scalar z = 1 - 2 * (Scalar(i) + 0.5) / Scalar(points);
    const Scalar s = std::sqrt(std::max(Scalar(0), 1 - z * z));
    const Scalar phi = golden * Scalar(i);
    const Vec3 d(s * std::cos(phi), s * std::sin(phi), z);
    const Vec3 p = radius(d) * d;
    // Central differences of F = |p| - r(p/|p|).
    const auto F = [&](const Vec3& q) { return q.norm() - radius(q.normalized()); };
    const Scalar h = 1e-6;
    Vec3 g;
    for (int c = 0; c < 3; ++c) {
      Vec3 e = Vec3::Zero();
      e[c] = h;
      g[c] = (F(p + e) - F(p - e)) / (2 * h);
    }
    out.positions.push_back(p);
    out.normals.push_back(g.normalized());
  }
  return out;
}

void add_colour_bands(PointSet& points) {
  const BoundingBox box = bounding_box(points.positions);
  const Vec3 size = (box.max - box.min).cwiseMax(Vec3::Constant(1e-12));
  PointAttribute colour{std::string(kColorAttribute), AttributeType::kUint8, 3, {}};
  colour.values.reserve(3 * points.size());
  for (const Vec3& p : points.positions) {
    const Vec3 u = (p - box.min).cwiseQuotient(size);
    // Red across x, green across y, blue along the diagonal: smooth on any shape (z would follow
    // the bumps' detail).
    const Scalar along[3] = {u.x(), u.y(), 0.5 * (u.x() + u.y())};
    for (int c = 0; c < 3; ++c) {
      const Scalar band = 0.5 + 0.5 * std::sin(2 * kPi * (2 * along[c] + Scalar(c) / 3));
      colour.values.push_back(std::round(30 + 200 * band));
    }
  }
  points.attributes.push_back(std::move(colour));
}

PointSet generate_shape(const std::string& shape, std::size_t points) {
  if (points < 64) throw InvalidInput("generate needs at least 64 points");
  if (shape == "bumps") return bumpy_surface(points);
  if (shape == "blob") return detailed_blob(points);
  throw InvalidInput("unknown shape '" + shape + "' (bumps or blob)");
}

}  // namespace mps::client
