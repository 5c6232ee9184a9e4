#include "stream_deltas.h"

#include <string>
#include <utility>

#include "mps/wire/raw.h"

namespace mps::server {
namespace {

// A delta's payload as the payload cache holds it: a tag byte (0: a delta, 1: the level goes
// whole), the count of points it carries and the level's points (8 bytes each, little endian),
// then the payload proper.
class DeltaPayload {
 public:
  explicit DeltaPayload(PayloadCache::Payload framed) : framed_(std::move(framed)) {}
  static std::string whole() { return std::string(1, '\1'); }
  static std::string of(std::size_t points, std::size_t level_points, const std::string& payload) {
    std::string out(kHeader, '\0');
    for (int b = 0; b < 8; ++b) {
      out[std::size_t(1 + b)] = char((points >> (8 * b)) & 0xFF);
      out[std::size_t(9 + b)] = char((level_points >> (8 * b)) & 0xFF);
    }
    return out + payload;
  }
  bool is_whole() const { return framed_->empty() || (*framed_)[0] != '\0'; }
  std::size_t points() const { return number(1); }
  std::size_t level_points() const { return number(9); }
  std::string_view payload() const { return std::string_view(*framed_).substr(kHeader); }
  const PayloadCache::Payload& framed() const { return framed_; }

 private:
  static constexpr std::size_t kHeader = 17;
  std::size_t number(std::size_t at) const {
    std::size_t n = 0;
    for (std::size_t b = 0; b < 8; ++b) {
      n |= std::size_t(static_cast<unsigned char>((*framed_)[at + b])) << (8 * b);
    }
    return n;
  }
  PayloadCache::Payload framed_;
};

}  // namespace

std::optional<LevelPayload> delta_payload(const StreamContext& context,
                                          const PointsLevel& prepared, const std::string& key,
                                          std::uint64_t base_version,
                                          const std::function<std::optional<LevelDelta>()>& make) {
  const StreamPlan& plan = context.plan;
  const auto encode = [&] {
    const std::optional<LevelDelta> change = make();
    if (!change || change->delta.size() * 2 > change->level_points) return DeltaPayload::whole();
    const wire::PointDelta& delta = change->delta;
    return DeltaPayload::of(
        delta.size(), change->level_points,
        plan.points_encoding == v1::LEVEL_ENCODING_DRACO
            ? wire::encode_delta(delta, prepared.encoding)
            : wire::encode_raw_delta(delta, raw_precision(plan.points_encoding)));
  };
  // Encoded once per pair of versions, encoding (and region: the key says).
  const DeltaPayload delta{context.payloads.cached(
      prepared.level, key + " delta from v" + std::to_string(base_version),
      level_encoding_bytes(plan, prepared.points->size(), false), encode)};
  if (delta.is_whole()) return std::nullopt;
  LevelPayload out;
  out.level = prepared.level;
  out.encoding = plan.points_encoding;
  out.points = delta.level_points();
  out.has_normals = prepared.with_normals;
  out.owner = delta.framed();
  out.data = delta.payload();
  out.ready_ms = prepared.ready_ms;
  out.synthesis_ms = prepared.synthesis_ms;
  out.delta_base_version = base_version;
  out.delta_points = delta.points();
  return out;
}

std::optional<LevelPayload> DeltaSource::payload(int level) {
  const std::optional<PointsLevel> prepared = points_.prepare(level);
  if (!prepared) return std::nullopt;
  const StreamPlan& plan = context_.plan;
  const PointSet& points = *prepared->points;
  // The changed points only, against the level the client holds (the same object when the edit
  // kept it: nothing to compare).
  // With channels (issue 26) a point whose values changed is in the delta too, with them.
  const std::vector<std::string>& channels = plan.points.attributes;
  const std::shared_ptr<const PointSet> held =
      held_points(before_, level, plan.points.with_normals, !channels.empty());
  const auto make = [&]() -> std::optional<LevelDelta> {
    LevelDelta change;
    change.level_points = points.size();
    if (held != prepared->points) {
      change.delta = wire::point_delta(*held, points, prepared->with_normals, channels);
    }
    return change;
  };
  const std::string key =
      points_key(prepared->encoding) + " e" + std::to_string(int(plan.points_encoding));
  std::optional<LevelPayload> delta = delta_payload(context_, *prepared, key, base_version_, make);
  if (!delta) return points_.encode(*prepared);
  return delta;
}

}  // namespace mps::server
