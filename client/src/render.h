#pragma once
// Pictures of point sets: each point drawn as a shaded splat, a small disc in its tangent plane,
// projected orthographically and z-buffered. No gRPC: the client's `render` command and the tests
// call it on any PointSet.

#include <cstdint>
#include <string>
#include <vector>

#include "mps/point_set.h"

namespace mps::client {

/// What part of space the picture shows: a sphere, fitted into the smaller side of the image.
struct RenderFrame {
  Vec3 center = Vec3::Zero();
  Scalar radius = 0;  ///< world units; 0: fit_frame of the points drawn
};

struct RenderOptions {
  int width = 512;   ///< pixels
  int height = 512;  ///< pixels
  /// The camera looks at the frame's centre from this direction: azimuth about the up axis,
  /// counter-clockwise from the next axis (+x for z up, +z for y up, +y for x up), and elevation
  /// above the plane normal to the up axis, in degrees. The up axis points up on the screen.
  Scalar azimuth_deg = -60;
  Scalar elevation_deg = 35;
  int up_axis = 2;  ///< 0 x, 1 y, 2 z
  RenderFrame frame;
  /// Splat radius of a point = splat_scale x the distance to its splat_k-th nearest neighbour, so
  /// coarse levels (larger spacing) get larger splats and still read as a closed surface.
  std::size_t splat_k = 8;
  Scalar splat_scale = 0.8;
  /// Lambert shading, intensity = ambient + (1 - ambient) max(0, n . l), l towards the upper left
  /// of the viewer. Normals are flipped to face the camera (open surfaces are seen from both
  /// sides). A point set without normals gets covariance normals (mps::covariance_normals, k 12).
  Scalar ambient = 0.15;
  std::uint8_t background = 255;  ///< grey level of pixels no splat covers
  /// Issue 26: a set with a colour channel is drawn in its colours, shaded with
  /// colour_ambient + (1 - colour_ambient) max(0, n . l) (lighter than the clay's, so that the
  /// colours read); false draws shaded clay whatever the set carries.
  bool colour = true;
  Scalar colour_ambient = 0.45;
};

/// An 8-bit RGB image, rows top to bottom.
struct Image {
  int width = 0;
  int height = 0;
  std::vector<std::uint8_t> rgb;  ///< width * height * 3
  /// Pixels some splat covers.
  std::size_t covered = 0;
};

/// The frame that holds all `sets` from every direction (one frame for pictures of several
/// levels that line up): centred on the box of their points, through the farthest point plus 4 %,
/// leaving out stray points (the outermost 0.1 % of each coordinate, the farthest 0.1 %).
RenderFrame fit_frame(const std::vector<const PointSet*>& sets);

/// Draws `points` (at least one point; throws InvalidInput for an empty set or a size outside
/// 1..8192 pixels).
Image render_splats(const PointSet& points, const RenderOptions& options = {});

/// The images side by side, left to right, on one row (all of one height).
Image hstack(const std::vector<Image>& images);

/// PNG bytes of `image` (libpng, 8-bit RGB).
std::string encode_png(const Image& image);
/// Writes encode_png(image) to `path`; throws InvalidInput when it cannot.
void write_png(const std::string& path, const Image& image);

}  // namespace mps::client
