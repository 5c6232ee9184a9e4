// Uploads stored as they arrive, for the PLY payloads that were decoded whole before (issue 29):
// binary PLY with attribute properties and ascii PLY. Each payload goes to two in-process
// servers: one with a SQLite store, which streams it (ply_stream.h), and one without, which
// reads it whole with core's read_point_set as before. What the first stores must be what the
// second holds (points, normals, attribute channels, bit for bit), with the same List summary;
// every bad payload must earn the same status and message from both, and leave nothing stored.
// Last, a server process at a 64 MiB budget stores attribute PLY uploads of 0.25M and 2M points
// (binary) and 0.5M (ascii), its peak RSS within a few MiB for each: one chunk at a time.

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <bit>
#include <charconv>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "calls.h"
#include "fault_points.h"
#include "harness.h"
#include "mps/attributes.h"
#include "mps/io.h"
#include "ply_stream.h"
#include "shapes.h"
#include "store.h"
#include "upload_server.h"
#include "upload_stream.h"

namespace mps::server {
namespace {

// --- payloads --------------------------------------------------------------------------------

// A PLY written by hand: a header and a body of values of the header's types.
class PlyWriter {
 public:
  explicit PlyWriter(std::string format) : format_(std::move(format)) {}
  PlyWriter& element(const std::string& name, std::size_t count) {
    header_ += "element " + name + " " + std::to_string(count) + "\n";
    return *this;
  }
  PlyWriter& property(const std::string& type, const std::string& name) {
    header_ += "property " + type + " " + name + "\n";
    return *this;
  }
  PlyWriter& list(const std::string& count, const std::string& item, const std::string& name) {
    header_ += "property list " + count + " " + item + " " + name + "\n";
    return *this;
  }
  // A value in the body: ascii as `text` (or the shortest form of v), binary in `type`.
  template <class T>
  PlyWriter& put(T v, const std::string& text = "") {
    if (format_ == "ascii") {
      body_ += text.empty() ? std::to_string(v) : text;
      body_ += ' ';
      return *this;
    }
    char raw[sizeof v];
    std::memcpy(raw, &v, sizeof v);
    if (format_ == "binary_big_endian") std::reverse(raw, raw + sizeof v);
    body_.append(raw, sizeof v);
    return *this;
  }
  PlyWriter& line() {
    if (format_ == "ascii") body_ += "\n";
    return *this;
  }
  std::string bytes() const {
    return "ply\nformat " + format_ + " 1.0\ncomment streamed_upload_test\n" + header_ +
           "end_header\n" + body_;
  }

