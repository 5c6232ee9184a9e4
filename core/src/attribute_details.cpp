#include "mps/attribute_details.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "mps/error.h"

namespace mps {
namespace {

/// Component c of point i's beta interpolation over its base triangle. One expression, used by
/// extraction and synthesis alike, so both see the same double.
double interpolate(const PointAttribute& coarse, const DetailLevel& details, std::size_t i,
                   std::size_t c) {
  const std::size_t m = std::size_t(coarse.components);
  const std::array<Index, 3>& t = details.triangles[i];
  const double b1 = details.beta1[i], b2 = details.beta2[i];
  return (1 - b1 - b2) * coarse.values[std::size_t(t[0]) * m + c] +
         b1 * coarse.values[std::size_t(t[1]) * m + c] +
         b2 * coarse.values[std::size_t(t[2]) * m + c];
}

/// Integer channels store one residual per value, an integer: the value minus the interpolation
/// rounded to the nearest (exact, and small where neighbours agree: what an entropy coder wants).
/// Float channels store two, (r, e): s = base + r lands within an ulp of the value, and
/// e = value - s is then exact (Sterbenz), so s + e is the value itself wherever base and value
/// are not orders of magnitude apart; where that still fails, e is +inf and r the value itself.
std::size_t slots(AttributeType type) { return is_float_type(type) ? 2 : 1; }

void store_residual(double value, double base, AttributeType type, double* out) {
  if (!is_float_type(type)) {
    out[0] = value - std::round(base);
    return;
  }
  const double r = value - base;
  const double s = base + r;
  double e = value - s;
  for (int i = 0; i < 3 && to_storage(s + e, type) != value; ++i) e += value - (s + e);
  if (to_storage(s + e, type) == value) {
    out[0] = r;
    out[1] = e;
  } else {
    out[0] = value;
    out[1] = std::numeric_limits<double>::infinity();
  }
}

double rebuild(double base, const double* residual, AttributeType type, double factor) {
  if (!is_float_type(type)) return to_storage(std::round(base) + factor * residual[0], type);
  if (std::isinf(residual[1])) return to_storage(residual[0], type);
  return to_storage((base + factor * residual[0]) + factor * residual[1], type);
}

void check_triangles(const DetailLevel& details, std::size_t coarse_points) {
  for (const std::array<Index, 3>& t : details.triangles) {
    for (const Index v : t) {
      if (v >= coarse_points) {
        throw InvalidInput("attribute details: base vertex " + std::to_string(v) +
                           " beyond the coarser level's " + std::to_string(coarse_points) +
                           " points");
      }
    }
  }
}

}  // namespace

std::vector<std::vector<double>> attribute_residuals(const PointAttributes& coarse,
                                                     const PointAttributes& fine,
                                                     const DetailLevel& details) {
  if (coarse.size() != fine.size()) {
    throw InvalidInput("attribute details: the levels have different attribute channels");
  }
  std::vector<std::vector<double>> out(fine.size());
  for (std::size_t k = 0; k < fine.size(); ++k) {
    const PointAttribute& a = fine[k];
    const PointAttribute& b = coarse[k];
    if (a.name != b.name || a.type != b.type || a.components != b.components ||
        a.point_count() != details.size()) {
      throw InvalidInput("attribute details: channel '" + a.name + "' does not fit its levels");
    }
    check_triangles(details, b.point_count());
    const std::size_t m = std::size_t(a.components);
    const std::size_t w = slots(a.type);
    out[k].resize(a.values.size() * w);
    for (std::size_t i = 0; i < details.size(); ++i) {
      for (std::size_t c = 0; c < m; ++c) {
        store_residual(a.values[i * m + c], interpolate(b, details, i, c), a.type,
                       &out[k][(i * m + c) * w]);
      }
    }
  }
  return out;
}

PointAttributes synthesize_attributes(const PointAttributes& coarse, const DetailLevel& details,
                                      double factor) {
  if (coarse.empty() || details.attribute_residuals.empty()) return {};
  if (details.attribute_residuals.size() != coarse.size()) {
    throw InvalidInput("attribute details: " + std::to_string(details.attribute_residuals.size()) +
                       " channels of residuals for " + std::to_string(coarse.size()) +
                       " attribute channels");
  }
  PointAttributes out = attribute_layout(coarse);
  for (std::size_t k = 0; k < coarse.size(); ++k) {
    const std::vector<double>& residuals = details.attribute_residuals[k];
    const std::size_t m = std::size_t(coarse[k].components);
    const std::size_t w = slots(coarse[k].type);
    if (residuals.size() != details.size() * m * w) {
      throw InvalidInput("attribute details: channel '" + coarse[k].name + "' has " +
                         std::to_string(residuals.size()) + " residuals for " +
                         std::to_string(details.size()) + " points");
    }
    check_triangles(details, coarse[k].point_count());
    out[k].values.resize(details.size() * m);
    for (std::size_t i = 0; i < details.size(); ++i) {
      for (std::size_t c = 0; c < m; ++c) {
        const double base = interpolate(coarse[k], details, i, c);
        double v = rebuild(base, &residuals[(i * m + c) * w], coarse[k].type, factor);
        if (!std::isfinite(v)) {
          throw InvalidInput("attribute details: channel '" + coarse[k].name + "' of point " +
                             std::to_string(i) + " is not finite");
        }
        if (coarse[k].is_color() && is_float_type(coarse[k].type)) v = std::clamp(v, 0.0, 1.0);
        out[k].values[i * m + c] = v;
      }
    }
  }
  return out;
}

}  // namespace mps
