// Round trips for every format, hostile inputs for every reader, and the shared scans.

#include <gtest/gtest.h>

#include <bit>
#include <chrono>
#include <cmath>
#include <cstring>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <random>
#include <string>

#include <unistd.h>

#include "mps/error.h"
#include "mps/io.h"
#include "shapes.h"
#include "shared_data.h"

namespace mps {
namespace {

/// A sphere whose coordinates are exactly representable as float32, so float formats round-trip
/// bit for bit.
PointSet float_sphere(std::size_t n, bool normals = true) {
  PointSet s = test::sphere(n, 2.5, Vec3(0.25, -1, 3), 0.01, 7);
  for (Vec3& p : s.positions) p = p.cast<float>().cast<Scalar>();
  for (Vec3& v : s.normals) v = v.cast<float>().cast<Scalar>();
  if (!normals) s.normals.clear();
  return s;
}

void expect_same(const PointSet& a, const PointSet& b) {
  ASSERT_EQ(a.size(), b.size());
  ASSERT_EQ(a.normals.size(), b.normals.size());
  for (std::size_t i = 0; i < a.size(); ++i) {
    ASSERT_EQ(a.positions[i], b.positions[i]) << "point " << i;
  }
  // Normals are renormalized on reading: equal up to float rounding of the unit length.
  for (std::size_t i = 0; i < a.normals.size(); ++i) {
    ASSERT_LT((a.normals[i] - b.normals[i]).norm(), 1e-6) << "normal " << i;
  }
}

template <class T>
void put(std::string& out, T v, bool big_endian = false) {
  char raw[sizeof(T)];
  std::memcpy(raw, &v, sizeof(T));
  if (big_endian != (std::endian::native == std::endian::big)) std::reverse(raw, raw + sizeof(T));
  out.append(raw, sizeof(T));
}

std::string temp_path(const std::string& name) {
  return (std::filesystem::temp_directory_path() /
          ("mps_io_test_" + std::to_string(::getpid()) + "_" + name))
      .string();
}

TEST(PlyIo, BinaryFloatRoundTripIsExact) {
  const PointSet s = float_sphere(500);
  expect_same(s, read_point_set(encode_ply(s), FileFormat::kPly));
  const PointSet p = float_sphere(300, false);
  const PointSet back = read_point_set(encode_ply(p), FileFormat::kPly);
  EXPECT_FALSE(back.has_normals());
  expect_same(p, back);
}

TEST(PlyIo, AsciiRoundTripIsExactInFloatAndDouble) {
  const PointSet s = float_sphere(400);
  expect_same(s, read_point_set(encode_ply(s, {.binary = false}), FileFormat::kPly));
  // Doubles that are not floats survive a double-precision ascii or binary file exactly.
  const PointSet d = test::torus(20, 10);
  const PointSet ascii =
      read_point_set(encode_ply(d, {.binary = false, .double_precision = true}), FileFormat::kPly);
  const PointSet binary =
      read_point_set(encode_ply(d, {.binary = true, .double_precision = true}), FileFormat::kPly);
  ASSERT_EQ(ascii.size(), d.size());
  for (std::size_t i = 0; i < d.size(); ++i) {
    EXPECT_EQ(ascii.positions[i], d.positions[i]);
    EXPECT_EQ(binary.positions[i], d.positions[i]);
  }
}

TEST(PlyIo, BigEndianDoublesWithFacesFirstAndExtraProperties) {
  std::string ply =
      "ply\nformat binary_big_endian 1.0\ncomment faces come first\n"
      "element face 2\nproperty list uchar int vertex_indices\nproperty uchar flags\n"
      "element vertex 3\nproperty double x\nproperty uchar red\nproperty double y\n"
      "property double z\nproperty float nz\nproperty float nx\nproperty float ny\n"
      "element edge 1\nproperty int a\nproperty int b\nend_header\n";
  // face 0: 3 indices, face 1: 4 indices.
  put<std::uint8_t>(ply, 3);
  for (int i : {0, 1, 2}) put<std::int32_t>(ply, i, true);
  put<std::uint8_t>(ply, 9);
  put<std::uint8_t>(ply, 4);
  for (int i : {0, 1, 2, 0}) put<std::int32_t>(ply, i, true);
  put<std::uint8_t>(ply, 9);
  const double xyz[3][3] = {{1.5, -2.25, 1e-7}, {3, 4, 5}, {-0.1, 0.2, -0.3}};
  for (const auto& p : xyz) {
    put<double>(ply, p[0], true);
    put<std::uint8_t>(ply, 200);
    put<double>(ply, p[1], true);
    put<double>(ply, p[2], true);
    put<float>(ply, 2.0f, true);  // nz
    put<float>(ply, 0.0f, true);  // nx
    put<float>(ply, 0.0f, true);  // ny
  }
  put<std::int32_t>(ply, 0, true);
  put<std::int32_t>(ply, 1, true);
  const PointSet s = read_point_set(ply, FileFormat::kPly);
  ASSERT_EQ(s.size(), 3u);
  ASSERT_TRUE(s.has_normals());
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(s.positions[i], Vec3(xyz[i][0], xyz[i][1], xyz[i][2]));
    EXPECT_EQ(s.normals[i], Vec3(0, 0, 1));  // normalized on reading
  }
  // The same file missing its last byte is truncated.
  EXPECT_THROW(read_point_set(std::string_view(ply).substr(0, ply.size() - 1), FileFormat::kPly),
               InvalidInput);
}

TEST(PlyIo, IntegerCoordinatesAndAsciiWithLists) {
  std::string ply =
      "ply\r\nformat binary_little_endian 1.0\r\nelement vertex 2\r\nproperty short x\r\n"
      "property ushort y\r\nproperty char z\r\nend_header\r\n";
  put<std::int16_t>(ply, -300);
  put<std::uint16_t>(ply, 60000);
  put<std::int8_t>(ply, -5);
  put<std::int16_t>(ply, 1);
  put<std::uint16_t>(ply, 2);
  put<std::int8_t>(ply, 3);
  const PointSet b = read_point_set(ply, FileFormat::kPly);
  ASSERT_EQ(b.size(), 2u);
  EXPECT_EQ(b.positions[0], Vec3(-300, 60000, -5));
  EXPECT_EQ(b.positions[1], Vec3(1, 2, 3));

  const std::string ascii =
      "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
      "property float z\nproperty list uchar int extra\nelement face 1\n"
      "property list uchar int vertex_indices\nend_header\n"
      "0 0 0 2 7 7\n1 +0.5 -2e-3 0\n4 5 6 1 9\n3 0 1 2\n";
  const PointSet a = read_point_set(ascii, FileFormat::kPly);
  ASSERT_EQ(a.size(), 3u);
  EXPECT_FALSE(a.has_normals());
  EXPECT_EQ(a.positions[1], Vec3(1, 0.5, Scalar(-2e-3f)));
  EXPECT_EQ(a.positions[2], Vec3(4, 5, 6));
}

TEST(PlyIo, RejectsMalformedHeaders) {
  const auto bad = [](const std::string& text) {
    EXPECT_THROW(read_point_set(text, FileFormat::kPly), InvalidInput) << text;
  };
  bad("");
  bad("plx\nformat ascii 1.0\nelement vertex 0\nend_header\n");
  bad("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n");  // no end_header
  bad("ply\nelement vertex 1\nproperty float x\nend_header\n0\n");     // no format
  bad("ply\nformat ebcdic 1.0\nelement vertex 0\nend_header\n");
  bad("ply\nformat ascii 1.0\nelement vertex -3\nend_header\n");
  bad("ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n0\n");
  bad("ply\nformat ascii 1.0\nproperty float x\nelement vertex 1\nend_header\n0\n");
  bad("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n"
      "0 0\n");                                                                           // no z
  bad("ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int i\nend_header\n");  // no
                                                                                          // vertex
  bad("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
      "property float z\nend_header\n0 zero 0\n");  // bad number
  bad("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
      "property float z\nend_header\n0 0 0\n1 1\n");  // truncated ascii
}

TEST(PlyIo, HugeClaimedCountFailsFastWithoutAllocating) {
  for (const char* format : {"binary_little_endian", "ascii"}) {
    std::string ply = std::string("ply\nformat ") + format +
                      " 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\n"
                      "property float z\nend_header\n";
    ply.append(64, '\0');
    const auto start = std::chrono::steady_clock::now();
    EXPECT_THROW(read_point_set(ply, FileFormat::kPly), InvalidInput);
    // Microseconds when the count is checked against the bytes first; a reader that allocated
    // or walked the claimed 10^12 points would throw bad_alloc or take hours. 10 s holds on a
    // loaded machine too.
    EXPECT_LT(std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count(),
              10.0);
  }
  // A face element claiming 2^63 faces after the vertices, and a list claiming 200 items.
  std::string ply =
      "ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
      "property float y\nproperty float z\nelement face 9223372036854775807\n"
      "property list uchar int vertex_indices\nend_header\n";
  for (int i = 0; i < 3; ++i) put<float>(ply, 1.0f);
  EXPECT_THROW(read_point_set(ply, FileFormat::kPly), InvalidInput);
  std::string list =
      "ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
      "property float y\nproperty float z\nelement face 1\n"
      "property list uchar int vertex_indices\nend_header\n";
  for (int i = 0; i < 3; ++i) put<float>(list, 1.0f);
  put<std::uint8_t>(list, 200);
  put<std::int32_t>(list, 0);
  EXPECT_THROW(read_point_set(list, FileFormat::kPly), InvalidInput);
  // An element without properties stores nothing, whatever its count: no loop, no error.
  std::string empty_element =
      "ply\nformat binary_little_endian 1.0\nelement nothing 9223372036854775807\n"
      "element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
  for (int i = 0; i < 3; ++i) put<float>(empty_element, 2.0f);
  EXPECT_EQ(read_point_set(empty_element, FileFormat::kPly).positions.at(0), Vec3(2, 2, 2));
}

TEST(PlyIo, RejectsNonFiniteValues) {
  PointSet s = float_sphere(10);
  std::string ply = encode_ply(s);
  // Overwrite the y of point 4 with NaN in the binary body.
  const std::size_t body = ply.find("end_header\n") + 11;
  const float nan = std::numeric_limits<float>::quiet_NaN();
  std::memcpy(&ply[body + (4 * 6 + 1) * 4], &nan, 4);
  try {
    read_point_set(ply, FileFormat::kPly);
    FAIL() << "NaN accepted";
  } catch (const InvalidInput& e) {
    EXPECT_NE(std::string(e.what()).find("point 4"), std::string::npos) << e.what();
  }
  const std::string ascii =
      "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
      "property float z\nend_header\n0 0 0\n1 inf 1\n";
  EXPECT_THROW(read_point_set(ascii, FileFormat::kPly), InvalidInput);
  const std::string normal =
      "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
      "property float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n"
      "0 0 0 0 nan 1\n";
  EXPECT_THROW(read_point_set(normal, FileFormat::kPly), InvalidInput);
  // The writer refuses NaN too.
  s.positions[3].x() = std::numeric_limits<Scalar>::quiet_NaN();
  EXPECT_THROW(encode_ply(s), InvalidInput);
}

TEST(PlyIo, EveryTruncationFailsCleanly) {
  const PointSet s = float_sphere(40);
  for (const bool binary : {true, false}) {
    const std::string ply = encode_ply(s, {.binary = binary});
    for (std::size_t len = 0; len < ply.size(); ++len) {
      const std::string_view cut = std::string_view(ply).substr(0, len);
      bool threw = false;
      try {
        read_point_set(cut, FileFormat::kPly);
      } catch (const InvalidInput&) {
        threw = true;
      }
      // Ascii files cut inside the last number still parse (as a shorter number).
      if (binary || len < ply.rfind('\n', ply.size() - 2)) {
        ASSERT_TRUE(threw) << "length " << len << (binary ? " binary" : " ascii");
      }
    }
  }
}

TEST(DracoIo, LosslessRoundTripKeepsOrderAndDuplicates) {
  PointSet s = float_sphere(2000);
  // Duplicates must survive: Draco's builder would merge them if asked to.
  s.positions[10] = s.positions[11];
  s.normals[10] = s.normals[11];
  s.positions.push_back(s.positions[0]);
  s.normals.push_back(s.normals[0]);
  const PointSet back = decode_draco(encode_draco(s));
  ASSERT_EQ(back.size(), s.size());
  ASSERT_TRUE(back.has_normals());
  for (std::size_t i = 0; i < s.size(); ++i) {
    ASSERT_EQ(back.positions[i], s.positions[i]) << i;
    ASSERT_LT((back.normals[i] - s.normals[i]).norm(), 1e-6) << i;
  }
  const PointSet no_normals = float_sphere(100, false);
  const PointSet back2 = read_point_set(encode_draco(no_normals), FileFormat::kDraco);
  EXPECT_FALSE(back2.has_normals());
  expect_same(no_normals, back2);
}

TEST(DracoIo, QuantizedRoundTripIsWithinTheQuantizationStep) {
  const PointSet s = float_sphere(3000);
  const Scalar side = bounding_box(s.positions).largest_side();
  for (const int bits : {11, 14, 16}) {
    const std::string bytes = encode_draco(s, {.position_bits = bits, .normal_bits = 10});
    const PointSet back = decode_draco(bytes);
    ASSERT_EQ(back.size(), s.size());
    // Draco quantizes the bounding cube's side into 2^bits - 1 steps: error <= half a step per
    // coordinate.
    const Scalar bound = Scalar(0.5) * side / Scalar((1 << bits) - 1) * std::sqrt(Scalar(3)) * 1.01;
    Scalar worst = 0;
    Scalar worst_normal = 0;
    for (std::size_t i = 0; i < s.size(); ++i) {
      worst = std::max(worst, (back.positions[i] - s.positions[i]).norm());
      worst_normal = std::max(worst_normal, (back.normals[i] - s.normals[i]).norm());
    }
    EXPECT_LE(worst, bound) << bits << " bits";
    EXPECT_GT(worst, 0) << "quantization asked but nothing changed";
    EXPECT_LT(worst_normal, 0.01);
    EXPECT_LT(bytes.size(), encode_draco(s).size());
  }
}

TEST(DracoIo, RejectsCorruptedPayloads) {
  const std::string good = encode_draco(float_sphere(200));
  EXPECT_THROW(decode_draco(""), InvalidInput);
  EXPECT_THROW(decode_draco("DRACO"), InvalidInput);
  std::string magic = good;
  magic[0] = 'X';
  EXPECT_THROW(decode_draco(magic), InvalidInput);
  EXPECT_THROW(decode_draco(std::string_view(good).substr(0, good.size() / 2)), InvalidInput);
  std::mt19937 rng(11);
  std::string garbage(4096, '\0');
  for (char& c : garbage) c = static_cast<char>(rng());
  EXPECT_THROW(decode_draco(garbage), InvalidInput);
  // Every truncation and single-byte corruption either decodes to finite points or throws
  // InvalidInput: never a crash, never NaN.
  const auto check = [](std::string_view bytes) {
    try {
      const PointSet p = decode_draco(bytes);
      for (const Vec3& v : p.positions) ASSERT_TRUE(v.allFinite());
    } catch (const InvalidInput&) {
    }
  };
  for (std::size_t len = 0; len < good.size(); len += 7)
    check(std::string_view(good).substr(0, len));
  for (int trial = 0; trial < 300; ++trial) {
    std::string bad = good;
    bad[rng() % bad.size()] = static_cast<char>(rng());
    check(bad);
  }
}

TEST(TextIo, ObjOffXyzRead) {
  const PointSet obj = read_point_set(
      "# comment\nv 1 2 3\nvt 0.5 0.5\nvn 0 0 2\nv -1 -2.5 3e2 1.0\nvn 1 0 0\nf 1 2 1\n",
      FileFormat::kObj);
  ASSERT_EQ(obj.size(), 2u);
  ASSERT_TRUE(obj.has_normals());
  EXPECT_EQ(obj.positions[1], Vec3(-1, -2.5, 300));
  EXPECT_EQ(obj.normals[0], Vec3(0, 0, 1));
  // Normals that do not match the vertex count are not per-vertex normals.
  EXPECT_FALSE(read_point_set("v 0 0 0\nv 1 1 1\nvn 0 0 1\n", FileFormat::kObj).has_normals());

  const PointSet off =
      read_point_set("OFF\n# cube corner\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", FileFormat::kOff);
  ASSERT_EQ(off.size(), 3u);
  EXPECT_EQ(off.positions[2], Vec3(0, 1, 0));
  const PointSet noff = read_point_set("NOFF 2 0 0\n0 0 0 0 0 1\n1 1 1 0 3 0\n", FileFormat::kOff);
  ASSERT_TRUE(noff.has_normals());
  EXPECT_EQ(noff.normals[1], Vec3(0, 1, 0));
  const PointSet coff =
      read_point_set("COFF\n2 0 0\n0 0 0 255 0 0 255\n1 2 3 0 255 0 255\n", FileFormat::kOff);
  EXPECT_EQ(coff.positions[1], Vec3(1, 2, 3));

  const PointSet xyz3 = read_point_set("0 0 0\n1 2 3\n\n4 5 6\n", FileFormat::kXyz);
  ASSERT_EQ(xyz3.size(), 3u);
  EXPECT_FALSE(xyz3.has_normals());
  const PointSet xyz6 = read_point_set("0 0 0 0 0 1\r\n1 2 3 1 0 0\r\n", FileFormat::kXyz);
  ASSERT_TRUE(xyz6.has_normals());
  EXPECT_EQ(xyz6.positions[1], Vec3(1, 2, 3));
}

TEST(TextIo, RejectsMalformedText) {
  for (const FileFormat f : {FileFormat::kPly, FileFormat::kObj, FileFormat::kOff, FileFormat::kXyz,
                             FileFormat::kDraco}) {
    EXPECT_THROW(read_point_set("", f), InvalidInput) << int(f);
  }
  EXPECT_THROW(read_point_set("0 0 0 1\n", FileFormat::kXyz), InvalidInput);
  EXPECT_THROW(read_point_set("0 0 0\n0 0 0 0 0 1\n", FileFormat::kXyz), InvalidInput);
  EXPECT_THROW(read_point_set("0 0 nan\n", FileFormat::kXyz), InvalidInput);
  EXPECT_THROW(read_point_set("0 0 x\n", FileFormat::kXyz), InvalidInput);
  EXPECT_THROW(read_point_set("v 0 0\n", FileFormat::kObj), InvalidInput);
  EXPECT_THROW(read_point_set("v 0 0 inf\n", FileFormat::kObj), InvalidInput);
  EXPECT_THROW(read_point_set("f 1 2 3\n", FileFormat::kObj), InvalidInput);
  EXPECT_THROW(read_point_set("PFF\n1 0 0\n0 0 0\n", FileFormat::kOff), InvalidInput);
  EXPECT_THROW(read_point_set("OFF\n2 0 0\n0 0 0\n", FileFormat::kOff), InvalidInput);
  EXPECT_THROW(read_point_set("OFF\n1000000000000 0 0\n0 0 0\n", FileFormat::kOff), InvalidInput);
  EXPECT_THROW(read_point_set("OFF\n1 0 0\n0 0\n", FileFormat::kOff), InvalidInput);
}

TEST(FileIo, WriteAndReadByExtension) {
  const PointSet s = float_sphere(256);
  for (const std::string ext : {".ply", ".DRC"}) {
    const std::string path = temp_path("roundtrip" + ext);
    write_point_set(path, s);
    expect_same(s, read_point_set(path));
    std::filesystem::remove(path);
  }
  EXPECT_EQ(format_from_path("a/b/C.PlY"), FileFormat::kPly);
  EXPECT_EQ(format_from_path("x.off"), FileFormat::kOff);
  EXPECT_EQ(format_from_path("x.xyz"), FileFormat::kXyz);
  EXPECT_EQ(format_from_path("x.obj"), FileFormat::kObj);
  EXPECT_THROW(format_from_path("x.stl"), InvalidInput);
  EXPECT_THROW(format_from_path("noextension"), InvalidInput);
  EXPECT_THROW(write_point_set(temp_path("x.xyz"), s), InvalidInput);
  EXPECT_THROW(read_point_set(temp_path("does-not-exist.ply")), IoError);
  EXPECT_THROW(write_ply("/nonexistent-dir/x.ply", s), IoError);
}

TEST(SharedData, ReadsTheBunny) {
  MPS_SHARED_DATA_FILE_OR_SKIP(path, "bunny.ply");
  const PointSet bunny = read_point_set(path);
  EXPECT_EQ(bunny.size(), 35947u);
  EXPECT_FALSE(bunny.has_normals());
  const BoundingBox box = bounding_box(bunny.positions);
  // The zipper bunny is about 0.15 units across.
  EXPECT_GT(box.largest_side(), 0.1);
  EXPECT_LT(box.largest_side(), 0.3);
  // And it survives a Draco round trip exactly.
  expect_same(bunny, decode_draco(encode_draco(bunny)));
}

TEST(SharedData, ReadsTheArmadilloNormals) {
  MPS_SHARED_DATA_FILE_OR_SKIP(path, "armadillo-38k.ply");
  const PointSet a = read_point_set(path);
  EXPECT_EQ(a.size(), 38294u);
  ASSERT_TRUE(a.has_normals());
  for (const Vec3& n : a.normals) ASSERT_NEAR(n.norm(), 1, 1e-9);
}

}  // namespace
}  // namespace mps