 private:
  std::string format_;
  std::string header_;
  std::string body_;
};

// `n` points with normals, uchar RGBA colour, a float intensity, an int16 `class`, a property
// named "color" and one named "my-label" (attribute names core's reader rewrites), a repeated
// `intensity` (the first wins), with a list element before the vertices and faces after them.
std::string exotic_ply(const std::string& format, std::size_t n) {
  const PointSet sphere = test::sphere(n);
  PlyWriter w(format);
  w.element("meta", 2).list("uchar", "int", "idx");
  w.element("vertex", n).property("float", "x").property("uchar", "red").property("float", "y");
  w.property("float", "z").property("uchar", "green").property("uchar", "blue");
  w.property("uchar", "alpha").property("double", "nx").property("double", "ny");
  w.property("double", "nz").property("float", "intensity").property("short", "class");
  w.property("float", "color").property("ushort", "my-label").property("double", "intensity");
  w.element("face", 2).list("uchar", "int", "vertex_indices");
  for (int m = 0; m < 2; ++m) {
    w.put(std::uint8_t(3 * m), std::to_string(3 * m));
    for (int i = 0; i < 3 * m; ++i) w.put(std::int32_t(i));
    w.line();
  }
  for (std::size_t i = 0; i < n; ++i) {
    const Vec3 p = sphere.positions[i];
    const Vec3 q = sphere.normals[i] * 3;  // normalized on the way in
    const auto f = [](double v) { return float(v); };
    // `sign` "+" writes a leading plus (core's reader takes it).
    const auto text = [](float v, const char* sign = "") {
      char buf[32];
      std::string out = sign;
      out.append(buf, std::to_chars(buf, buf + 32, v).ptr);
      return out;
    };
    w.put(f(p.x()), text(f(p.x()))).put(std::uint8_t(i % 256), std::to_string(i % 256));
    w.put(f(p.y()), text(f(p.y()), "+")).put(f(p.z()), text(f(p.z())));
    w.put(std::uint8_t(i * 7 % 256), std::to_string(i * 7 % 256));
    w.put(std::uint8_t(200), "200").put(std::uint8_t(i % 2 ? 255 : 0), i % 2 ? "255" : "0");
    w.put(q.x()).put(q.y()).put(q.z());
    w.put(f(p.norm() / 3), text(f(p.norm() / 3))).put(std::int16_t(int(i % 700) - 350));
    w.put(f(0.25f), "0.25").put(std::uint16_t(i % 60000)).put(double(i) / 4);
    w.line();
  }
  for (int m = 0; m < 2; ++m) {
    w.put(std::uint8_t(3), "3").put(std::int32_t(0)).put(std::int32_t(1)).put(std::int32_t(2));
    w.line();
  }
  return w.bytes();
}

// A vertex of x y z only, with float colour of mixed types (red and green float, blue double:
// the colour channel is float64) and a char alpha (not of their kind: a channel of its own).
std::string float_colour_ply(const std::string& format, std::size_t n) {
  PlyWriter w(format);
  w.element("vertex", n).property("float", "x").property("float", "y").property("float", "z");
  w.property("float", "red").property("float", "green").property("double", "blue");
  w.property("char", "alpha");
  for (std::size_t i = 0; i < n; ++i) {
    const double t = double(i) / double(n);
    w.put(float(std::cos(7 * t))).put(float(std::sin(7 * t))).put(float(t));
    w.put(float(t)).put(float(1 - t)).put(t / 2).put(std::int8_t(int(i % 200) - 100));
    w.line();
  }
  return w.bytes();
}

// What encode_ply writes of a sphere with the test attributes (colour uchar RGB, intensity).
std::string written_ply(std::size_t n, PlyWriteOptions options) {
  PointSet points = test::sphere(n);
  test::add_test_attributes(points);
  return encode_ply(points, options);
}

// --- two servers ---------------------------------------------------------------------------------

class StreamedPly : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = test::scratch_dir("streamed-ply");
    store_ = open_store("sqlite:" + (dir_ / "mps.db").string());
    Limits limits;
    limits.upload_idle_timeout = 60s;
    limits.upload_min_rate = 0;
    limits.upload_chunk_points = 700;  // several chunks of the payloads below
    streaming_ = std::make_unique<Uploads>(limits, store_.get());
    whole_ = std::make_unique<Uploads>(limits);
  }
  void TearDown() override {
    streaming_.reset();
    store_.reset();
    std::filesystem::remove_all(dir_);
  }

