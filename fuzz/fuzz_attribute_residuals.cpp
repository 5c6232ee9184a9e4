// Fuzz entry point of the attribute residual block of a detail level (issue 26, "MPA1",
// mps/wire/detail_attributes.h), what a details-mode client decodes after each level's tuples.
// Byte 0 picks the channel layout (attribute_fuzz.h), bytes 1-2 the level's point count (little
// endian), the rest is the block. A block that decodes is then synthesized over a fixed coarser
// level (synthesize_attributes, factor 1 and a band factor of 3), as the client does. The decoder
// and the synthesis may only return or throw mps::InvalidInput: a crash, a hang, a sanitizer
// report or another exception is a bug.

#include <cstddef>
#include <cstdint>
#include <string_view>

#include "attribute_fuzz.h"
#include "mps/attribute_details.h"
#include "mps/error.h"
#include "mps/wire/detail_attributes.h"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 3) return 0;
  using namespace mps;
  const auto& layouts = fuzz::attribute_layouts();
  const PointAttributes& layout = layouts[data[0] % layouts.size()];
  const std::size_t points = std::size_t(data[1]) | std::size_t(data[2]) << 8;
  const std::string_view block(reinterpret_cast<const char*>(data) + 3, size - 3);
  try {
    DetailLevel details = fuzz::attribute_tuples(points);
    details.attribute_residuals = wire::decode_attribute_residuals(block, layout, points);
    const PointAttributes coarse = fuzz::coarse_attributes(layout);
    synthesize_attributes(coarse, details);
    synthesize_attributes(coarse, details, 3);
  } catch (const InvalidInput&) {
    // The expected answer to a malformed block.
  }
  return 0;
}
