#pragma once
// The strategies of a stream: one LevelPayloadSource per way a level travels (points, deltas,
// ordered details, grouped details), each in a file of its own. The stream (stream.cpp) asks the
// source its plan names for each level's payload, sends it, and tells the source it went out.

#include <chrono>
#include <optional>
#include <string>

#include "mps/editing.h"
#include "mps/wire/raw.h"
#include "registry.h"
#include "stream_level_encoding.h"
#include "stream_payloads.h"
#include "stream_plan.h"
#include "stream_sender.h"

namespace mps::server {

/// What every source of one stream reads.
struct StreamContext {
  using Clock = std::chrono::steady_clock;
  const Snapshot& snapshot;
  const Model& model;
  const StreamPlan& plan;
  StreamPayloads& payloads;
  /// Quantized details mode aims at the finest level's error of points mode.
  DetailsBudget budget;
  Clock::time_point start = Clock::now();

  double ms_since_start() const { return ms_since(start); }
  static double ms_since(Clock::time_point t) {
    return std::chrono::duration<double, std::milli>(Clock::now() - t).count();
  }
};

class LevelPayloadSource {
 public:
  virtual ~LevelPayloadSource() = default;
  /// The payload of `level`, or nothing where the level is made but not sent (a live level below
  /// the start level, synthesized for the finer ones).
  virtual std::optional<LevelPayload> payload(int level) = 0;
  /// Called once `payload` went out: what the next level is made from.
  virtual void sent(const LevelPayload& payload) { (void)payload; }
};

/// The raw precision of a points encoding (RAW_FLOAT64 or else RAW_FLOAT32).
inline wire::RawPrecision raw_precision(v1::LevelEncoding encoding) {
  return encoding == v1::LEVEL_ENCODING_RAW_FLOAT64 ? wire::RawPrecision::kFloat64
                                                    : wire::RawPrecision::kFloat32;
}

}  // namespace mps::server
