#pragma once
// The checks an upload's points pass, chunk by chunk, as the whole payload would pass them at
// once: core's reader's finish_read (finite coordinates, finite non-zero normals, then normalized;
// each attribute channel's values), then decode_upload's validate_point_set (at least 16 points;
// the normals once normalized). Each check keeps the first point it refuses, and finish() gives
// the refusal the whole payload's reading would have given first: every coordinate is checked
// before any normal, every normal before the first channel, each channel before the next. The
// messages name the point's index in the whole payload.

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "mps/point_set.h"

namespace mps::server {

class UploadChecks {
 public:
  explicit UploadChecks(std::size_t channels) : channels_(channels) {}

  /// Checks `chunk`, points `first` on of the payload, and normalizes its normals.
  void check(PointSet& chunk, std::uint64_t first);
  /// Whether a point was refused (the upload will fail: its chunks need not be stored).
  bool failed() const;
  /// InvalidInput for the first refusal, in the whole reading's order, of an upload of `points`.
  void finish(std::uint64_t points) const;

 private:
  void check_attribute(const PointAttribute& a, std::size_t k, std::uint64_t first);

  std::optional<std::string> position_;
  std::optional<std::string> normal_;
  std::vector<std::optional<std::string>> channels_;
  std::optional<std::string> normalized_;  ///< validate_point_set's, after normalizing
};

}  // namespace mps::server