  // Sends `ply` to both servers in messages of `message` bytes; expects both to store it, and
  // the streaming one to store what the other holds.
  void expect_same_input(const std::string& ply, std::size_t message) {
    bool complete = false;
    ASSERT_TRUE(read_ply_layout(ply, &complete)) << "not streamed: the case would test nothing";
    std::string streamed_id, whole_id;
    const std::uint64_t chunks = store_->input_chunk_rows();
    const grpc::Status s =
        streaming_->send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, &streamed_id, nullptr, message);
    ASSERT_TRUE(s.ok()) << s.error_message();
    ASSERT_TRUE(whole_->send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, &whole_id).ok());
    const PointSet expected = read_point_set(std::string_view(ply), FileFormat::kPly);
    // Stored in chunks of 700 as it arrived (read whole, it would be one chunk of 65,536).
    EXPECT_EQ(store_->input_chunk_rows() - chunks, (expected.size() + 699) / 700);
    // The summary List shows before the input is read (the commit's), as the whole path's.
    EXPECT_EQ(listed_summary(*streaming_), listed_summary(*whole_));
    const PointSet stored = store_->load_input(streamed_id);
    EXPECT_TRUE(stored.positions == expected.positions);
    EXPECT_TRUE(stored.normals == expected.normals);
    ASSERT_EQ(stored.attributes.size(), expected.attributes.size());
    for (std::size_t k = 0; k < expected.attributes.size(); ++k) {
      const PointAttribute& a = stored.attributes[k];
      const PointAttribute& b = expected.attributes[k];
      EXPECT_EQ(describe_attribute(a), describe_attribute(b));
      EXPECT_TRUE(a.values == b.values) << a.name;
    }
    streaming_->registry().remove(streamed_id);
    whole_->registry().remove(whole_id);
  }

  // The one hierarchy of alice as List shows it, less what differs by server (id, bytes).
  static std::string listed_summary(Uploads& server) {
    grpc::ClientContext context;
    Uploads::prepare(context, kAlice);
    v1::ListResponse response;
    EXPECT_TRUE(server.stub().List(&context, v1::ListRequest(), &response).ok());
    if (response.hierarchies_size() != 1)
      return "hierarchies: " + std::to_string(response.hierarchies_size());
    v1::HierarchyInfo info = response.hierarchies(0);
    info.clear_id();
    info.clear_held_bytes();
    info.clear_stored_bytes();
    return info.DebugString();
  }

  // Both servers refuse `ply` with the same code and message, and nothing stays stored.
  void expect_same_refusal(const std::string& ply, const std::string& says) {
    SCOPED_TRACE(says);
    bool complete = false;
    ASSERT_TRUE(read_ply_layout(ply, &complete)) << "not streamed: the case would test nothing";
    const std::uint64_t chunks = store_->input_chunk_rows();
    const fault::Armed counted("upload.streamed=pause(0)");
    const grpc::Status streamed =
        streaming_->send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, nullptr, nullptr, 333);
    EXPECT_EQ(fault::hits("upload.streamed"), 1u) << "read whole: the case would test nothing";
    const grpc::Status whole = whole_->send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice);
    EXPECT_EQ(whole.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << whole.error_message();
    EXPECT_NE(whole.error_message().find(says), std::string::npos) << whole.error_message();
    EXPECT_EQ(streamed.error_code(), whole.error_code());
    EXPECT_EQ(streamed.error_message(), whole.error_message());
    EXPECT_EQ(streaming_->listed(), 0);
    EXPECT_EQ(store_->input_chunk_rows(), chunks);
    EXPECT_TRUE(store_->list().empty());
  }

  std::filesystem::path dir_;
  std::unique_ptr<Store> store_;
  std::unique_ptr<Uploads> streaming_;
  std::unique_ptr<Uploads> whole_;
};

// Every kind of vertex core's reader keeps attributes of, binary of either endianness and ascii,
// cut into messages of 1 byte, of 7 bytes (values cut in two), and of 64 KiB.
TEST_F(StreamedPly, StoresWhatCoresReaderReadsForEveryKindOfVertex) {
  for (const std::string format : {"binary_little_endian", "binary_big_endian", "ascii"}) {
    SCOPED_TRACE(format);
    expect_same_input(exotic_ply(format, 1500), 7);
    expect_same_input(exotic_ply(format, 120), 1);
    expect_same_input(float_colour_ply(format, 2000), 65536);
  }
  expect_same_input(written_ply(3000, {.binary = false}), 4093);
  expect_same_input(written_ply(3000, {.binary = true, .double_precision = true}), 4093);
  // Ascii of positions alone, with tabs and CRLF line ends (core's whitespace).
  std::string tabs = encode_ply(test::sphere(900), {.binary = false});
  for (std::size_t at = tabs.find("end_header\n") + 11; at < tabs.size(); ++at) {
    if (tabs[at] == ' ') tabs[at] = '\t';
    if (tabs[at] == '\n') tabs.insert(at++, "\r");
  }
  expect_same_input(tabs, 100);
}

// A PLY body with one value replaced: vertex `at`'s property `index` of exotic_ply's vertex
// layout, written as `text` (ascii) .
std::string ascii_with(std::size_t n, std::size_t at, std::size_t index, const std::string& text) {
  std::string ply = exotic_ply("ascii", n);
  std::size_t line = ply.find("end_header\n") + 11;
  for (std::size_t l = 0; l < 2 + at; ++l) line = ply.find('\n', line) + 1;
  std::size_t start = line;
  for (std::size_t i = 0; i < index; ++i) start = ply.find(' ', start) + 1;
  const std::size_t end = ply.find(' ', start);
  return ply.replace(start, end - start, text);
}

