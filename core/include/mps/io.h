#pragma once
// Reading and writing point sets: PLY (ascii, binary little/big endian), OBJ, OFF, XYZ, Draco.
// Every reader treats its input as hostile: a truncated or malformed file, a wrong count, NaN/Inf
// coordinates all raise InvalidInput with a message that names the problem.

#include <cstdint>
#include <string>
#include <string_view>

#include "mps/point_set.h"

namespace mps {

enum class FileFormat { kPly, kObj, kOff, kXyz, kDraco };

/// Picks the format from a path's extension (.ply .obj .off .xyz .drc, case-insensitive).
/// Throws InvalidInput on an unknown extension.
FileFormat format_from_path(const std::string& path);

/// Reads a point set from a file, choosing the format by extension. Faces are ignored; `nx ny nz`
/// (PLY/XYZ with six columns/OBJ `vn` when counts match) become normals. PLY vertex properties
/// become attributes (mps/attributes.h): `red green blue` (all uchar or all float 0..1, with
/// `alpha` of their type) the colour channel, every other scalar property a channel of its name
/// and type (lists are skipped, but a list named red, green, blue, alpha or intensity is an
/// error); Draco's COLOR attribute the colour, its GENERIC ones generic0, generic1, ...
/// Throws IoError if the file cannot be opened, InvalidInput if malformed.
PointSet read_point_set(const std::string& path);

/// Same, from bytes in memory (for uploads).
PointSet read_point_set(std::string_view bytes, FileFormat format);

struct PlyWriteOptions {
  bool binary = true;          ///< binary little endian, else ascii
  bool double_precision = false;  ///< float64 properties instead of float32
};
std::string encode_ply(const PointSet& points, const PlyWriteOptions& options = {});
void write_ply(const std::string& path, const PointSet& points, const PlyWriteOptions& options = {});

struct DracoWriteOptions {
  /// Quantization bits for positions; 0 stores float32 losslessly.
  int position_bits = 0;
  /// Quantization bits for normals (ignored when position_bits is 0: lossless then too).
  int normal_bits = 12;
  /// Quantization bits for float attributes (GENERIC, float colour) when position_bits > 0;
  /// 0 keeps them lossless. Integer attributes (8-bit colour) are always exact.
  int attribute_bits = 0;
  /// Draco speed 0 (best) .. 10 (fastest).
  int speed = 5;
};
/// Point order is kept (sequential encoding); duplicates are never merged.
std::string encode_draco(const PointSet& points, const DracoWriteOptions& options = {});
void write_draco(const std::string& path, const PointSet& points,
                 const DracoWriteOptions& options = {});
/// Decodes a Draco point cloud (or mesh: its vertices). Throws InvalidInput on a corrupted payload,
/// and first on one that fails check_draco_header.
PointSet decode_draco(std::string_view bytes);

/// Checks a Draco payload's header before Draco decodes it: the "DRACO" magic, no metadata, and
/// counts (points; faces and vertices of a mesh) that the payload's size can hold, at most
/// kDracoMaxElementsPerByte per byte. Draco allocates every attribute for the claimed count before
/// it reads a value, so without this a 100-byte payload that claims 2^31 points costs gigabytes.
/// Throws InvalidInput naming the problem; `what` prefixes the message.
inline constexpr std::uint64_t kDracoMaxElementsPerByte = 16;
void check_draco_header(std::string_view bytes, const char* what = "Draco");

/// Writes by extension (.ply or .drc).
void write_point_set(const std::string& path, const PointSet& points);

}  // namespace mps
