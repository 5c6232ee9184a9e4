#pragma once
// Generated analytic shapes with known answers, for tests. Every generator is deterministic
// (fixed seeds); normals are the analytic unit normals (outward on closed shapes).

#include <cstdint>
#include <string>

#include "mps/point_set.h"

namespace mps::test {

/// n points on a sphere (Fibonacci lattice, near-uniform), optional Gaussian radial noise of
/// standard deviation noise * radius.
PointSet sphere(std::size_t n, Scalar radius = 1, const Vec3& center = Vec3::Zero(),
                Scalar noise = 0, std::uint64_t seed = 1);

/// Torus around z with major radius R and minor radius r, on a jittered nu x nv grid.
PointSet torus(std::size_t nu, std::size_t nv, Scalar R = 1, Scalar r = 0.35,
               std::uint64_t seed = 2);

/// Height field z = amplitude * sin(fx x) cos(fy y) over [-1,1]^2 on a jittered n x n grid: an
/// open surface with a boundary. Normals point to +z.
PointSet height_field(std::size_t n, Scalar amplitude = 0.1, Scalar frequency = 3,
                      std::uint64_t seed = 3);

/// A roof z = -slope |x| over [-1,1]^2 in arc length across the ridge (so the n x n jittered
/// samples are even on the surface), with the faces' normals: an open surface with a sharp fold
/// along the y axis.
PointSet sharp_ridge(std::size_t n, Scalar slope, std::uint64_t seed = 6);

/// Two parallel square sheets [-1,1]^2 at z = +-gap/2, n x n points each, normals facing away
/// from each other (the two sides of a thin plate, Figure 2a).
PointSet facing_sheets(std::size_t n, Scalar gap, std::uint64_t seed = 4);

/// Bumpy sphere: radius 1 + amplitude * product of sines (a closed detailed shape).
PointSet bumpy_sphere(std::size_t n, Scalar amplitude = 0.05, int frequency = 6);

/// Adds a colour channel (uint8 RGB, a smooth function of position plus a fixed-seed jitter of
/// a few levels, so that neighbours differ) and a float32 `intensity` to `points`.
void add_test_attributes(PointSet& points, std::uint64_t seed = 5);

/// Path of a file in ../shared/data, or empty if the folder or the file is absent.
std::string shared_data_file(const std::string& name);

/// Whether a scan test must fail rather than skip when its file is absent: the environment sets
/// MPS_REQUIRE_SHARED_DATA (to anything but "" or "0") and the ../shared/data folder exists. CI
/// sets it, so that a renamed or missing scan cannot turn the scan tests into silent skips.
bool shared_data_required();

}  // namespace mps::test
