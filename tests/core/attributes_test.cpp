// Per-point attributes (issue 26) through PLY and Draco: round trips bit for bit, hostile inputs,
// and the shared coloured scans.

#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <string>

#include "mps/attributes.h"
#include "mps/error.h"
#include "mps/io.h"
#include "shapes.h"
#include "shared_data.h"

namespace mps {
namespace {

PointSet coloured_sphere(std::size_t n) {
  PointSet s = test::sphere(n, 2, Vec3(0.5, 0, -1));
  for (Vec3& p : s.positions) p = p.cast<float>().cast<Scalar>();
  for (Vec3& v : s.normals) v = v.cast<float>().cast<Scalar>();
  test::add_test_attributes(s);
  return s;
}

void expect_same_attributes(const PointAttributes& a, const PointAttributes& b) {
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t k = 0; k < a.size(); ++k) {
    EXPECT_EQ(a[k].name, b[k].name);
    EXPECT_EQ(a[k].type, b[k].type);
    EXPECT_EQ(a[k].components, b[k].components);
    EXPECT_EQ(a[k].values, b[k].values) << a[k].name;
  }
}

std::string ply_header(const std::string& vertex_properties, int count) {
  return "ply\nformat ascii 1.0\nelement vertex " + std::to_string(count) +
         "\nproperty float x\nproperty float y\nproperty float z\n" + vertex_properties +
         "end_header\n";
}

TEST(Attributes, PlyRoundTripsEveryTypeBitForBit) {
  PointSet s = coloured_sphere(300);
  PointAttribute alpha_class{"class", AttributeType::kUint16, 1, {}};
  PointAttribute offset{"offset", AttributeType::kInt8, 1, {}};
  PointAttribute precise{"precise", AttributeType::kFloat64, 1, {}};
  for (std::size_t i = 0; i < s.size(); ++i) {
    alpha_class.values.push_back(double(i * 211 % 65536));
    offset.values.push_back(double(int(i % 256) - 128));
    precise.values.push_back(std::sqrt(double(i)) / 3);
  }
  s.attributes.push_back(alpha_class);
  s.attributes.push_back(offset);
  s.attributes.push_back(precise);
  for (const bool binary : {true, false}) {
    const PointSet back = read_point_set(encode_ply(s, {.binary = binary}), FileFormat::kPly);
    ASSERT_EQ(back.size(), s.size());
    expect_same_attributes(back.attributes, s.attributes);
  }
}

TEST(Attributes, PlyReadsRgbaFloatColourAndIntensity) {
  const std::string ply =
      ply_header("property float red\nproperty float green\nproperty float blue\n"
                 "property float alpha\nproperty float intensity\nproperty uchar scalar-class\n",
                 2) +
      "0 0 0 0.5 0.25 1 1 7.5 3\n1 2 3 0 0.125 0 0.5 -1 4\n";
  const PointSet s = read_point_set(ply, FileFormat::kPly);
  ASSERT_EQ(s.attributes.size(), 3u);
  const PointAttribute* colour = find_attribute(s.attributes, "color");
  ASSERT_NE(colour, nullptr);
  EXPECT_EQ(describe_attribute(*colour), "color float32x4");
  EXPECT_EQ(colour->values, (std::vector<double>{0.5, 0.25, 1, 1, 0, 0.125, 0, 0.5}));
  EXPECT_EQ(describe_attribute(s.attributes[1]), "intensity float32");
  EXPECT_EQ(s.attributes[1].values, (std::vector<double>{7.5, -1}));
  // A name PLY allows but a channel does not is made one.
  EXPECT_EQ(describe_attribute(s.attributes[2]), "scalar_class uint8");
}

TEST(Attributes, PartialColourStaysScalars) {
  // red alone (no green, blue): a scalar channel, as any other property; no colour is made up.
  const std::string ply = ply_header("property uchar red\n", 1) + "0 0 0 200\n";
  const PointSet s = read_point_set(ply, FileFormat::kPly);
  ASSERT_EQ(s.attributes.size(), 1u);
  EXPECT_EQ(s.attributes[0].name, "red");
  EXPECT_EQ(find_attribute(s.attributes, "color"), nullptr);
}

TEST(Attributes, HostilePlyAttributesAreInvalidInput) {
  const auto rejects = [](const std::string& ply, const std::string& needle) {
    try {
      read_point_set(ply, FileFormat::kPly);
      ADD_FAILURE() << "accepted: " << ply;
    } catch (const InvalidInput& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  const std::string rgb = "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  rejects(ply_header("property list uchar uchar red\nproperty uchar green\nproperty uchar blue\n",
                     1) +
              "0 0 0 1 5 6 7\n",
          "is a list");
  rejects(ply_header("property float intensity\n", 2) + "0 0 0 nan\n1 1 1 2\n", "not finite");
  rejects(ply_header(rgb, 1) + "0 0 0 1 300 2\n", "not a uint8 value");
  rejects(ply_header("property float red\nproperty float green\nproperty float blue\n", 1) +
              "0 0 0 0.5 1.5 0\n",
          "within 0..1");
}

TEST(Attributes, HostileChannelsAreInvalidInput) {
  PointSet s = coloured_sphere(50);
  PointSet bad = s;
  bad.attributes[0].values.pop_back();  // a count mismatch
  EXPECT_THROW(validate_point_set(bad, 1), InvalidInput);
  EXPECT_THROW(encode_ply(bad), InvalidInput);
  EXPECT_THROW(encode_draco(bad), InvalidInput);
  bad = s;
  bad.attributes[1].values[7] = std::numeric_limits<double>::quiet_NaN();
  EXPECT_THROW(validate_point_set(bad, 1), InvalidInput);
  bad = s;
  bad.attributes[1].name = "color";  // a second colour, and with one component
  EXPECT_THROW(validate_point_set(bad, 1), InvalidInput);
  bad = s;
  bad.attributes[1].name = "no spaces";
  EXPECT_THROW(validate_point_set(bad, 1), InvalidInput);
  EXPECT_NO_THROW(validate_point_set(s, 1));
}

TEST(Attributes, DracoCarriesColourAndGenericLosslessly) {
  const PointSet s = coloured_sphere(400);
  const PointSet back = decode_draco(encode_draco(s));
  ASSERT_EQ(back.size(), s.size());
  EXPECT_EQ(back.positions, s.positions);
  ASSERT_EQ(back.attributes.size(), 2u);
  EXPECT_EQ(back.attributes[0].name, "color");
  EXPECT_EQ(back.attributes[0].type, AttributeType::kUint8);
  EXPECT_EQ(back.attributes[0].values, s.attributes[0].values);
  // Draco payloads carry no names here: GENERIC channels come back numbered.
  EXPECT_EQ(back.attributes[1].name, "generic0");
  EXPECT_EQ(back.attributes[1].type, AttributeType::kFloat32);
  EXPECT_EQ(back.attributes[1].values, s.attributes[1].values);
  // Quantized positions leave 8-bit colour exact.
  const PointSet q = decode_draco(encode_draco(s, {.position_bits = 11, .attribute_bits = 8}));
  EXPECT_EQ(q.attributes[0].values, s.attributes[0].values);
  EXPECT_NEAR(q.attributes[1].values[3], s.attributes[1].values[3], 0.02);
}

TEST(Attributes, WithoutAttributesNothingChanges) {
  PointSet s = coloured_sphere(100);
  s.attributes.clear();
  const std::string ply = encode_ply(s);
  EXPECT_EQ(ply.find("red"), std::string::npos);
  EXPECT_TRUE(read_point_set(ply, FileFormat::kPly).attributes.empty());
  EXPECT_TRUE(decode_draco(encode_draco(s)).attributes.empty());
}

TEST(Attributes, SharedColouredScansRoundTrip) {
  for (const char* name : {"office1-rgb.ply", "milk-cartoon-rgb.ply"}) {
    MPS_SHARED_DATA_FILE_OR_SKIP(path, name);
    const PointSet s = read_point_set(path);
    ASSERT_EQ(s.attributes.size(), 1u) << name;
    EXPECT_EQ(describe_attribute(s.attributes[0]), "color uint8x3");
    expect_same_attributes(read_point_set(encode_ply(s), FileFormat::kPly).attributes,
                           s.attributes);
    expect_same_attributes(decode_draco(encode_draco(s)).attributes, s.attributes);
  }
}

}  // namespace
}  // namespace mps
