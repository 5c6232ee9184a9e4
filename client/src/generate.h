#pragma once
// Built-in models for demos and tests: deterministic, with analytic unit normals.

#include <cstddef>
#include <cstdint>
#include <string>

#include "mps/point_set.h"

namespace mps::client {

/// An open bumpy surface with a boundary: z = a sin(3 pi x) cos(2 pi y) + small bumps over
/// [-1, 1]^2, on a jittered grid of about `points` points; normals point to +z.
PointSet bumpy_surface(std::size_t points, std::uint64_t seed = 7);

/// A closed detailed shape: a sphere of radius 1 whose radius carries two bands of detail
/// (0.08 at frequency 5, 0.02 at frequency 17), sampled on a Fibonacci lattice; normals outward.
PointSet detailed_blob(std::size_t points);

/// Issue 26: adds an 8-bit RGB colour channel to `points`, bands of colour across the set's box
/// (red a sine of x, green of y, blue of x + y, 2 periods over the box), so that the coarse
/// levels' averaged colours show as blurred bands.
void add_colour_bands(PointSet& points);

/// "bumps" or "blob"; throws InvalidInput on another name.
PointSet generate_shape(const std::string& shape, std::size_t points);

}  // namespace mps::client
