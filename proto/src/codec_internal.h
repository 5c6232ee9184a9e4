#pragma once
// What the point and detail codecs (codec.cpp, detail_codec.cpp) share: internal to mps_wire.

#include <string>

#include "mps/error.h"

namespace mps::wire {

/// Quantization bits as Draco and the detail steps take them: 1..30, else InvalidInput naming
/// `what`.
inline int clamp_bits(int bits, const char* what) {
  if (bits < 1 || bits > 30) {
    throw InvalidInput(std::string(what) + " quantization bits must be in 1..30, got " +
                       std::to_string(bits));
  }
  return bits;
}

}  // namespace mps::wire
