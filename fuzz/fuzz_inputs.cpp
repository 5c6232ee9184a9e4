// Fuzz entry point for everything that decodes bytes from outside: the point-set readers (PLY,
// OBJ, OFF, XYZ, Draco) and the wire decoders (Draco and raw point payloads, detail payloads, MPD2
// and MPD3, the latter also against a fixed coarser level for its nearest ranks).
// The first byte picks the decoder; the rest is the payload. The raw decoder shares Draco's case
// (so the corpus keeps its mapping): its point count, from a chunk, is the payload's first 8
// bytes, and that byte's low bits pick the precision and the normals. A decoder may only return or throw
// mps::InvalidInput: a crash, a hang, a sanitizer report or another exception is a bug.
// fuzz_detail_stages.cpp reaches each stage of the detail decoder on its own.

#include <cstddef>
#include <cstdint>
#include <string_view>

#include "detail_fuzz.h"
#include "mps/error.h"
#include "mps/io.h"
#include "mps/wire/codec.h"
#include "mps/wire/raw.h"

namespace {

void decode_raw(std::string_view bytes, std::uint8_t selector) {
  if (bytes.size() < 8) return;
  std::uint64_t count = 0;
  for (int i = 0; i < 8; ++i) count |= std::uint64_t(std::uint8_t(bytes[i])) << (8 * i);
  try {
    mps::wire::decode_raw_points(bytes.substr(8), count, (selector & 8) != 0,
                                 (selector & 16) != 0 ? mps::wire::RawPrecision::kFloat64
                                                      : mps::wire::RawPrecision::kFloat32);
  } catch (const mps::InvalidInput&) {
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size == 0) return 0;
  const std::string_view bytes(reinterpret_cast<const char*>(data) + 1, size - 1);
  try {
    switch (data[0] % 7) {
      case 0: mps::read_point_set(bytes, mps::FileFormat::kPly); break;
      case 1: mps::read_point_set(bytes, mps::FileFormat::kObj); break;
      case 2: mps::read_point_set(bytes, mps::FileFormat::kOff); break;
      case 3: mps::read_point_set(bytes, mps::FileFormat::kXyz); break;
      case 4: mps::read_point_set(bytes, mps::FileFormat::kDraco); break;
      case 5:
        decode_raw(bytes, data[0]);
        mps::wire::decode_points(bytes);
        break;
      case 6:
        try {
          mps::wire::decode_details(bytes, 1000);
        } catch (const mps::InvalidInput&) {
        }
        mps::wire::decode_details(bytes, 1000, nullptr, &mps::fuzz::coarse_level());
        break;
    }
  } catch (const mps::InvalidInput&) {
    // The expected answer to a malformed input.
  }
  return 0;
}
