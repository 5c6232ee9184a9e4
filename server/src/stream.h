#pragma once
// A stream of one version, in three steps: the plan (stream_plan.h; here the levels it names,
// each with the source its mode gives it), the payloads (each level's from its
// LevelPayloadSource, through the cache: stream_source.h), and the sending in chunks under flow
// control (stream_sender.h).

#include <functional>
#include <string>

#include "registry.h"
#include "stream_plan.h"
#include "stream_sender.h"

namespace mps::server {

/// Sends one version's part of a stream: header, then each level's chunks, coarse to fine, each
/// level as soon as it is ready. `emit` returns false when the client is gone; `cancelled` is
/// polled between levels. Returns false if stopped early. With a `cache`, the payloads of the
/// snapshot's levels come from it (encoded once per version, level and encoding); levels
/// synthesized for this stream alone (live band factors) are encoded for it. The bytes sent are
/// the same either way.
/// With plan.deltas and a `base` (the version this stream sent last, of the same hierarchy),
/// each level goes as a delta against base's (LevelChunk.delta_base_version), unless more than
/// half of its points changed.
/// With a `reservation`, the stream's hold on the memory budget follows what it holds: its
/// message buffers (stream_base_bytes), a level's encoding work while it encodes, then the
/// payload it sends (its own, or shared with the cache); RESOURCE_EXHAUSTED when that does not
/// fit.
bool stream_version(const std::string& id, const Snapshot& snapshot, const StreamPlan& plan,
                    const Emit& emit, const std::function<bool()>& cancelled,
                    PayloadCache* cache = nullptr, const Snapshot* base = nullptr,
                    MemoryBudget::Reservation* reservation = nullptr);

}  // namespace mps::server
