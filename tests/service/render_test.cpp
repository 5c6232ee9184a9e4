// The client's splat renderer (client/src/render.h): a sphere draws as a disc of its analytic
// area, sparse and dense samplings of one surface cover about the same pixels (splats grow with
// the spacing), pictures differ between samplings and views, and the PNG is well formed.

#include "render.h"

#include <gtest/gtest.h>

#include <cmath>
#include <numbers>

#include "mps/error.h"
#include "shapes.h"

namespace mps::client {
namespace {

constexpr Scalar kPi = std::numbers::pi_v<Scalar>;

// n points spread evenly on the unit sphere (Fibonacci spiral), outward normals.
PointSet fibonacci_sphere(std::size_t n, Scalar radius = 1) {
  PointSet out;
  const Scalar golden = kPi * (3 - std::sqrt(Scalar(5)));
  for (std::size_t i = 0; i < n; ++i) {
    const Scalar z = 1 - 2 * (Scalar(i) + 0.5) / Scalar(n);
    const Scalar s = std::sqrt(1 - z * z);
    const Vec3 d(s * std::cos(golden * Scalar(i)), s * std::sin(golden * Scalar(i)), z);
    out.positions.push_back(radius * d);
    out.normals.push_back(d);
  }
  return out;
}

RenderOptions framed(int size, Scalar frame_radius) {
  RenderOptions o;
  o.width = o.height = size;
  o.frame.center = Vec3::Zero();
  o.frame.radius = frame_radius;
  return o;
}

// Splat radius bound in pixels of a sampling of the unit sphere: splat_scale times the k-th
// neighbour distance, about sqrt(k / (pi density)) for density n / (4 pi).
Scalar splat_pixels(std::size_t n, const RenderOptions& o) {
  const Scalar spacing = std::sqrt(Scalar(o.splat_k) * 4 / Scalar(n));
  return o.splat_scale * spacing * Scalar(o.width) / (2 * o.frame.radius);
}

TEST(Render, ASphereDrawsAsADiscOfItsAnalyticArea) {
  const RenderOptions o = framed(256, 1.6);
  const Scalar disc_px = Scalar(o.width) / (2 * o.frame.radius);  // the unit radius in pixels
  for (const std::size_t n : {std::size_t(500), std::size_t(20000)}) {
    for (const Scalar elevation : {-70.0, 0.0, 35.0}) {
      RenderOptions view = o;
      view.elevation_deg = elevation;
      const Image image = render_splats(fibonacci_sphere(n), view);
      const Scalar r_splat = splat_pixels(n, o);
      const Scalar analytic = kPi * disc_px * disc_px;
      SCOPED_TRACE("n " + std::to_string(n) + " elevation " + std::to_string(elevation));
      // Splats reach past the silhouette by at most their radius, never short of it by more than
      // a pixel; the rim band bounds the difference.
      EXPECT_GT(Scalar(image.covered), kPi * (disc_px - 1) * (disc_px - 1));
      EXPECT_LT(Scalar(image.covered), kPi * (disc_px + r_splat) * (disc_px + r_splat));
      EXPECT_NEAR(Scalar(image.covered) / analytic, 1, 2 * (r_splat + 1) / disc_px);
      // A disc: no hole inside, nothing outside.
      std::size_t holes = 0, outside = 0;
      for (int y = 0; y < image.height; ++y) {
        for (int x = 0; x < image.width; ++x) {
          const Scalar dx = x + 0.5 - image.width / 2.0, dy = y + 0.5 - image.height / 2.0;
          const Scalar d = std::hypot(dx, dy);
          const bool covered = image.rgb[3 * (std::size_t(y) * image.width + x)] != 255 ||
                               image.rgb[3 * (std::size_t(y) * image.width + x) + 1] != 255;
          if (d < disc_px - r_splat - 1 && !covered) ++holes;
          if (d > disc_px + r_splat + 1 && covered) ++outside;
        }
      }
      EXPECT_EQ(holes, 0u);
      EXPECT_EQ(outside, 0u);
    }
  }
}

TEST(Render, CoarseSamplingsCoverTheSurfaceAsDenseOnesDo) {
  // A height field seen from above at 1,024 and at 29,929 points: the coarse one's splats grow
  // with its spacing, so both cover the square [-1, 1]^2 without holes.
  RenderOptions o;
  o.width = o.height = 200;
  o.elevation_deg = 90;  // straight down; azimuth -90 puts +x to the right, +y up
  o.azimuth_deg = -90;
  o.frame.radius = 1.5;
  const Scalar px = Scalar(o.width) / (2 * o.frame.radius);  // pixels per unit
  const auto inside_covered = [&](const Image& image) {
    std::size_t inside = 0, covered = 0;
    for (int y = 0; y < image.height; ++y) {
      for (int x = 0; x < image.width; ++x) {
        const Scalar u = (x + 0.5 - image.width / 2.0) / px,
                     v = (y + 0.5 - image.height / 2.0) / px;
        if (std::abs(u) > 0.98 || std::abs(v) > 0.98) continue;
        ++inside;
        if (image.rgb[3 * (std::size_t(y) * image.width + x) + 2] != 255) ++covered;
      }
    }
    return Scalar(covered) / Scalar(inside);
  };
  const Image coarse = render_splats(test::height_field(32, 0.05), o);
  const Image dense = render_splats(test::height_field(173, 0.05), o);
  EXPECT_EQ(inside_covered(coarse), 1.0);
  EXPECT_EQ(inside_covered(dense), 1.0);
  // Beyond the square only by the rim of splats: a spacing or two of the coarse grid.
  const Scalar square = std::pow(2 * px, 2);
  EXPECT_LT(Scalar(coarse.covered), std::pow(2 * px + 2 * 0.3 * px, 2));
  EXPECT_LT(Scalar(dense.covered), std::pow(2 * px + 2 * 0.05 * px, 2));
  EXPECT_GT(Scalar(dense.covered), 0.99 * square);
  EXPECT_NE(coarse.rgb, dense.rgb);  // the pictures of two levels differ
}

TEST(Render, ShadingFollowsTheNormalsAndTheViewChangesThePicture) {
  const PointSet sphere = fibonacci_sphere(5000);
  const RenderOptions o = framed(128, 1.4);
  const Image a = render_splats(sphere, o);
  RenderOptions turned = o;
  turned.azimuth_deg += 90;
  turned.elevation_deg = -20;
  // A sphere looks the same from every side, but the light moves with the camera; flipping the
  // normals changes nothing either (splats face the camera).
  EXPECT_NEAR(Scalar(render_splats(sphere, turned).covered) / Scalar(a.covered), 1, 0.01);
  PointSet flipped = sphere;
  for (Vec3& n : flipped.normals) n = -n;
  EXPECT_EQ(render_splats(flipped, o).rgb, a.rgb);
  // Lambert: the pixel facing the light is lit, the rim is darker, nothing is black (ambient).
  int brightest = 0, darkest = 255;
  for (std::size_t i = 0; i < a.rgb.size(); i += 3) {
    if (a.rgb[i] == 255 && a.rgb[i + 1] == 255) continue;  // background
    brightest = std::max(brightest, int(a.rgb[i]));
    darkest = std::min(darkest, int(a.rgb[i]));
  }
  EXPECT_GT(brightest, 200);
  EXPECT_LT(darkest, 100);
  EXPECT_GT(darkest, 0);
  // Without normals the renderer estimates them; the silhouette is the same disc.
  PointSet bare;
  bare.positions = sphere.positions;
  EXPECT_NEAR(Scalar(render_splats(bare, o).covered) / Scalar(a.covered), 1, 0.01);
}

// Issue 26: a set with colour draws in it (8-bit and float colour alike), the clay picture stays
// the one of before without colour or with RenderOptions::colour off.
TEST(Render, ColouredPointsDrawInTheirColoursAndClayStaysAsItWas) {
  const PointSet sphere = fibonacci_sphere(5000);
  PointSet coloured = sphere;
  PointAttribute colour{"color", AttributeType::kUint8, 3, {}};
  for (const Vec3& p : sphere.positions) {
    // Red where the camera's right is (y > 0 seen from azimuth -60), blue elsewhere.
    const bool red = p.y() > 0;
    colour.values.insert(colour.values.end(), {red ? 230.0 : 20.0, 20.0, red ? 20.0 : 230.0});
  }
  coloured.attributes.push_back(colour);
  RenderOptions o = framed(128, 1.4);
  o.azimuth_deg = 0;  // looking from +x: +y is on the right
  o.elevation_deg = 0;
  const Image clay = render_splats(sphere, o);
  const Image drawn = render_splats(coloured, o);
  EXPECT_EQ(drawn.covered, clay.covered);
  const auto pixel = [&](const Image& im, int x, int y, int c) {
    return int(im.rgb[3 * (std::size_t(y) * std::size_t(im.width) + std::size_t(x)) + c]);
  };
  // A pixel right of the centre is red, one left of it blue; clay has red > green > blue both.
  EXPECT_GT(pixel(drawn, 84, 64, 0), 3 * pixel(drawn, 84, 64, 2));
  EXPECT_GT(pixel(drawn, 44, 64, 2), 3 * pixel(drawn, 44, 64, 0));
  EXPECT_GT(pixel(clay, 44, 64, 0), pixel(clay, 44, 64, 2));
  RenderOptions off = o;
  off.colour = false;
  EXPECT_EQ(render_splats(coloured, off).rgb, clay.rgb);
  // Float colour 0..1 draws as its 8-bit equal.
  PointSet floats = coloured;
  floats.attributes[0].type = AttributeType::kFloat32;
  for (double& v : floats.attributes[0].values) v /= 255;
  const Image f = render_splats(floats, o);
  for (std::size_t i = 0; i < f.rgb.size(); ++i) {
    ASSERT_NEAR(int(f.rgb[i]), int(drawn.rgb[i]), 1) << i;
  }
}

TEST(Render, TheFrameIgnoresStrayPointsAndTheUpAxisPointsUp) {
  PointSet sphere = fibonacci_sphere(5000);
  sphere.positions.push_back(Vec3(100, 0, 0));  // a stray point of a scan
  sphere.normals.push_back(Vec3::UnitX());
  const RenderFrame frame = fit_frame({&sphere});
  EXPECT_NEAR(frame.center.norm(), 0, 1e-3);
  EXPECT_NEAR(frame.radius, 1.04, 1e-3);
  // A thin rod along each axis, seen from the side with that axis up, stands upright.
  for (int axis = 0; axis < 3; ++axis) {
    PointSet rod;
    for (int i = 0; i <= 400; ++i) {
      Vec3 p = Vec3::Zero();
      p[axis] = -1 + i / 200.0;
      rod.positions.push_back(p);
      rod.normals.push_back(Vec3::Unit((axis + 1) % 3));
    }
    RenderOptions o = framed(100, 1.2);
    o.up_axis = axis;
    o.elevation_deg = 0;
    o.azimuth_deg = 30;
    const Image image = render_splats(rod, o);
    int x0 = 100, x1 = -1, y0 = 100, y1 = -1;
    for (int y = 0; y < 100; ++y) {
      for (int x = 0; x < 100; ++x) {
        if (image.rgb[3 * (std::size_t(y) * 100 + x) + 2] == 255) continue;
        x0 = std::min(x0, x), x1 = std::max(x1, x), y0 = std::min(y0, y), y1 = std::max(y1, y);
      }
    }
    EXPECT_GT(y1 - y0, 70) << "axis " << axis;
    EXPECT_LT(x1 - x0, 10) << "axis " << axis;
  }
}

TEST(Render, PngIsWellFormedAndErrorsAreInvalidInput) {
  const Image image = render_splats(fibonacci_sphere(300), framed(64, 1.5));
  const std::string png = encode_png(image);
  ASSERT_GT(png.size(), 8u + 25u);
  EXPECT_EQ(png.substr(0, 8), std::string("\x89PNG\r\n\x1a\n", 8));
  EXPECT_EQ(png.substr(12, 4), "IHDR");
  EXPECT_EQ(png.substr(png.size() - 8, 4), "IEND");
  const Image strip = hstack({image, image, image});
  EXPECT_EQ(strip.width, 3 * 64);
  EXPECT_EQ(strip.covered, 3 * image.covered);
  EXPECT_THROW(render_splats(PointSet{}), InvalidInput);
  RenderOptions huge;
  huge.width = 0;
  EXPECT_THROW(render_splats(fibonacci_sphere(10), huge), InvalidInput);
  RenderOptions sideways;
  sideways.up_axis = 3;
  EXPECT_THROW(render_splats(fibonacci_sphere(10), sideways), InvalidInput);
  EXPECT_THROW(write_png("/nonexistent-dir/x.png", image), InvalidInput);
}

}  // namespace
}  // namespace mps::client