// Positions, normals and a colour given per point in binary little-endian float64: points
// `bad_position`, `bad_normal` and `bad_colour` (when below n) carry NaN, a zero normal and a
// colour of 1.5.
std::string checked_ply(std::size_t n, std::size_t bad_position, std::size_t bad_normal,
                        std::size_t bad_colour, double normal_scale = 1) {
  const PointSet sphere = test::sphere(std::max<std::size_t>(n, 1));
  PlyWriter w("binary_little_endian");
  w.element("vertex", n).property("double", "x").property("double", "y").property("double", "z");
  w.property("double", "nx").property("double", "ny").property("double", "nz");
  w.property("float", "red").property("float", "green").property("float", "blue");
  const double nan = std::numeric_limits<double>::quiet_NaN();
  for (std::size_t i = 0; i < n; ++i) {
    const Vec3 p = sphere.positions[i];
    const Vec3 q = i == bad_normal ? Vec3::Zero() : Vec3(sphere.normals[i] * normal_scale);
    w.put(p.x()).put(i == bad_position ? nan : p.y()).put(p.z());
    w.put(q.x()).put(q.y()).put(q.z());
    w.put(0.5f).put(i == bad_colour ? 1.5f : 0.25f).put(1.0f);
  }
  return w.bytes();
}

// Each bad payload is refused by the stream as core's reader refuses it whole: the same code and
// message (the point's index in the whole payload), and where several things are wrong, the
// one the whole reading names first. Nothing is stored.
TEST_F(StreamedPly, RefusesEveryBadPayloadAsTheWholeReadingDoes) {
  const std::size_t none = std::size_t(-1);
  expect_same_refusal(checked_ply(2000, 1500, none, none), "point 1500 has a non-finite");
  expect_same_refusal(checked_ply(2000, none, 1200, none), "normal 1200 has zero length");
  expect_same_refusal(checked_ply(2000, none, none, 1800), "attribute 'color' at point 1800");
  // Every coordinate is checked before any normal, every normal before the colour.
  expect_same_refusal(checked_ply(2000, 1900, 3, 1), "point 1900 has a non-finite");
  expect_same_refusal(checked_ply(2000, none, 1900, 1), "normal 1900 has zero length");
  // Fewer than 16 points; normals whose length overflows become zero once normalized.
  expect_same_refusal(checked_ply(10, none, none, none), "has 10 points; at least 16");
  expect_same_refusal(checked_ply(900, none, none, none, 1e300), "normal 0 has zero length");
  // Cut short: counts the bytes cannot hold are named first, whatever the body holds.
  const std::string bad = checked_ply(2000, 5, none, none);
  expect_same_refusal(bad.substr(0, bad.size() - 5), "more than the");
  // A truncated element, a list count above the bytes left (its items cut or not).
  const std::string faces = exotic_ply("binary_little_endian", 100);
  expect_same_refusal(faces.substr(0, faces.size() - 3), "truncated (in element 'face')");
  std::string long_list = faces;
  long_list[long_list.size() - 13] = char(200);  // the last face's count: 200 items of 4 bytes
  expect_same_refusal(long_list, "bad list length 200");
  std::string short_list = faces;
  short_list[short_list.size() - 13] = char(4);
  expect_same_refusal(short_list, "truncated (in element 'face')");
  // Ascii: an attribute's value out of its type, NaN, a bad number, a negative list count, a
  // bad number inside a list whose count the bytes left cannot hold, a missing value.
  expect_same_refusal(ascii_with(800, 777, 4, "300"), "attribute 'color' at point 777 holds 300");
  expect_same_refusal(ascii_with(800, 700, 10, "nan"),
                      "'intensity' is not finite (NaN or Inf) at point 700");
  expect_same_refusal(ascii_with(800, 650, 11, "nan"), "bad number 'nan' in element 'vertex'");
  expect_same_refusal(ascii_with(800, 600, 12, "nan"), "'color_' is not finite");
  expect_same_refusal(ascii_with(800, 500, 2, "1.2.3"), "bad number '1.2.3' in element 'vertex'");
  std::string ascii = exotic_ply("ascii", 800);
  const std::size_t last = ascii.rfind("3 0 1 2");
  expect_same_refusal(std::string(ascii).replace(last, 1, "-1"), "bad list length -1.000000");
  expect_same_refusal(std::string(ascii).replace(last, 7, "90 0 x 2"), "bad list length 90");
  expect_same_refusal(std::string(ascii).replace(last, 7, "4 0 x 2"), "bad number 'x'");
  expect_same_refusal(ascii.substr(0, last + 5), "truncated (in element 'face')");
}