namespace mps {
namespace {

std::string read_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

// Found by fuzz/: a 130-byte Draco payload whose header claims billions of points made Draco
// allocate (and zero) gigabytes before reading a value. The header check refuses it first.
TEST(DracoHeader, RefusesACountThePayloadCannotHold) {
  PointSet three;
  three.positions = {Vec3(0, 0, 0), Vec3(1, 0, 0), Vec3(0, 1, 0)};
  std::string bytes = encode_draco(three);
  ASSERT_NO_THROW(check_draco_header(bytes));
  // Sequential point cloud: the int32 point count follows the 11-byte header.
  bytes[11] = '\xff';
  bytes[12] = '\xff';
  bytes[13] = '\xff';
  bytes[14] = '\x7f';
  try {
    decode_draco(bytes);
    FAIL() << "a claim of 2^31 points in " << bytes.size() << " bytes was decoded";
  } catch (const InvalidInput& e) {
    EXPECT_NE(std::string(e.what()).find("claims 2147483647 points"), std::string::npos)
        << e.what();
  }
  EXPECT_THROW(check_draco_header("DRACO"), InvalidInput);
  EXPECT_THROW(check_draco_header("NOTDRACO-------"), InvalidInput);
}

// Interop: meshes written by Debian's draco_encoder (Edgebreaker by default, sequential at -cl 0)
// pass the header check with their real counts and decode to their vertices.
TEST(DracoHeader, AcceptsMeshesFromDracoEncoder) {
  if (std::system("command -v draco_encoder > /dev/null 2>&1") != 0) {
    GTEST_SKIP() << "draco_encoder not installed";
  }
  const std::string dir = ::testing::TempDir();
  {
    std::ofstream ply(dir + "/grid.ply");
    const int n = 12;
    ply << "ply\nformat ascii 1.0\nelement vertex " << n * n
        << "\nproperty float x\nproperty float y\nproperty float z\nelement face "
        << 2 * (n - 1) * (n - 1) << "\nproperty list uchar int vertex_indices\nend_header\n";
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) ply << i << " " << j << " " << (i * j) % 5 << "\n";
    for (int i = 0; i + 1 < n; ++i)
      for (int j = 0; j + 1 < n; ++j) {
        const int a = i * n + j;
        ply << "3 " << a << " " << a + 1 << " " << a + n << "\n";
        ply << "3 " << a + 1 << " " << a + n + 1 << " " << a + n << "\n";
      }
  }
  for (const std::string level : {"7", "0"}) {
    const std::string drc = dir + "/grid_" + level + ".drc";
    const std::string command = "draco_encoder -i " + dir + "/grid.ply -o " + drc + " -cl " +
                                level + " -qp 0 > /dev/null 2>&1";
    ASSERT_EQ(std::system(command.c_str()), 0) << command;
    const std::string bytes = read_bytes(drc);
    ASSERT_NO_THROW(check_draco_header(bytes)) << level;
    EXPECT_EQ(decode_draco(bytes).size(), 144u) << level;
  }
}

}  // namespace
}  // namespace mps
