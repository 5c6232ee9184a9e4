#include "upload_stream_checks.h"

#include <cmath>

#include "mps/attributes.h"
#include "mps/error.h"

namespace mps::server {

void UploadChecks::check(PointSet& chunk, std::uint64_t first) {
  const auto at = [&](std::size_t i) { return std::to_string(first + i); };
  for (std::size_t i = 0; i < chunk.positions.size() && !position_; ++i) {
    if (!chunk.positions[i].allFinite()) {
      position_ = "PLY: point " + at(i) + " has a non-finite coordinate (NaN or Inf)";
    }
  }
  for (std::size_t i = 0; i < chunk.normals.size(); ++i) {
    Vec3& n = chunk.normals[i];
    if (!n.allFinite()) {
      if (!normal_) normal_ = "PLY: normal " + at(i) + " has a non-finite component (NaN or Inf)";
      continue;
    }
    const Scalar length = n.norm();
    if (!(length > 0)) {
      if (!normal_) normal_ = "PLY: normal " + at(i) + " has zero length";
      continue;
    }
    n /= length;
    // A normal whose length overflows becomes zero (or worse) here, and validate_point_set
    // refuses it after the reader's checks.
    if (!normalized_ && !n.allFinite()) {
      normalized_ = "uploaded point set: normal " + at(i) + " is not finite";
    } else if (!normalized_ && n.squaredNorm() == 0) {
      normalized_ = "uploaded point set: normal " + at(i) + " has zero length";
    }
  }
  for (std::size_t k = 0; k < chunk.attributes.size(); ++k) {
    if (!channels_[k]) check_attribute(chunk.attributes[k], k, first);
  }
}

// Core's validate_values, value by value in the same order (the first refusal of the channel).
void UploadChecks::check_attribute(const PointAttribute& a, std::size_t k, std::uint64_t first) {
  const bool integral = !is_float_type(a.type);
  const bool unit = a.is_color() && !integral;
  for (std::size_t v = 0; v < a.values.size(); ++v) {
    const double x = a.values[v];
    const bool finite = std::isfinite(x);
    const bool typed = !integral || to_storage(x, a.type) == x;  // integral and within range
    const bool within = !unit || (x >= 0 && x <= 1);
    if (finite && typed && within) continue;
    // The message is made only for the value refused.
    const std::string prefix = "PLY: attribute '" + a.name + "' ";
    const std::string at = "point " + std::to_string(first + v / std::size_t(a.components));
    if (!finite) {
      channels_[k] = prefix + "is not finite (NaN or Inf) at " + at;
    } else if (!typed) {
      channels_[k] = prefix + "at " + at + " holds " + std::to_string(x) + ", not a " +
                     std::string(attribute_type_name(a.type)) + " value";
    } else {
      channels_[k] =
          prefix + "at " + at + " holds " + std::to_string(x) + "; float colour lies within 0..1";
    }
    return;
  }
}

bool UploadChecks::failed() const {
  if (position_ || normal_ || normalized_) return true;
  for (const auto& c : channels_) {
    if (c) return true;
  }
  return false;
}

void UploadChecks::finish(std::uint64_t points) const {
  if (position_) throw InvalidInput(*position_);
  if (normal_) throw InvalidInput(*normal_);
  for (const auto& c : channels_) {
    if (c) throw InvalidInput(*c);
  }
  if (points < 16) {
    throw InvalidInput("uploaded point set has " + std::to_string(points) +
                       " points; at least 16 are needed");
  }
  if (normalized_) throw InvalidInput(*normalized_);
}

}  // namespace mps::server