// Draco is still decoded whole (its decoder takes the payload at once), as is a PLY whose header
// core's reader would refuse (its message stays its own).
TEST_F(StreamedPly, DracoAndRefusedHeadersAreStillReadWhole) {
  bool complete = false;
  EXPECT_FALSE(
      read_ply_layout("ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
                      "property float x\nproperty float y\nproperty list uchar float z\n"
                      "end_header\n",
                      &complete));
  EXPECT_TRUE(complete);
  EXPECT_FALSE(
      read_ply_layout("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                      "property float y\nproperty float z\n"
                      "property list uchar uchar red\nend_header\n",
                      &complete));
  const std::uint64_t chunks = store_->input_chunk_rows();
  PointSet points = test::sphere(3000);
  std::string id;
  ASSERT_TRUE(streaming_->upload(points, kAlice, &id).ok());
  // put_input's one chunk of 65,536 points (streamed, it would be five of 700).
  EXPECT_EQ(store_->input_chunk_rows(), chunks + 1);
  EXPECT_EQ(store_->load_input(id).size(), 3000u);
}

// --- memory ------------------------------------------------------------------------------------

// A chunk holds Limits::upload_chunk_points points, fewer where a vertex has many properties (at
// most 16 MiB of values) or the header declares fewer: what an upload reserves follows.
TEST(StreamedPlyMemory, AChunkHoldsAtMostSixteenMiBOfValuesAndNoMoreThanTheHeaderDeclares) {
  const auto layout_of = [](std::size_t points, int extra) {
    PlyWriter w("binary_little_endian");
    w.element("vertex", points).property("float", "x").property("float", "y");
    w.property("float", "z").property("float", "nx").property("float", "ny");
    w.property("float", "nz");
    for (int i = 0; i < extra; ++i) {
      std::string name = "p";
      name += std::to_string(i);
      w.property("float", name);
    }
    bool complete = false;
    std::optional<PlyLayout> layout = read_ply_layout(w.bytes(), &complete);
    EXPECT_TRUE(layout);
    return *layout;
  };
  const Limits limits;
  EXPECT_EQ(StoredUpload::chunk_points(layout_of(1'000'000, 0), limits), 65536u);
  EXPECT_EQ(StoredUpload::chunk_points(layout_of(100, 2), limits), 100u);
  const PlyLayout wide = layout_of(1'000'000, 100);
  EXPECT_EQ(wide.channels.size(), 100u);
  EXPECT_EQ(StoredUpload::chunk_points(wide, limits), (std::size_t(16) << 20) / (106 * 8));
  EXPECT_LE(StoredUpload::held_bytes(wide, limits),
            5 * (std::size_t(16) << 20) + limits.max_message_bytes);
  const std::size_t message = limits.max_message_bytes;
  EXPECT_EQ(StoredUpload::held_bytes(layout_of(100, 2), limits) - message, 5u * 100 * 8 * 8);
  EXPECT_EQ(StoredUpload::held_bytes(layout_of(1'000'000, 2), limits) - message,
            5u * 65536 * 8 * 8);
}

