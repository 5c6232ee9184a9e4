#include "mps/wire/assembler.h"

#include <chrono>
#include <string>
#include <utility>

#include "mps/error.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "mps/wire/delta.h"
#include "mps/wire/detail_attributes.h"
#include "mps/wire/raw.h"

namespace mps::wire {

PointSet synthesize_received_level(const Hierarchy& synthesis, const SynthesisOptions& options,
                                   int level, PointSet coarse, DetailLevel details) {
  // Level l - 1 becomes the base of a two-level hierarchy; band factor l - 1 becomes band 0.
  Hierarchy step = synthesis;
  step.base = std::move(coarse);
  step.details.assign(2, DetailLevel{});
  step.details[1] = std::move(details);
  SynthesisOptions band = options;
  band.band_factors.clear();
  if (level >= 1 && static_cast<std::size_t>(level - 1) < options.band_factors.size()) {
    band.band_factors.push_back(options.band_factors[std::size_t(level - 1)]);
  }
  std::vector<PointSet> levels = synthesize_levels(step, 0, step.base, band, 1);
  if (levels.size() != 1) throw InvalidInput("stream: local synthesis produced no level");
  return std::move(levels.front());
}

std::optional<ReceivedLevel> StreamAssembler::add(const v1::StreamLevelsResponse& message) {
  if (message.has_header()) {
    start_version(message);
    return std::nullopt;
  }
  if (!message.has_chunk()) throw InvalidInput("stream: empty message");
  if (!have_header_) throw InvalidInput("stream: level data before the header");
  if (message.version() != version_) {
    throw InvalidInput("stream: level of version " + std::to_string(message.version()) +
                       " inside version " + std::to_string(version_));
  }
  const v1::LevelChunk& chunk = message.chunk();
  if (!append_chunk(chunk)) return std::nullopt;
  ReceivedLevel out = decode_level(chunk);
  keep_level(out);
  return out;
}

void StreamAssembler::start_version(const v1::StreamLevelsResponse& message) {
  if (pending_level_ >= 0) throw InvalidInput("stream: header in the middle of a level");
  header_ = message.header();
  version_ = message.version();
  have_header_ = true;
  synthesis_hierarchy_ = Hierarchy{};
  synthesis_ = SynthesisOptions{};
  from_proto(header_.synthesis(), &synthesis_hierarchy_, &synthesis_);
  attributes_ = attribute_layout(header_.attributes());
  last_level_ = -1;
  last_points_ = PointSet{};
  if (!header_.deltas()) {
    held_.clear();
    held_version_.clear();
  } else if (held_.size() != header_.level_count()) {
    held_.assign(header_.level_count(), PointSet{});
    held_version_.assign(header_.level_count(), 0);
  }
}

bool StreamAssembler::append_chunk(const v1::LevelChunk& chunk) {
  const int level = static_cast<int>(chunk.level());
  if (chunk.chunk_index() == 0) {
    if (pending_level_ >= 0) throw InvalidInput("stream: a level started before the last ended");
    pending_level_ = level;
    pending_chunks_ = 0;
    pending_.clear();
    pending_.reserve(chunk.payload_bytes());
  } else if (pending_level_ != level || chunk.chunk_index() != pending_chunks_) {
    throw InvalidInput("stream: chunk out of order");
  }
  pending_.append(chunk.data());
  payload_bytes_ += chunk.data().size();
  ++pending_chunks_;
  if (pending_chunks_ < chunk.chunk_count()) return false;

  pending_level_ = -1;
  if (pending_.size() != chunk.payload_bytes()) {
    throw InvalidInput("stream: level " + std::to_string(level) + " payload has " +
                       std::to_string(pending_.size()) + " bytes, expected " +
                       std::to_string(chunk.payload_bytes()));
  }
  return true;
}

namespace {

bool is_raw(const v1::LevelChunk& chunk) {
  return chunk.encoding() == v1::LEVEL_ENCODING_RAW_FLOAT32 ||
         chunk.encoding() == v1::LEVEL_ENCODING_RAW_FLOAT64;
}

RawPrecision raw_precision(const v1::LevelChunk& chunk) {
  return chunk.encoding() == v1::LEVEL_ENCODING_RAW_FLOAT64 ? RawPrecision::kFloat64
                                                             : RawPrecision::kFloat32;
}

Vec3 vec(const v1::Vector3& v) { return Vec3(v.x(), v.y(), v.z()); }

bool inside_region(const Vec3& p, const v1::StreamRegion& region) {
  const Vec3 lo = vec(region.box().min());
  const Vec3 hi = vec(region.box().max());
  for (int a = 0; a < 3; ++a) {
    if (!(p[a] >= lo[a] && p[a] <= hi[a])) return false;
  }
  for (const v1::RegionPlane& plane : region.planes()) {
    if (!(vec(plane.normal()).dot(p) + plane.offset() >= 0)) return false;
  }
  return true;
}

}  // namespace

// The points of `points` inside `region` (margin 0), in their order (StreamHeader.details_region).
PointSet inside_region(const PointSet& points, const v1::StreamRegion& region) {
  PointSet out;
  out.attributes = attribute_layout(points.attributes);
  for (std::size_t i = 0; i < points.size(); ++i) {
    if (!inside_region(points.positions[i], region)) continue;
    out.positions.push_back(points.positions[i]);
    if (points.has_normals()) out.normals.push_back(points.normals[i]);
    for (std::size_t a = 0; a < points.attributes.size(); ++a) {
      const PointAttribute& from = points.attributes[a];
      const auto c = std::size_t(from.components);
      out.attributes[a].values.insert(out.attributes[a].values.end(),
                                      from.values.begin() + std::ptrdiff_t(i * c),
                                      from.values.begin() + std::ptrdiff_t((i + 1) * c));
    }
  }
  return out;
}

ReceivedLevel StreamAssembler::decode_level(const v1::LevelChunk& chunk) {
  const int level = static_cast<int>(chunk.level());
  ReceivedLevel out;
  out.version = version_;
  out.level = level;
  out.encoding = chunk.encoding();
  out.payload_bytes = pending_.size();
  out.ready_ms = 1000 * seconds(chunk.ready_after());
  out.server_synthesis_ms = 1000 * seconds(chunk.synthesis_duration());
  if (chunk.delta_base_version() != 0) {
    apply_delta(chunk, out);
  } else if (chunk.encoding() == v1::LEVEL_ENCODING_DRACO && pending_.empty() &&
             chunk.point_count() == 0) {
    // A region stream's level with no point in the region (mps.proto StreamRegion).
  } else if (chunk.encoding() == v1::LEVEL_ENCODING_DRACO) {
    out.points = attributes_.empty() ? decode_points(pending_) : decode_points(pending_, attributes_);
  } else if (is_raw(chunk)) {
    out.points =
        decode_raw_points(pending_, chunk.point_count(), chunk.has_normals(), raw_precision(chunk));
  } else if (chunk.encoding() == v1::LEVEL_ENCODING_DETAILS && pending_.empty() &&
             chunk.point_count() == 0) {
    // A details region stream's level with nothing of the region's closure (StreamRegion).
  } else if (chunk.encoding() == v1::LEVEL_ENCODING_DETAILS) {
    pending_attribute_bytes_ = chunk.attribute_bytes();
    synthesize_details(out);
  } else {
    throw InvalidInput("stream: unknown level encoding");
  }
  if (out.points.size() != chunk.point_count()) {
    throw InvalidInput("stream: level " + std::to_string(level) + " has " +
                       std::to_string(out.points.size()) + " points, expected " +
                       std::to_string(chunk.point_count()));
  }
  if (header_.has_details_region() && chunk.encoding() == v1::LEVEL_ENCODING_DETAILS &&
      chunk.level() == header_.target_level()) {
    out.points = inside_region(out.points, header_.details_region());
  }
  return out;
}

// A delta against the level as this stream sent it for that version: held here.
void StreamAssembler::apply_delta(const v1::LevelChunk& chunk, ReceivedLevel& out) {
  const int level = out.level;
  const std::size_t ul = static_cast<std::size_t>(level);
  if (ul >= held_.size() || held_version_[ul] != chunk.delta_base_version()) {
    throw InvalidInput("stream: a delta of level " + std::to_string(level) + " against version " +
                       std::to_string(chunk.delta_base_version()) +
                       ", but the level held is of version " +
                       std::to_string(ul < held_.size() ? held_version_[ul] : 0));
  }
  PointDelta delta;
  if (chunk.encoding() == v1::LEVEL_ENCODING_DRACO) {
    delta = decode_delta(pending_, chunk.delta_points(), attributes_);
  } else if (is_raw(chunk)) {
    delta = decode_raw_delta(pending_, chunk.delta_points(), chunk.has_normals(),
                             raw_precision(chunk));
  } else {
    throw InvalidInput("stream: a delta in an encoding that carries no points");
  }
  apply_point_delta(held_[ul], delta);
  held_version_[ul] = version_;
  out.points = held_[ul];
  out.delta_base_version = chunk.delta_base_version();
  out.delta_points = delta.size();
}

// Details build on the level just before, as this stream delivered it.
void StreamAssembler::synthesize_details(ReceivedLevel& out) {
  const int level = out.level;
  if (last_level_ != level - 1) {
    throw InvalidInput("stream: details of level " + std::to_string(level) + " without level " +
                       std::to_string(level - 1));
  }
  const auto start = std::chrono::steady_clock::now();
  // With attribute channels, the payload ends in their residuals (LevelChunk.attribute_bytes).
  const std::string_view payload(pending_);
  const std::size_t attribute_bytes = attributes_.empty() ? 0 : pending_attribute_bytes_;
  if (!attributes_.empty() && (attribute_bytes == 0 || attribute_bytes > payload.size())) {
    throw InvalidInput("stream: details of level " + std::to_string(level) +
                       " without the attribute residuals the header announces");
  }
  const std::string_view tuples = payload.substr(0, payload.size() - attribute_bytes);
  DetailLevel details = decode_details(tuples, last_points_.size(), nullptr, &last_points_);
  if (!attributes_.empty()) {
    details.attribute_residuals = decode_attribute_residuals(
        payload.substr(tuples.size()), attributes_, details.size());
  }
  out.points = synthesize_received_level(synthesis_hierarchy_, synthesis_, level,
                                         std::move(last_points_), std::move(details));
  if (out.points.attributes.size() != attributes_.size()) {
    throw InvalidInput("stream: details of level " + std::to_string(level) +
                       " build on a level without the header's attribute channels");
  }
  out.client_synthesis_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
}

// The coarse level of the next details, and with deltas the level the next delta applies to.
void StreamAssembler::keep_level(const ReceivedLevel& out) {
  last_level_ = out.level;
  last_points_ = out.points;
  const std::size_t ul = static_cast<std::size_t>(out.level);
  if (out.delta_base_version == 0 && ul < held_.size()) {
    held_[ul] = out.points;
    held_version_[ul] = version_;
  }
  pending_.clear();
}

}  // namespace mps::wire
