#include "shapes.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <numbers>
#include <random>

namespace mps::test {
namespace {
constexpr Scalar kPi = std::numbers::pi_v<Scalar>;
}

PointSet sphere(std::size_t n, Scalar radius, const Vec3& center, Scalar noise,
                std::uint64_t seed) {
  PointSet out;
  out.positions.reserve(n);
  out.normals.reserve(n);
  std::mt19937_64 rng(seed);
  std::normal_distribution<Scalar> gauss(0, 1);
  const Scalar golden = kPi * (3 - std::sqrt(Scalar(5)));
  for (std::size_t i = 0; i < n; ++i) {
    const Scalar z = 1 - 2 * (Scalar(i) + 0.5) / Scalar(n);
    const Scalar s = std::sqrt(std::max(Scalar(0), 1 - z * z));
    const Scalar phi = golden * Scalar(i);
    const Vec3 dir(s * std::cos(phi), s * std::sin(phi), z);
    const Scalar r = radius * (1 + (noise > 0 ? noise * gauss(rng) : 0));
    out.positions.push_back(center + r * dir);
    out.normals.push_back(dir);
  }
  return out;
}

PointSet torus(std::size_t nu, std::size_t nv, Scalar R, Scalar r, std::uint64_t seed) {
  PointSet out;
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<Scalar> jitter(-0.3, 0.3);
  for (std::size_t i = 0; i < nu; ++i) {
    for (std::size_t j = 0; j < nv; ++j) {
      const Scalar u = 2 * kPi * (Scalar(i) + jitter(rng)) / Scalar(nu);
      const Scalar v = 2 * kPi * (Scalar(j) + jitter(rng)) / Scalar(nv);
      const Vec3 ring(std::cos(u), std::sin(u), 0);
      const Vec3 normal = std::cos(v) * ring + std::sin(v) * Vec3::UnitZ();
      out.positions.push_back(R * ring + r * normal);
      out.normals.push_back(normal);
    }
  }
  return out;
}

PointSet height_field(std::size_t n, Scalar amplitude, Scalar frequency, std::uint64_t seed) {
  PointSet out;
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<Scalar> jitter(-0.3, 0.3);
  const Scalar step = 2 / Scalar(n - 1);
  for (std::size_t i = 0; i < n; ++i) {
    for (std::size_t j = 0; j < n; ++j) {
      Scalar x = -1 + step * (Scalar(i) + (i > 0 && i + 1 < n ? jitter(rng) : 0));
      Scalar y = -1 + step * (Scalar(j) + (j > 0 && j + 1 < n ? jitter(rng) : 0));
      const Scalar z = amplitude * std::sin(frequency * x) * std::cos(frequency * y);
      const Scalar dzdx = amplitude * frequency * std::cos(frequency * x) * std::cos(frequency * y);
      const Scalar dzdy = -amplitude * frequency * std::sin(frequency * x) * std::sin(frequency * y);
      out.positions.emplace_back(x, y, z);
      out.normals.push_back(Vec3(-dzdx, -dzdy, 1).normalized());
    }
  }
  return out;
}

PointSet sharp_ridge(std::size_t n, Scalar slope, std::uint64_t seed) {
  PointSet out;
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<Scalar> jitter(-0.3, 0.3);
  const Scalar step = 2 / Scalar(n - 1);
  const Scalar c = 1 / std::sqrt(1 + slope * slope);
  for (std::size_t i = 0; i < n; ++i) {
    for (std::size_t j = 0; j < n; ++j) {
      const Scalar s = -1 + step * (Scalar(i) + jitter(rng));  // arc length across the ridge
      const Scalar y = -1 + step * (Scalar(j) + jitter(rng));
      out.positions.emplace_back(s * c, y, -slope * std::abs(s) * c);
      out.normals.push_back(Vec3(s > 0 ? slope : -slope, 0, 1).normalized());
    }
  }
  return out;
}

PointSet facing_sheets(std::size_t n, Scalar gap, std::uint64_t seed) {
  PointSet out;
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<Scalar> jitter(-0.3, 0.3);
  const Scalar step = 2 / Scalar(n - 1);
  for (int side = 0; side < 2; ++side) {
    const Scalar z = side == 0 ? gap / 2 : -gap / 2;
    for (std::size_t i = 0; i < n; ++i) {
      for (std::size_t j = 0; j < n; ++j) {
        out.positions.emplace_back(-1 + step * (Scalar(i) + jitter(rng)),
                                   -1 + step * (Scalar(j) + jitter(rng)), z);
        out.normals.push_back(side == 0 ? Vec3::UnitZ() : Vec3(-Vec3::UnitZ()));
      }
    }
  }
  return out;
}

PointSet bumpy_sphere(std::size_t n, Scalar amplitude, int frequency) {
  PointSet base = sphere(n);
  PointSet out;
  for (const Vec3& d : base.positions) {
    const Scalar theta = std::acos(std::clamp(d.z(), Scalar(-1), Scalar(1)));
    const Scalar phi = std::atan2(d.y(), d.x());
    const Scalar r = 1 + amplitude * std::sin(frequency * theta) * std::sin(frequency * phi);
    out.positions.push_back(r * d);
  }
  return out;  // no normals: exercises estimation
}

void add_test_attributes(PointSet& points, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_int_distribution<int> jitter(-6, 6);
  PointAttribute colour{"color", AttributeType::kUint8, 3, {}};
  PointAttribute intensity{"intensity", AttributeType::kFloat32, 1, {}};
  for (const Vec3& p : points.positions) {
    for (int c = 0; c < 3; ++c) {
      const Scalar wave = 0.5 + 0.5 * std::sin(3 * p[c] + 2 * c);
      colour.values.push_back(std::clamp(std::round(255 * wave) + jitter(rng), 0.0, 255.0));
    }
    intensity.values.push_back(double(float(p.norm() + 0.01 * jitter(rng))));
  }
  points.attributes = {std::move(colour), std::move(intensity)};
}

std::string shared_data_file(const std::string& name) {
  const std::filesystem::path path = std::filesystem::path(MPS_SHARED_DATA_DIR) / name;
  std::error_code ec;
  return std::filesystem::is_regular_file(path, ec) ? path.string() : std::string();
}

bool shared_data_required() {
  const char* flag = std::getenv("MPS_REQUIRE_SHARED_DATA");
  if (flag == nullptr || std::string(flag).empty() || std::string(flag) == "0") return false;
  std::error_code ec;
  return std::filesystem::is_directory(MPS_SHARED_DATA_DIR, ec);
}

}  // namespace mps::test
