#include "stream_deltas.h"

#include <string>
#include <utility>

#include "mps/wire/delta.h"
#include "mps/wire/raw.h"

namespace mps::server {
namespace {

// A delta's payload as the payload cache holds it: a tag byte (0: a delta, 1: the level goes
// whole, most of it changed), the count of points it carries (8 bytes, little endian), then the
// payload proper.
class DeltaPayload {
 public:
  explicit DeltaPayload(PayloadCache::Payload framed) : framed_(std::move(framed)) {}
  static std::string whole() { return std::string(1, '\1'); }
  static std::string of(std::size_t points, const std::string& payload) {
    std::string out(9, '\0');
    for (int b = 0; b < 8; ++b) out[std::size_t(1 + b)] = char((points >> (8 * b)) & 0xFF);
    return out + payload;
  }
  bool is_whole() const { return framed_->empty() || (*framed_)[0] != '\0'; }
  std::size_t points() const {
    std::size_t n = 0;
    for (int b = 0; b < 8; ++b) {
      n |= std::size_t(static_cast<unsigned char>((*framed_)[std::size_t(1 + b)])) << (8 * b);
    }
    return n;
  }
  std::string_view payload() const { return std::string_view(*framed_).substr(9); }
  const PayloadCache::Payload& framed() const { return framed_; }

 private:
  PayloadCache::Payload framed_;
};

}  // namespace

std::optional<LevelPayload> DeltaSource::payload(int level) {
  const std::optional<PointsLevel> prepared = points_.prepare(level);
  if (!prepared) return std::nullopt;
  const StreamPlan& plan = context_.plan;
  const PointSet& points = *prepared->points;
  // The changed points only, against the level the client holds (the same object when the edit
  // kept it: nothing to compare), encoded once per pair of versions and encoding.
  // With channels (issue 26) a point whose values changed is in the delta too, with them.
  const std::vector<std::string>& channels = plan.points.attributes;
  const std::shared_ptr<const PointSet> held =
      held_points(before_, level, plan.points.with_normals, !channels.empty());
  const auto encode_delta = [&] {
    wire::PointDelta delta =
        held == prepared->points
            ? wire::PointDelta{}
            : wire::point_delta(*held, points, prepared->with_normals, channels);
    if (delta.size() * 2 > points.size()) return DeltaPayload::whole();
    return DeltaPayload::of(
        delta.size(), plan.points_encoding == v1::LEVEL_ENCODING_DRACO
                          ? wire::encode_delta(delta, prepared->encoding)
                          : wire::encode_raw_delta(delta, raw_precision(plan.points_encoding)));
  };
  const std::string key = points_key(prepared->encoding) + " e" +
                          std::to_string(int(plan.points_encoding)) + " delta from v" +
                          std::to_string(base_version_);
  const DeltaPayload delta{context_.payloads.cached(
      level, key, level_encoding_bytes(plan, points.size(), false), encode_delta)};
  if (delta.is_whole()) return points_.encode(*prepared);
  LevelPayload out;
  out.level = level;
  out.encoding = plan.points_encoding;
  out.points = points.size();
  out.has_normals = prepared->with_normals;
  out.owner = delta.framed();
  out.data = delta.payload();
  out.ready_ms = prepared->ready_ms;
  out.synthesis_ms = prepared->synthesis_ms;
  out.delta_base_version = base_version_;
  out.delta_points = delta.points();
  return out;
}

}  // namespace mps::server
