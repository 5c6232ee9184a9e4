#pragma once
// Grouped details (details mode, quantized, any_order): each detail level's tuples grouped by t0
// (MPD3) and encoded in closed loop against the coarser level as the client holds it
// (wire::encode_bounded_details), so that a level's error does not ride on into the next. The
// client's level is kept (cached as raw float64) for the next level's payload.

#include <optional>
#include <vector>

#include "mps/wire/detail_order.h"
#include "stream_source.h"

namespace mps::server {

class GroupedDetailsSource : public LevelPayloadSource {
 public:
  /// `header` is the stream's: its synthesis parameters as the client reads them.
  GroupedDetailsSource(const StreamContext& context, const v1::StreamHeader& header);

  /// The last points level went out: the client's coarse level is that payload decoded.
  void start_from(const LevelPayload& base);

  std::optional<LevelPayload> payload(int level) override;
  void sent(const LevelPayload& payload) override;

 private:
  const wire::BoundedDetails& made();

  const StreamContext& context_;
  Hierarchy client_synthesis_;
  SynthesisOptions client_options_;
  /// Where each point of the last detail level sent went in the client's order, and that level
  /// as the client holds it.
  std::vector<Index> coarse_new_index_;
  std::optional<PointSet> client_coarse_;
  // The level in the making: its tuples in the client's order, encoding, bound, cache key, and
  // the closed loop's result (made on the first cache miss that needs it).
  int level_ = 0;
  std::optional<wire::GroupedDetails> grouped_;
  wire::DetailEncoding encoding_;
  Scalar bound_ = 0;
  std::string key_;
  std::optional<wire::BoundedDetails> made_;
};

}  // namespace mps::server
