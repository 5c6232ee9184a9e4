#include "stream.h"

#include <algorithm>
#include <memory>
#include <vector>

#include "mps/wire/convert.h"
#include "stream_attributes.h"
#include "stream_deltas.h"
#include "stream_details.h"
#include "stream_grouped.h"
#include "stream_points.h"
#include "stream_region_details.h"
#include "stream_region_source.h"
#include "stream_source.h"

namespace mps::server {
namespace {

v1::StreamHeader stream_header(const Model& model, const StreamPlan& plan) {
  v1::StreamHeader header;
  header.set_level_count(std::uint32_t(model.level_count()));
  header.set_start_level(std::uint32_t(plan.start_level));
  header.set_target_level(std::uint32_t(plan.target_level));
  header.set_mode(plan.mode);
  for (int l = 0; l < model.level_count(); ++l) header.add_level_points(model.point_count(l));
  header.set_anchor_level(std::uint32_t(model.anchor_level()));
  header.set_last_points_level(std::uint32_t(plan.last_points_level));
  wire::to_proto(model.hierarchy(), plan.synthesis, header.mutable_synthesis());
  *header.mutable_quantization() = plan.quantization;
  header.set_points_encoding(plan.points_encoding);
  header.set_deltas(plan.deltas);
  for (const Scalar margin : plan.region_margins) header.add_region_margins(margin);
  if (plan.region && plan.mode == v1::TRANSFER_MODE_DETAILS) {
    *header.mutable_details_region() = request_region(*plan.region);
  }
  if (plan.detail) {
    for (const Scalar s : plan.detail->spacings) header.add_level_spacings(s);
    for (const Scalar r : plan.detail->radii) header.add_lod_radii(r);
  }
  header_attributes(model, plan, &header);
  return header;
}

// The sources of one stream, one per way its levels travel, and which level takes which.
class StreamSources {
 public:
  StreamSources(const StreamContext& context, const v1::StreamHeader& header,
                const Snapshot* base) {
    const StreamPlan& plan = context.plan;
    if (plan.grouped_details) {
      grouped_ = std::make_unique<GroupedDetailsSource>(context, header);
    } else {
      ordered_ = std::make_unique<OrderedDetailsSource>(context);
    }
    points_ = std::make_unique<PointsSource>(context, grouped_.get());
    // Deltas need the levels the client holds: base's, of the same hierarchy (an analysis makes
    // another one, with other levels).
    const Model& model = context.model;
    if (plan.deltas && base != nullptr && base->model &&
        base->model->hierarchy_ptr() == model.hierarchy_ptr()) {
      deltas_ = std::make_unique<DeltaSource>(context, *points_, *base->model, base->version);
    }
    if (plan.region || plan.detail) {
      // A region follower's deltas are against the region's part of the levels it holds.
      region_ = deltas_ ? std::make_unique<RegionPointsSource>(context, *points_, base->model.get(),
                                                               base->version)
                        : std::make_unique<RegionPointsSource>(context, *points_);
    }
    if (plan.region && plan.mode == v1::TRANSFER_MODE_DETAILS) {
      region_details_ = std::make_unique<RegionDetailsSource>(context, *points_);
    }
  }

  LevelPayloadSource& source_of(const StreamPlan& plan, int level) {
    // Details over a region: the closure from the last points level on (levels below it go as
    // a points region stream's: nothing is synthesized from them).
    if (region_details_ && level >= plan.last_points_level) return *region_details_;
    if (level > plan.last_points_level) {
      return grouped_ ? static_cast<LevelPayloadSource&>(*grouped_) : *ordered_;
    }
    if (region_) return *region_;
    return deltas_ ? static_cast<LevelPayloadSource&>(*deltas_) : *points_;
  }

 private:
  std::unique_ptr<GroupedDetailsSource> grouped_;
  std::unique_ptr<OrderedDetailsSource> ordered_;
  std::unique_ptr<PointsSource> points_;
  std::unique_ptr<DeltaSource> deltas_;
  std::unique_ptr<RegionPointsSource> region_;
  std::unique_ptr<RegionDetailsSource> region_details_;
};

// The levels a stream makes, coarse to fine: from the start level, or with live band factors
// from the anchor (the last level the snapshot holds as such; the finer ones are synthesized
// from it), to the target level.
std::vector<int> levels_to_make(const Model& model, const StreamPlan& plan) {
  const int anchor = model.anchor_level();
  const int first = plan.live ? std::min(plan.start_level, std::max(anchor, 0)) : plan.start_level;
  std::vector<int> levels;
  for (int level = first; level <= plan.target_level; ++level) levels.push_back(level);
  return levels;
}

}  // namespace

bool stream_version(const std::string& id, const Snapshot& snapshot, const StreamPlan& plan,
                    const Emit& emit, const std::function<bool()>& cancelled, PayloadCache* cache,
                    const Snapshot* base, MemoryBudget::Reservation* reservation) {
  const auto start = StreamContext::Clock::now();
  const Model& model = *snapshot.model;
  const StreamSender sender(id, snapshot.version, plan.chunk_bytes, emit, cancelled);
  const v1::StreamHeader header = stream_header(model, plan);
  if (!sender.send_header(header)) return false;

  StreamPayloads payloads(id, snapshot.version, plan, cache, reservation);
  const StreamContext context{snapshot, model, plan, payloads, details_budget(model, plan), start};
  StreamSources sources(context, header, base);
  for (const int level : levels_to_make(model, plan)) {
    if (cancelled()) return false;
    LevelPayloadSource& source = sources.source_of(plan, level);
    const std::optional<LevelPayload> payload = source.payload(level);
    if (!payload) continue;
    if (!sender.send_level(*payload)) return false;
    source.sent(*payload);
  }
  return true;
}

}  // namespace mps::server
