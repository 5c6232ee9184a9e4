#include "render.h"

#include <png.h>

#include <Eigen/Geometry>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numbers>

#include "mps/error.h"
#include "mps/knn.h"
#include "mps/normals.h"

namespace mps::client {
namespace {

// The camera's orthonormal basis: right, up, and towards the eye.
struct Camera {
  Vec3 right, up, eye;
};

Camera camera(Scalar azimuth_deg, Scalar elevation_deg, int up_axis) {
  const Scalar a = azimuth_deg * std::numbers::pi_v<Scalar> / 180;
  const Scalar e = elevation_deg * std::numbers::pi_v<Scalar> / 180;
  const Vec3 up_world = Vec3::Unit(up_axis);
  const Vec3 e1 = Vec3::Unit((up_axis + 1) % 3), e2 = Vec3::Unit((up_axis + 2) % 3);
  const Vec3 level = std::cos(a) * e1 + std::sin(a) * e2;  // the azimuth's direction
  Camera c;
  c.eye = std::cos(e) * level + std::sin(e) * up_world;
  // Up is the up axis projected off the view direction; straight above or below, the top of
  // the screen is the azimuth's direction turned away.
  Vec3 up = up_world - c.eye.dot(up_world) * c.eye;
  if (up.norm() < 1e-9) up = -level * (e > 0 ? 1 : -1);
  c.up = up.normalized();
  c.right = c.up.cross(c.eye).normalized();
  return c;
}

// Per point: splat_scale times the distance to the splat_k-th nearest other point.
std::vector<Scalar> splat_radii(const PointSet& points, const RenderOptions& o, Scalar fallback) {
  std::vector<Scalar> radii(points.size(), fallback);
  if (points.size() < 2 || o.splat_k == 0) return radii;
  const KnnIndex index(points.positions);
  std::vector<Index> ids;
  std::vector<Scalar> d2;
  for (std::size_t i = 0; i < points.size(); ++i) {
    index.knn(points.positions[i], o.splat_k + 1, ids, d2);  // the point itself comes first
    const Scalar r = o.splat_scale * std::sqrt(d2.back());
    if (r > 0) radii[i] = r;
  }
  return radii;
}

void write_bytes(png_structp png, png_bytep data, png_size_t length) {
  auto* out = static_cast<std::string*>(png_get_io_ptr(png));
  out->append(reinterpret_cast<const char*>(data), length);
}

// The picture from each pixel's shade and point: clay, or the point's colour (issue 26).
Image compose(const PointSet& points, const RenderOptions& o, const std::vector<float>& shade,
              const std::vector<std::size_t>& drawn) {
  const Vec3 clay(0.86, 0.78, 0.66);
  const PointAttribute* colour = o.colour ? find_attribute(points.attributes, kColorAttribute)
                                          : nullptr;
  if (colour != nullptr && colour->point_count() != points.size()) colour = nullptr;
  // 8-bit colour is 0..255, float colour 0..1.
  const Scalar unit = colour != nullptr && !is_float_type(colour->type) ? Scalar(1) / 255 : 1;
  Image image;
  image.width = o.width;
  image.height = o.height;
  image.rgb.resize(shade.size() * 3);
  for (std::size_t at = 0; at < shade.size(); ++at) {
    if (shade[at] < 0) {
      std::fill_n(image.rgb.begin() + std::ptrdiff_t(3 * at), 3, o.background);
      continue;
    }
    ++image.covered;
    Vec3 base = clay;
    Scalar light = shade[at];
    if (colour != nullptr) {
      const std::size_t m = std::size_t(colour->components);
      for (int c = 0; c < 3; ++c) base[c] = unit * colour->values[drawn[at] * m + std::size_t(c)];
      // shade = ambient + (1 - ambient) lambert: the same lambert under the colour's ambient.
      const Scalar lambert = (light - o.ambient) / std::max(Scalar(1e-9), 1 - o.ambient);
      light = o.colour_ambient + (1 - o.colour_ambient) * lambert;
    }
    for (int c = 0; c < 3; ++c) {
      const Scalar value = std::clamp(light * base[c], Scalar(0), Scalar(1));
      image.rgb[3 * at + std::size_t(c)] = std::uint8_t(std::lround(255 * value));
    }
  }
  return image;
}

}  // namespace

RenderFrame fit_frame(const std::vector<const PointSet*>& sets) {
  // Scans carry a few stray points far from the surface: the frame ignores the outermost 0.1 %
  // of every coordinate for its centre and the farthest 0.1 % of the points for its radius.
  std::array<std::vector<Scalar>, 3> coords;
  for (const PointSet* s : sets) {
    if (s == nullptr) continue;
    for (const Vec3& p : s->positions) {
      for (int c = 0; c < 3; ++c) coords[std::size_t(c)].push_back(p[c]);
    }
  }
  RenderFrame frame;
  const std::size_t n = coords[0].size();
  if (n == 0) {
    frame.radius = 1;
    return frame;
  }
  const std::size_t trim = n / 1000;
  const auto quantile = [](std::vector<Scalar>& v, std::size_t k) {
    std::nth_element(v.begin(), v.begin() + std::ptrdiff_t(k), v.end());
    return v[k];
  };
  for (std::size_t c = 0; c < 3; ++c) {
    const Scalar lo = quantile(coords[c], trim), hi = quantile(coords[c], n - 1 - trim);
    frame.center[int(c)] = (lo + hi) / 2;
  }
  std::vector<Scalar> distances;
  distances.reserve(n);
  for (const PointSet* s : sets) {
    if (s == nullptr) continue;
    for (const Vec3& p : s->positions) distances.push_back((p - frame.center).norm());
  }
  // A little margin around the sphere that holds the rest.
  frame.radius = std::max(Scalar(1.04) * quantile(distances, n - 1 - trim), Scalar(1e-12));
  return frame;
}

Image render_splats(const PointSet& input, const RenderOptions& o) {
  if (input.empty()) throw InvalidInput("render: the point set is empty");
  if (o.width < 1 || o.height < 1 || o.width > 8192 || o.height > 8192) {
    throw InvalidInput("render: width and height must be in 1..8192 pixels");
  }
  if (o.up_axis < 0 || o.up_axis > 2) throw InvalidInput("render: up_axis must be 0, 1 or 2");
  PointSet estimated;
  const PointSet* points = &input;
  if (!input.has_normals()) {
    estimated.positions = input.positions;
    if (estimated.size() >= 3) {
      // Unoriented covariance normals (Eq. 1) are enough: splats are turned to the camera anyway,
      // and skipping estimate_normals' orientation pass is most of its time on a large scan.
      const KnnIndex index(estimated.positions);
      estimated.normals = covariance_normals(
          estimated.positions, index, std::vector<Vec3>(estimated.size(), Vec3::UnitZ()), 12);
    } else {
      estimated.normals.assign(estimated.size(), Vec3::UnitZ());
    }
    points = &estimated;
  }
  const RenderFrame frame = o.frame.radius > 0 ? o.frame : fit_frame({points});
  const Camera cam = camera(o.azimuth_deg, o.elevation_deg, o.up_axis);
  const Scalar scale = Scalar(std::min(o.width, o.height)) / (2 * frame.radius);  // px per unit
  const Scalar cx = Scalar(o.width) / 2, cy = Scalar(o.height) / 2;
  const Vec3 light =
      (Scalar(-0.45) * cam.right + Scalar(0.55) * cam.up + Scalar(0.7) * cam.eye).normalized();

  const std::vector<Scalar> radii = splat_radii(*points, o, frame.radius / 200);
  const std::size_t pixels = std::size_t(o.width) * std::size_t(o.height);
  std::vector<Scalar> depth(pixels, -std::numeric_limits<Scalar>::infinity());
  std::vector<float> shade(pixels, -1.0f);
  std::vector<std::size_t> drawn(pixels, 0);  // the point each pixel shows

  for (std::size_t i = 0; i < points->size(); ++i) {
    const Vec3 p = points->positions[i] - frame.center;
    const Scalar u = p.dot(cam.right), v = p.dot(cam.up), w = p.dot(cam.eye);
    Vec3 n(points->normals[i].dot(cam.right), points->normals[i].dot(cam.up),
           points->normals[i].dot(cam.eye));
    if (n.z() < 0) n = -n;  // seen from behind: light the side facing us
    const Scalar lambert = std::max(
        Scalar(0), n.dot(Vec3(light.dot(cam.right), light.dot(cam.up), light.dot(cam.eye))));
    const float intensity = float(o.ambient + (1 - o.ambient) * lambert);
    // A disc of radius r in the plane through p normal to n: the pixel offset (du, dv) lies on
    // it at dw = -(n_u du + n_v dv) / n_w, inside while du^2 + dv^2 + dw^2 <= r^2. n_w is held
    // away from 0 so that grazing splats stay thin ellipses instead of needles.
    const Scalar nw = std::max(n.z(), Scalar(0.2));
    const Scalar r = radii[i];
    const Scalar sx = cx + scale * u, sy = cy - scale * v;
    const Scalar rp = r * scale;
    const int x0 = std::max(0, int(std::floor(sx - rp))), x1 = std::min(o.width - 1, int(sx + rp));
    const int y0 = std::max(0, int(std::floor(sy - rp))), y1 = std::min(o.height - 1, int(sy + rp));
    for (int y = y0; y <= y1; ++y) {
      const Scalar dv = -((Scalar(y) + 0.5) - sy) / scale;
      for (int x = x0; x <= x1; ++x) {
        const Scalar du = ((Scalar(x) + 0.5) - sx) / scale;
        const Scalar dw = -(n.x() * du + n.y() * dv) / nw;
        if (du * du + dv * dv + dw * dw > r * r) continue;
        const std::size_t at = std::size_t(y) * std::size_t(o.width) + std::size_t(x);
        const Scalar z = w + dw;
        if (z > depth[at]) {
          depth[at] = z;
          shade[at] = intensity;
          drawn[at] = i;
        }
      }
    }
  }

  return compose(input, o, shade, drawn);
}

Image hstack(const std::vector<Image>& images) {
  Image out;
  if (images.empty()) return out;
  out.height = images.front().height;
  for (const Image& im : images) {
    if (im.height != out.height) throw InvalidInput("hstack: images of different heights");
    out.width += im.width;
    out.covered += im.covered;
  }
  out.rgb.resize(std::size_t(out.width) * std::size_t(out.height) * 3);
  int left = 0;
  for (const Image& im : images) {
    for (int y = 0; y < im.height; ++y) {
      std::copy_n(
          im.rgb.begin() + std::ptrdiff_t(std::size_t(y) * std::size_t(im.width) * 3),
          std::size_t(im.width) * 3,
          out.rgb.begin() +
              std::ptrdiff_t((std::size_t(y) * std::size_t(out.width) + std::size_t(left)) * 3));
    }
    left += im.width;
  }
  return out;
}

std::string encode_png(const Image& image) {
  if (image.width < 1 || image.height < 1 ||
      image.rgb.size() != std::size_t(image.width) * std::size_t(image.height) * 3) {
    throw InvalidInput("png: the image is empty or its pixels do not match its size");
  }
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  if (png == nullptr) throw InvalidInput("png: cannot create the writer");
  png_infop info = png_create_info_struct(png);
  std::string out;
  // libpng reports errors by longjmp; nothing with a destructor lives between here and the end.
  if (info == nullptr || setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    throw InvalidInput("png: encoding failed");
  }
  png_set_write_fn(png, &out, write_bytes, nullptr);
  png_set_IHDR(png, info, png_uint_32(image.width), png_uint_32(image.height), 8,
               PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT,
               PNG_FILTER_TYPE_DEFAULT);
  png_write_info(png, info);
  for (int y = 0; y < image.height; ++y) {
    png_write_row(png, const_cast<png_bytep>(image.rgb.data() +
                                             std::size_t(y) * std::size_t(image.width) * 3));
  }
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
  return out;
}

void write_png(const std::string& path, const Image& image) {
  const std::string bytes = encode_png(image);
  std::FILE* f = std::fopen(path.c_str(), "wb");
  if (f == nullptr) throw InvalidInput("cannot write '" + path + "'");
  const bool ok = std::fwrite(bytes.data(), 1, bytes.size(), f) == bytes.size();
  if (std::fclose(f) != 0 || !ok) throw InvalidInput("cannot write '" + path + "'");
}

}  // namespace mps::client