// An ascii number has no length limit: one cut between messages is carried whole, and a long one
// is held against the budget (RESOURCE_EXHAUSTED past it, as its payload read whole would be)
// rather than beside it. Not held, this 4 MiB number would be read, and refused as a bad one.
TEST(StreamedPlyMemory, ALongAsciiNumberIsHeldAgainstTheBudget) {
  const auto dir = test::scratch_dir("streamed-ply-token");
  const std::unique_ptr<Store> store = open_store("sqlite:" + (dir / "mps.db").string());
  Limits limits;
  limits.upload_idle_timeout = 60s;
  limits.upload_min_rate = 0;
  limits.upload_chunk_points = 700;
  limits.max_message_bytes = std::size_t(64) << 10;
  limits.memory_budget_bytes = std::size_t(2) << 20;
  Uploads server(limits, store.get());
  std::string ply = encode_ply(test::sphere(100), {.binary = false});
  ply.insert(ply.find("end_header\n") + 11, std::string(std::size_t(4) << 20, '1'));
  const fault::Armed counted("upload.streamed=pause(0)");
  const grpc::Status s =
      server.send(ply, v1::PAYLOAD_FORMAT_PLY, kAlice, nullptr, nullptr, std::size_t(32) << 10);
  EXPECT_EQ(fault::hits("upload.streamed"), 1u);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
  ASSERT_TRUE(server.wait_for_uploads("alice", 0));
  EXPECT_EQ(server.registry().budget().used(), 0u);
  EXPECT_EQ(store->input_chunk_rows(), 0u);
  std::filesystem::remove_all(dir);
}
// ----------------------------------------------------------------------------------------

// An mps-server at --memory-budget-mb 64 stores a binary attribute PLY of 2M points (110 MB of
// float64: whole, its payload alone would not fit the budget), and its peak RSS over that upload is
// what it was over one of 0.25M points, and over an ascii one of 0.5M: what it holds is one chunk
// and one message, not the model.
TEST(StreamedPlyMemory, AnAttributeUploadsPeakDoesNotGrowWithTheModel) {
  const auto dir = test::scratch_dir("streamed-ply-memory");
#ifdef __SANITIZE_ADDRESS__
  const std::string budget_mb = "256";  // ASan's own footprint is above 64 MiB
#else
  const std::string budget_mb = "64";
#endif
  test::Server server(
      dir, {"--memory-budget-mb", budget_mb, "--store", "sqlite:" + (dir / "mps.db").string()});
  test::Calls calls(server.address(), 300);
  const auto upload = [&](const std::string& ply) {
    grpc::ClientContext context;
    calls.deadline(context);
    std::string id;
    const grpc::Status s =
        test::Calls::send_on(calls.stub(), context, ply, v1::PAYLOAD_FORMAT_PLY, "big", &id);
    EXPECT_TRUE(s.ok()) << s.error_message();
    return test::peak_rss(server.process().pid());
  };
  const std::size_t start = test::peak_rss(server.process().pid());
  const std::size_t small = upload(written_ply(250'000, {.binary = true}));
  const std::string big_ply = written_ply(2'000'000, {.binary = true, .double_precision = true});
  ASSERT_GT(big_ply.size(), std::size_t(64) << 20);
  const std::size_t big = upload(big_ply);
  const std::size_t ascii = upload(written_ply(500'000, {.binary = false}));
  std::cerr << "server peak RSS: " << (start >> 20) << " MiB at start, " << (small >> 20)
            << " after 0.25M points, " << (big >> 20) << " after 2M (" << (big_ply.size() >> 20)
            << " MiB of PLY), " << (ascii >> 20) << " after 0.5M ascii\n";
  // 2M points with normals and attributes are 176 MiB as the doubles the whole path holds, and
  // its payload 104 MiB more. What grows here is the allocator's: another thread's arena, huge
  // pages (measured 5 to 12 MiB).
#ifdef __SANITIZE_ADDRESS__
  // ASan's quarantine keeps what was freed (up to 256 MiB), so its RSS grows with the bytes an
  // upload passes through, whatever it holds at once (285 MiB after 0.25M, 388 after 2M): the
  // uploads above are checked for memory errors only.
  (void)start;
  (void)big;
  (void)ascii;
  (void)small;
#else
  EXPECT_LT(big, small + (std::size_t(32) << 20));
  EXPECT_LT(ascii, small + (std::size_t(32) << 20));
  EXPECT_LT(big, start + (std::size_t(64) << 20));
#endif
}

}  // namespace
}  // namespace mps::server
