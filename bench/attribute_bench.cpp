// mps-attribute-bench (issue 26): bytes per point per attribute of a coloured scan, beside
// Draco's single shot (`draco_encoder -point_cloud -qp 14 -cl 7`) of the same input.
//
//   mps-attribute-bench SCAN.ply [WORK_DIR]
//
// For each encoding it prints bytes per input point of the positions and of the colour:
//  - draco_encoder: the scan as given, and the scan written without its colour (the difference
//    is the colour's share).
//  - mps single shot: encode_draco of the finest level at 14 bits, Draco speed 3 (-cl 7), colour
//    as a COLOR attribute (lossless 8-bit), with and without it.
//  - mps hierarchy: analysis with the default options; the colour of the coarsest level as
//    Draco COLOR, plus each finer level's integer residuals (mps/attribute_details.h) as a Draco
//    GENERIC int16 attribute, sequential, lossless. Positions are not counted there (the
//    structure's own figures are in RESULTS.md); the colour share is what details mode would add.
// Streams do not carry attributes yet: these are the encodings' sizes, not a stream's.

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <iostream>
#include <string>

#include "mps/hierarchy.h"
#include "mps/io.h"

namespace fs = std::filesystem;
using namespace mps;

namespace {

std::size_t draco_encoder_bytes(const std::string& in, const std::string& out) {
  const std::string command = "draco_encoder -point_cloud -qp 14 -cl 7 -i '" + in + "' -o '" +
                              out + "' > /dev/null 2>&1";
  if (std::system(command.c_str()) != 0) {
    std::cerr << "draco_encoder failed on " << in << "\n";
    std::exit(1);
  }
  return fs::file_size(out);
}

/// Bytes of `channel` as a Draco attribute of its own: a point set of that channel over one
/// position shared by every point, less the same set without it.
std::size_t channel_bytes(const PointAttribute& channel) {
  PointSet s;
  s.positions.assign(channel.point_count(), Vec3::Zero());
  const DracoWriteOptions options{.position_bits = 0, .speed = 3};
  const std::size_t bare = encode_draco(s, options).size();
  s.attributes = {channel};
  return encode_draco(s, options).size() - bare;
}

double per_point(std::size_t bytes, std::size_t points) { return double(bytes) / double(points); }

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) {
    std::cerr << "usage: mps-attribute-bench SCAN.ply [WORK_DIR]\n";
    return 2;
  }
  const std::string scan = argv[1];
  const fs::path work = argc > 2 ? fs::path(argv[2]) : fs::temp_directory_path();
  const PointSet input = read_point_set(scan);
  const PointAttribute* colour = find_attribute(input.attributes, "color");
  if (colour == nullptr) {
    std::cerr << scan << " has no colour\n";
    return 1;
  }
  const std::size_t n = input.size();
  PointSet bare = input;
  bare.attributes.clear();
  const std::string bare_ply = (work / "bare.ply").string();
  write_ply(bare_ply, bare);
  const std::size_t draco_with = draco_encoder_bytes(scan, (work / "with.drc").string());
  const std::size_t draco_without = draco_encoder_bytes(bare_ply, (work / "without.drc").string());

  const DracoWriteOptions single{.position_bits = 14, .speed = 3};
  const std::size_t mps_with = encode_draco(input, single).size();
  const std::size_t mps_without = encode_draco(bare, single).size();

  const AnalysisResult analysed = analyze(input);
  const Hierarchy& h = analysed.hierarchy;
  std::size_t hierarchy_colour = channel_bytes(*find_attribute(h.base.attributes, "color"));
  for (int l = 1; l < h.level_count(); ++l) {
    const std::vector<double>& r = h.details[std::size_t(l)].attribute_residuals[0];
    PointAttribute residual{"residual", AttributeType::kInt16, colour->components, r};
    hierarchy_colour += channel_bytes(residual);
  }

  // The claim the residuals' bytes stand for: synthesis gives the input's colours back.
  const bool exact = synthesize(h).back().attributes[0].values == colour->values;
  std::printf("%s: %zu points, %d levels, finest colours synthesized bit for bit: %s\n",
              fs::path(scan).filename().c_str(), n, h.level_count(), exact ? "yes" : "NO");
  std::printf("  draco_encoder -qp 14 -cl 7: positions %.3f B/pt, colour %.3f B/pt\n",
              per_point(draco_without, n), per_point(draco_with - draco_without, n));
  std::printf("  mps single shot (14 bits):  positions %.3f B/pt, colour %.3f B/pt\n",
              per_point(mps_without, n), per_point(mps_with - mps_without, n));
  std::printf("  mps hierarchy, lossless:    colour %.3f B/pt (coarsest colours + residuals)\n",
              per_point(hierarchy_colour, n));
  return exact ? 0 : 1;
}
