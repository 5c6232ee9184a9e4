#include "mps/io.h"

#include <algorithm>
#include <cctype>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>

#include "io_internal.h"
#include "mps/error.h"

namespace mps {
namespace {

std::string lower_extension(const std::string& path) {
  std::string ext = std::filesystem::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return ext;
}

std::string read_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw IoError("cannot open '" + path + "' for reading");
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (in.bad()) throw IoError("error while reading '" + path + "'");
  return bytes;
}

void write_file(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  if (!out) throw IoError("cannot open '" + path + "' for writing");
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  out.close();
  if (!out) throw IoError("error while writing '" + path + "'");
}

}  // namespace

namespace io_detail {

void finish_read(PointSet& points, const char* format) {
  for (std::size_t i = 0; i < points.positions.size(); ++i) {
    if (!points.positions[i].allFinite()) {
      throw InvalidInput(std::string(format) + ": point " + std::to_string(i) +
                         " has a non-finite coordinate (NaN or Inf)");
    }
  }
  for (std::size_t i = 0; i < points.normals.size(); ++i) {
    Vec3& n = points.normals[i];
    if (!n.allFinite()) {
      throw InvalidInput(std::string(format) + ": normal " + std::to_string(i) +
                         " has a non-finite component (NaN or Inf)");
    }
    const Scalar len = n.norm();
    if (!(len > 0)) {
      throw InvalidInput(std::string(format) + ": normal " + std::to_string(i) +
                         " has zero length");
    }
    n /= len;
  }
  validate_attributes(points.attributes, points.positions.size(), format);
}

}  // namespace io_detail

FileFormat format_from_path(const std::string& path) {
  const std::string ext = lower_extension(path);
  if (ext == ".ply") return FileFormat::kPly;
  if (ext == ".obj") return FileFormat::kObj;
  if (ext == ".off") return FileFormat::kOff;
  if (ext == ".xyz") return FileFormat::kXyz;
  if (ext == ".drc") return FileFormat::kDraco;
  throw InvalidInput("unknown point-set file extension '" + ext + "' of '" + path +
                     "' (expected .ply, .obj, .off, .xyz or .drc)");
}

PointSet read_point_set(const std::string& path) {
  const FileFormat format = format_from_path(path);
  const std::string bytes = read_file(path);
  try {
    return read_point_set(std::string_view(bytes), format);
  } catch (const InvalidInput& e) {
    throw InvalidInput("'" + path + "': " + e.what());
  }
}

PointSet read_point_set(std::string_view bytes, FileFormat format) {
  switch (format) {
    case FileFormat::kPly:
      return io_detail::read_ply(bytes);
    case FileFormat::kObj:
      return io_detail::read_obj(bytes);
    case FileFormat::kOff:
      return io_detail::read_off(bytes);
    case FileFormat::kXyz:
      return io_detail::read_xyz(bytes);
    case FileFormat::kDraco:
      return decode_draco(bytes);
  }
  throw InvalidInput("unknown file format");
}

void write_ply(const std::string& path, const PointSet& points, const PlyWriteOptions& options) {
  write_file(path, encode_ply(points, options));
}

void write_draco(const std::string& path, const PointSet& points,
                 const DracoWriteOptions& options) {
  write_file(path, encode_draco(points, options));
}

void write_point_set(const std::string& path, const PointSet& points) {
  switch (format_from_path(path)) {
    case FileFormat::kPly:
      write_ply(path, points);
      return;
    case FileFormat::kDraco:
      write_draco(path, points);
      return;
    default:
      throw InvalidInput("cannot write '" + path + "': only .ply and .drc are written");
  }
}

}  // namespace mps
