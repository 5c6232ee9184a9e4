// Attributes through the server (issue 26): a PLY upload keeps them, GetInfo lists them, the
// store's records keep them, and records written before attributes existed still load.

#include <gtest/gtest.h>

#include <cstdio>
#include <memory>
#include <string>

#include "logic.h"
#include "mps/editing.h"
#include "mps/error.h"
#include "mps/io.h"
#include "mps/wire/codec.h"
#include "registry.h"
#include "shapes.h"
#include "store.h"
#include "store_records.h"

namespace mps::server {
namespace {

PointSet coloured_model() {
  PointSet s = test::bumpy_sphere(3000, 0.05, 6);
  test::add_test_attributes(s);
  return s;
}

const AnalysisResult& analysed() {
  static const AnalysisResult result = [] {
    AnalysisOptions options;
    options.levels = 3;
    return analyze(coloured_model(), options);
  }();
  return result;
}

TEST(AttributeUpload, PlyUploadKeepsAttributesAndInfoListsThem) {
  const PointSet input = coloured_model();
  const PointSet uploaded = decode_upload(encode_ply(input), v1::PAYLOAD_FORMAT_PLY, Limits{});
  ASSERT_EQ(uploaded.attributes.size(), 2u);
  EXPECT_EQ(uploaded.attributes[0].values, input.attributes[0].values);
  EntryView view;
  view.id = "h";
  view.input = std::make_shared<const PointSet>(uploaded);
  v1::HierarchyInfo info;
  fill_info(view, &info);
  ASSERT_EQ(info.attributes_size(), 2);
  EXPECT_EQ(info.attributes(0).name(), "color");
  EXPECT_EQ(info.attributes(0).type(), "uint8");
  EXPECT_EQ(info.attributes(0).components(), 3u);
  EXPECT_EQ(info.attributes(1).name(), "intensity");
  EXPECT_EQ(info.attributes(1).type(), "float32");
  // A hostile attribute is refused with the reader's message (INVALID_ARGUMENT upstream).
  const std::string nan_ply =
      "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
      "property float z\nproperty float intensity\nend_header\n0 0 0 nan\n";
  EXPECT_THROW(decode_upload(nan_ply, v1::PAYLOAD_FORMAT_PLY, Limits{}), InvalidInput);
  // The memory budget's estimates count the attributes (and nothing more without them).
  PointSet bare = uploaded;
  bare.attributes.clear();
  const std::size_t values = 4 * uploaded.size() * sizeof(double);  // RGB + intensity
  EXPECT_EQ(estimated_model_bytes(uploaded), estimated_model_bytes(bare) + 4 * values);
  EXPECT_EQ(estimated_analysis_bytes(uploaded), estimated_analysis_bytes(bare) + 4 * values);
}

TEST(AttributeStore, InputRecordsKeepAttributesAndOldOnesStayBare) {
  const PointSet input = coloured_model();
  const PointSet back = decode_input(encode_input(input));
  ASSERT_EQ(back.attributes.size(), 2u);
  EXPECT_EQ(back.attributes[0].values, input.attributes[0].values);
  EXPECT_EQ(back.attributes[1].values, input.attributes[1].values);
  PointSet bare = input;
  bare.attributes.clear();
  // Without attributes, the record is the bytes every input record had before issue 26.
  const std::string record = encode_input(bare);
  EXPECT_EQ(record, wire::encode_points(bare, {.precision = wire::Precision::kFloat64}));
  EXPECT_TRUE(decode_input(record).attributes.empty());
}

// An input of several chunks (kInputChunkPoints each) keeps its attributes in every chunk, and
// reads back whole, bit for bit.
TEST(AttributeStore, AnInputOfSeveralChunksKeepsItsAttributes) {
  PointSet input = test::sphere(kInputChunkPoints * 2 + 1000);
  test::add_test_attributes(input);
  const std::string path = ::testing::TempDir() + "/attribute-chunks.db";
  std::remove(path.c_str());
  const std::unique_ptr<Store> store = open_store("sqlite:" + path);
  const StoredEntry entry("h1", "coloured", 1, 0, "");
  store->put_input(entry, input, {});
  std::size_t chunks = 0;
  store->read_input("h1", [&](const PointSet& chunk) {
    ++chunks;
    ASSERT_EQ(chunk.attributes.size(), 2u);
    EXPECT_EQ(chunk.attributes[0].point_count(), chunk.size());
  });
  EXPECT_EQ(chunks, 3u);
  const PointSet back = store->load_input("h1");
  ASSERT_EQ(back.attributes.size(), 2u);
  EXPECT_EQ(back.attributes[0].values, input.attributes[0].values);
  EXPECT_EQ(back.attributes[1].values, input.attributes[1].values);
  EXPECT_EQ(back.positions, input.positions);
}

TEST(AttributeStore, HierarchyRecordsKeepAttributesBitForBit) {
  const Hierarchy& hierarchy = analysed().hierarchy;
  SynthesisOptions synthesis;
  const std::shared_ptr<const Hierarchy> back =
      decode_hierarchy(encode_hierarchy(hierarchy, {}), &synthesis);
  EXPECT_EQ(back->base.attributes[0].values, hierarchy.base.attributes[0].values);
  for (int l = 1; l < hierarchy.level_count(); ++l) {
    EXPECT_EQ(back->details[std::size_t(l)].attribute_residuals,
              hierarchy.details[std::size_t(l)].attribute_residuals);
  }
  const PointSet input = coloured_model();
  EXPECT_EQ(synthesize(*back).back().attributes[0].values, input.attributes[0].values);
}

TEST(AttributeStore, HierarchiesStoredBeforeAttributesStillLoad) {
  Hierarchy bare = analysed().hierarchy;
  bare.base.attributes.clear();
  for (DetailLevel& d : bare.details) d.attribute_residuals.clear();
  const std::string old_record = encode_hierarchy(bare, {});
  // The attributed record is the old layout with the attributes appended: the old layout is
  // what records written before issue 26 hold.
  const std::string record = encode_hierarchy(analysed().hierarchy, {});
  ASSERT_GT(record.size(), old_record.size());
  EXPECT_EQ(record.substr(0, old_record.size()), old_record);
  SynthesisOptions synthesis;
  const std::shared_ptr<const Hierarchy> loaded = decode_hierarchy(old_record, &synthesis);
  EXPECT_FALSE(loaded->base.has_attributes());
  const std::vector<PointSet> levels = synthesize(*loaded);
  EXPECT_FALSE(levels.back().has_attributes());
  EXPECT_EQ(levels.back().positions, synthesize(analysed().hierarchy).back().positions);
  // A damaged attribute tail is a store error, not a crash or a wrong colour.
  EXPECT_THROW(decode_hierarchy(record.substr(0, record.size() - 3), &synthesis), StoreError);
}

TEST(AttributeStore, VersionStatesKeepTheAnchorLevelsAttributes) {
  const auto hierarchy = std::make_shared<const Hierarchy>(analysed().hierarchy);
  const Model m(hierarchy);
  PointSet moved = m.level(1);
  Affine3x4 motion = identity_affine();
  motion.col(3) = Vec3(0.5, 0, 0);
  transform_points(moved, motion);
  const Model d = m.deformed(1, moved);
  const Model back = decode_version_state(encode_version_state(d), hierarchy, {});
  for (int l = 0; l < back.level_count(); ++l) {
    EXPECT_EQ(back.level(l).attributes[0].values, d.level(l).attributes[0].values) << l;
  }
}

// Issue 26: a version whose band factors scale attributes says so after its attributes; one
// that does not is the record of before, byte for byte.
TEST(AttributeStore, VersionStatesKeepWhetherTheirFactorsScaleAttributes) {
  const auto hierarchy = std::make_shared<const Hierarchy>(analysed().hierarchy);
  const Model m(hierarchy);
  const Model plain = m.with_band_scaling({1, 3}, false);
  const Model scaled = m.with_band_scaling({1, 3}, true);
  const std::string plain_record = encode_version_state(plain);
  const std::string scaled_record = encode_version_state(scaled);
  EXPECT_EQ(scaled_record.substr(0, plain_record.size()), plain_record);
  EXPECT_EQ(scaled_record.size(), plain_record.size() + 8);
  SynthesisOptions known;
  known.scale_attributes = true;  // what another version of the hierarchy may hand over
  const Model back = decode_version_state(plain_record, hierarchy, known);
  EXPECT_FALSE(back.synthesis_options().scale_attributes);
  const Model scaled_back = decode_version_state(scaled_record, hierarchy, {});
  EXPECT_TRUE(scaled_back.synthesis_options().scale_attributes);
  const int finest = m.level_count() - 1;
  EXPECT_EQ(scaled_back.level(finest).attributes[0].values,
            scaled.level(finest).attributes[0].values);
  EXPECT_THROW(decode_version_state(scaled_record + "x", hierarchy, {}), StoreError);
}

}  // namespace
}  // namespace mps::server
