// The service's logic without a network: error mapping, the registry's versions and limits, and
// streams fed straight into the client's assembler.

#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <thread>

#include "analysed.h"
#include "fault_points.h"
#include "logic.h"
#include "mps/error.h"
#include "mps/wire/assembler.h"
#include "mps/wire/convert.h"
#include "mps/wire/raw.h"
#include "registry.h"
#include "service.h"
#include "shapes.h"
#include "status_of.h"
#include "stream_preparer.h"

namespace mps::server {
namespace {

// x' = x + t as a request's transform.
v1::AffineTransform translation(double x, double y, double z) {
  Affine3x4 m = identity_affine();
  m.col(3) = Vec3(x, y, z);
  v1::AffineTransform out;
  wire::to_proto(m, &out);
  return out;
}

grpc::StatusCode code_of(const std::function<void()>& f) {
  try {
    f();
  } catch (...) {
    return to_status(std::current_exception()).error_code();
  }
  return grpc::StatusCode::OK;
}

TEST(ErrorMapping, OneFunctionMapsEveryKind) {
  const auto status = [](auto e) { return to_status(std::make_exception_ptr(e)); };
  EXPECT_EQ(status(InvalidInput("x")).error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_EQ(status(InvalidInput("bad level")).error_message(), "bad level");
  EXPECT_EQ(status(Cancelled()).error_code(), grpc::StatusCode::CANCELLED);
  EXPECT_EQ(status(std::bad_alloc()).error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_EQ(status(ServiceError(grpc::StatusCode::ABORTED, "a")).error_code(),
            grpc::StatusCode::ABORTED);
  EXPECT_EQ(status(std::runtime_error("boom")).error_code(), grpc::StatusCode::INTERNAL);
}

// The ErrorInfo inside a status' details (a google.rpc.Status, here v1::RpcStatus).
v1::ErrorInfo info_of(const grpc::Status& s) {
  v1::RpcStatus status;
  EXPECT_TRUE(status.ParseFromString(s.error_details()));
  EXPECT_EQ(status.code(), static_cast<int>(s.error_code()));
  EXPECT_EQ(status.message(), s.error_message());
  v1::ErrorInfo info;
  EXPECT_EQ(status.details_size(), 1);
  if (status.details_size() == 1) {
    EXPECT_EQ(status.details(0).type_url(), "type.googleapis.com/mps.v1.ErrorInfo");
    EXPECT_TRUE(status.details(0).UnpackTo(&info));
  }
  return info;
}

TEST(ErrorMapping, EveryErrorCarriesAnErrorInfoInItsDetails) {
  EXPECT_EQ(info_of(status_of([] { throw InvalidInput("x"); })).reason(),
            v1::ErrorInfo::INVALID_REQUEST);
  EXPECT_EQ(info_of(status_of([] { throw std::runtime_error("boom"); })).reason(),
            v1::ErrorInfo::SERVER_ERROR);
  EXPECT_EQ(info_of(status_of([] { throw Cancelled(); })).reason(),
            v1::ErrorInfo::CALL_CANCELLED);
  Limits limits;
  limits.max_hierarchies = 1;
  Registry registry(limits);
  const std::string id = registry.add("a", test::sphere(100));
  v1::ErrorInfo info = info_of(status_of([&] { registry.add("b", test::sphere(100)); }));
  EXPECT_EQ(info.reason(), v1::ErrorInfo::LIMIT_EXCEEDED);
  EXPECT_EQ(info.limit(), "max-hierarchies");
  EXPECT_EQ(info.limit_value(), 1u);
  info = info_of(status_of([&] { registry.view("nope"); }));
  EXPECT_EQ(info.reason(), v1::ErrorInfo::HIERARCHY_NOT_FOUND);
  EXPECT_EQ(info.id(), "nope");
  info = info_of(status_of([&] { registry.snapshot(id); }));
  EXPECT_EQ(info.reason(), v1::ErrorInfo::NOT_ANALYSED);
  EXPECT_EQ(info.id(), id);
  // A status built directly gets its code's reason.
  EXPECT_EQ(info_of(error_status(grpc::StatusCode::ABORTED, "x")).reason(),
            v1::ErrorInfo::CONCURRENT_CHANGE);
}

TEST(Registry, LimitsAnswerResourceExhausted) {
  Limits limits;
  limits.max_hierarchies = 2;
  Registry registry(limits);
  registry.add("a", test::sphere(100));
  registry.add("b", test::sphere(100));
  EXPECT_EQ(code_of([&] { registry.add("c", test::sphere(100)); }),
            grpc::StatusCode::RESOURCE_EXHAUSTED);

  Limits small;
  small.memory_budget_bytes = 1000;
  Registry tight(small);
  EXPECT_EQ(code_of([&] { tight.add("big", test::sphere(1000)); }),
            grpc::StatusCode::RESOURCE_EXHAUSTED);

  Limits one_stream;
  one_stream.max_concurrent_streams = 1;
  Registry streams(one_stream);
  {
    auto slot = streams.acquire_stream();
    EXPECT_EQ(code_of([&] { streams.acquire_stream(); }), grpc::StatusCode::RESOURCE_EXHAUSTED);
  }
  EXPECT_EQ(code_of([&] { streams.acquire_stream(); }), grpc::StatusCode::OK);
}

TEST(Registry, UnknownIdsAndUnanalysedHierarchies) {
  Registry registry(Limits{});
  EXPECT_EQ(code_of([&] { registry.view("nope"); }), grpc::StatusCode::NOT_FOUND);
  EXPECT_EQ(code_of([&] { registry.remove("nope"); }), grpc::StatusCode::NOT_FOUND);
  const std::string id = registry.add("a", test::sphere(100));
  EXPECT_EQ(code_of([&] { registry.snapshot(id); }), grpc::StatusCode::FAILED_PRECONDITION);
  registry.remove(id);
  EXPECT_EQ(code_of([&] { registry.view(id); }), grpc::StatusCode::NOT_FOUND);
}

TEST(DecodeUpload, RefusesBadPayloadsWithReasons) {
  Limits limits;
  limits.max_upload_points = 100;
  const std::string ok = wire::encode_points(test::sphere(50));
  EXPECT_EQ(decode_upload(ok, v1::PAYLOAD_FORMAT_DRACO, limits).size(), 50u);
  EXPECT_EQ(code_of([&] {
              decode_upload(wire::encode_points(test::sphere(500)), v1::PAYLOAD_FORMAT_DRACO,
                            limits);
            }),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_EQ(code_of([&] { decode_upload(ok.substr(0, ok.size() / 2), v1::PAYLOAD_FORMAT_DRACO, limits); }),
            grpc::StatusCode::INVALID_ARGUMENT);
  PointSet nan = test::sphere(50);
  nan.positions[7].x() = std::nan("");
  EXPECT_EQ(code_of([&] {
              decode_upload(wire::encode_points(nan, {.precision = wire::Precision::kFloat64}),
                            v1::PAYLOAD_FORMAT_DRACO, limits);
            }),
            grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_EQ(code_of([&] { decode_upload("ply\nformat ascii 1.0\nelement vertex 3\n", v1::PAYLOAD_FORMAT_PLY, limits); }),
            grpc::StatusCode::INVALID_ARGUMENT);
}

// One analysed model shared by the tests below (analysis is the slow part).
class ServiceLogic : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    const test::AnalysedModel& shared = test::analysed_height_field(70);
    input_ = &shared.input;
    outcome_ = &shared.outcome;
  }

  // Streams `snapshot` with `request` through the assembler; returns the received levels.
  static std::vector<wire::ReceivedLevel> receive(const Snapshot& snapshot,
                                                  const v1::StreamLevelsRequest& request,
                                                  std::size_t* bytes = nullptr,
                                                  const std::function<void()>& after_first = {},
                                                  PayloadCache* cache = nullptr,
                                                  std::string* wire_bytes = nullptr) {
    wire::StreamAssembler assembler;
    std::vector<wire::ReceivedLevel> levels;
    const StreamPlan plan = plan_stream(*snapshot.model, request);
    const bool done = stream_version(
        "h1", snapshot, plan,
        [&](const v1::StreamLevelsResponse& m) {
          EXPECT_EQ(m.version(), snapshot.version);
          if (wire_bytes && m.has_chunk()) *wire_bytes += m.chunk().data();
          if (auto level = assembler.add(m)) {
            levels.push_back(std::move(*level));
            if (levels.size() == 1 && after_first) after_first();
          }
          return true;
        },
        [] { return false; }, cache);
    EXPECT_TRUE(done);
    if (bytes) *bytes = assembler.payload_bytes();
    return levels;
  }

  static const PointSet* input_;
  static const AnalysisOutcome* outcome_;
};
const PointSet* ServiceLogic::input_ = nullptr;
const AnalysisOutcome* ServiceLogic::outcome_ = nullptr;

TEST_F(ServiceLogic, LosslessStreamsReproduceTheServersLevelsExactlyInBothModes) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  for (auto mode : {v1::TRANSFER_MODE_POINTS, v1::TRANSFER_MODE_DETAILS}) {
    v1::StreamLevelsRequest request;
    request.set_mode(mode);
    request.mutable_quantization()->set_lossless(true);
    const auto levels = receive(snapshot, request);
    ASSERT_EQ(int(levels.size()), model.level_count());
    for (int l = 0; l < model.level_count(); ++l) {
      EXPECT_EQ(levels[l].level, l);
      ASSERT_EQ(levels[l].points.size(), model.level(l).size());
      // Points mode sends the stored doubles; details mode sends the stored tuples (delta_tilde
      // included: the exact variant starts Eq. 15 from it) and re-runs the same synthesis.
      EXPECT_EQ(levels[l].points.positions, model.level(l).positions)
          << "mode " << mode << " level " << l;
      EXPECT_EQ(levels[l].points.normals, model.level(l).normals)
          << "mode " << mode << " level " << l;
    }
  }
}

TEST_F(ServiceLogic, DetailsModeBytesAgainstPointsModeAtAboutEqualError) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  const int finest = model.level_count() - 1;
  const Scalar side = bounding_box(model.level(finest).positions).largest_side();
  for (bool lossless : {true, false}) {
    std::size_t points_bytes = 0, details_bytes = 0;
    v1::StreamLevelsRequest request;
    request.mutable_quantization()->set_lossless(lossless);
    request.set_mode(v1::TRANSFER_MODE_POINTS);
    const auto points = receive(snapshot, request, &points_bytes);
    request.set_mode(v1::TRANSFER_MODE_DETAILS);
    const auto details = receive(snapshot, request, &details_bytes);
    const Scalar points_rms =
        point_error(points.back().points.positions, model.level(finest).positions, side).rms;
    const Scalar details_rms =
        point_error(details.back().points.positions, model.level(finest).positions, side).rms;
    std::printf("%s stream of %zu points: points mode %zu bytes (finest RMS %.3g), details mode "
                "%zu bytes (finest RMS %.3g)\n",
                lossless ? "lossless" : "14-bit", input_->size(), points_bytes, points_rms,
                details_bytes, details_rms);
    RecordProperty(lossless ? "details_lossless_bytes" : "details_14bit_bytes",
                   std::to_string(details_bytes));
    RecordProperty(lossless ? "points_lossless_bytes" : "points_14bit_bytes",
                   std::to_string(points_bytes));
    if (lossless) {
      EXPECT_LT(details_bytes, points_bytes);
      EXPECT_EQ(points_rms, 0);
      EXPECT_EQ(details_rms, 0);
    } else {
      // Points mode's RMS is half a quantization step of the box (3D); details mode spends the
      // same error budget over its levels (the error model is approximate: 25% slack).
      EXPECT_NEAR(points_rms, 0.5 / ((1 << 14) - 1), 0.1 * 0.5 / ((1 << 14) - 1));
      EXPECT_LE(details_rms, 1.25 * points_rms);
      // Known gap (bench/SERVICE_RESULTS.md): on this grid-ordered height field Draco's
      // sequential delta coding of points beats the detail tuples at equal error, so bytes are
      // reported, not asserted.
    }
  }
}

TEST_F(ServiceLogic, StreamStaysOnItsVersionWhileAnEditLands) {
  Registry registry(Limits{});
  const std::string id = registry.add("h", *input_);
  registry.install(id, 0, outcome_->model);
  const Snapshot before = registry.snapshot(id);
  v1::StreamLevelsRequest request;
  request.mutable_quantization()->set_lossless(true);
  const auto levels = receive(before, request, nullptr, [&] {
    // An edit lands after the first level went out.
    v1::EditRequest edit;
    edit.mutable_affine()->set_level(0);
    *edit.mutable_affine()->mutable_transform() = translation(5, 0, 0);
    registry.install(id, 1, apply_edit(*before.model, edit).model);
  });
  EXPECT_EQ(registry.snapshot(id).version, 2u);
  for (const auto& level : levels) {
    EXPECT_EQ(level.version, 1u);
    EXPECT_EQ(point_error(level.points.positions, before.model->level(level.level).positions).max,
              0);
  }
}

TEST_F(ServiceLogic, LiveBandFactorsMatchACommittedScaling) {
  const Model& model = *outcome_->model;
  std::vector<Scalar> factors = {1.5, 0.5, 2};
  factors.resize(std::size_t(model.level_count() - 1));
  const Model committed = model.with_band_factors(factors);
  v1::StreamLevelsRequest request;
  request.mutable_quantization()->set_lossless(true);
  for (Scalar f : factors) request.add_band_factors(f);
  for (auto mode : {v1::TRANSFER_MODE_POINTS, v1::TRANSFER_MODE_DETAILS}) {
    request.set_mode(mode);
    const auto levels = receive(Snapshot{outcome_->model, 1}, request);
    ASSERT_EQ(int(levels.size()), model.level_count());
    for (int l = 0; l < model.level_count(); ++l) {
      EXPECT_EQ(levels[l].points.positions, committed.level(l).positions)
          << "mode " << mode << " level " << l;
    }
  }
}

TEST_F(ServiceLogic, BadRequestsAreInvalidArgument) {
  const Model& model = *outcome_->model;
  v1::StreamLevelsRequest stream;
  stream.set_start_level(99);
  EXPECT_EQ(code_of([&] { plan_stream(model, stream); }), grpc::StatusCode::INVALID_ARGUMENT);
  stream.set_start_level(2);
  stream.set_target_level(1);
  EXPECT_EQ(code_of([&] { plan_stream(model, stream); }), grpc::StatusCode::INVALID_ARGUMENT);
  v1::EditRequest edit;
  EXPECT_EQ(code_of([&] { apply_edit(model, edit); }), grpc::StatusCode::INVALID_ARGUMENT);
  edit.mutable_affine()->set_level(0);
  // A transform without its rows is refused, not read as a zero matrix.
  edit.mutable_affine()->mutable_transform()->mutable_translation()->set_x(1);
  EXPECT_EQ(code_of([&] { apply_edit(model, edit); }), grpc::StatusCode::INVALID_ARGUMENT);
  *edit.mutable_affine()->mutable_transform() = translation(1, 0, 0);
  edit.mutable_affine()->mutable_transform()->mutable_row_y()->set_z(std::nan(""));
  EXPECT_EQ(code_of([&] { apply_edit(model, edit); }), grpc::StatusCode::INVALID_ARGUMENT);
  *edit.mutable_affine()->mutable_transform() = translation(1, 0, 0);
  EXPECT_EQ(code_of([&] { apply_edit(model, edit); }), grpc::StatusCode::OK);
  edit.mutable_affine()->set_level(42);
  EXPECT_EQ(code_of([&] { apply_edit(model, edit); }), grpc::StatusCode::INVALID_ARGUMENT);
  v1::EditRequest region;
  region.mutable_region()->set_level(0);
  *region.mutable_region()->mutable_transform() = translation(1, 0, 0);
  region.mutable_region()->set_radius(1);
  EXPECT_EQ(code_of([&] { apply_edit(model, region); }), grpc::StatusCode::INVALID_ARGUMENT)
      << "a region needs its centre";
}

TEST_F(ServiceLogic, RawEncodingsCarryTheLevelsAsLittleEndianFloats) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  v1::StreamLevelsRequest request;
  request.mutable_quantization()->set_lossless(true);
  request.add_accepted_encodings(v1::LEVEL_ENCODING_RAW_FLOAT32);  // skipped: lossless
  request.add_accepted_encodings(v1::LEVEL_ENCODING_RAW_FLOAT64);
  EXPECT_EQ(plan_stream(model, request).points_encoding, v1::LEVEL_ENCODING_RAW_FLOAT64);
  std::size_t bytes = 0;
  auto levels = receive(snapshot, request, &bytes);
  ASSERT_EQ(int(levels.size()), model.level_count());
  std::size_t expected_bytes = 0;
  for (int l = 0; l < model.level_count(); ++l) {
    EXPECT_EQ(levels[l].encoding, v1::LEVEL_ENCODING_RAW_FLOAT64);
    EXPECT_EQ(levels[l].points.positions, model.level(l).positions) << "level " << l;
    EXPECT_EQ(levels[l].points.normals, model.level(l).normals) << "level " << l;
    expected_bytes += 48 * model.level(l).size();
  }
  EXPECT_EQ(bytes, expected_bytes);

  // float32: every number the stored double rounded to nearest.
  request.mutable_quantization()->set_lossless(false);
  EXPECT_EQ(plan_stream(model, request).points_encoding, v1::LEVEL_ENCODING_RAW_FLOAT32);
  levels = receive(snapshot, request, &bytes);
  EXPECT_EQ(bytes, expected_bytes / 2);
  for (int l = 0; l < model.level_count(); ++l) {
    const PointSet& stored = model.level(l);
    ASSERT_EQ(levels[l].points.size(), stored.size());
    for (std::size_t i = 0; i < stored.size(); ++i) {
      for (int c = 0; c < 3; ++c) {
        ASSERT_EQ(levels[l].points.positions[i][c], double(float(stored.positions[i][c])));
        ASSERT_EQ(levels[l].points.normals[i][c], double(float(stored.normals[i][c])));
      }
    }
  }

  // The layout byte by byte: x y z of each point, then the normals, little endian.
  PointSet two;
  two.positions = {Vec3(1, -2, 0.5), Vec3(3, 4, 5)};
  two.normals = {Vec3(0, 0, 1), Vec3(1, 0, 0)};
  const std::string raw = wire::encode_raw_points(two, wire::RawPrecision::kFloat32);
  ASSERT_EQ(raw.size(), 48u);
  const unsigned char minus_two[4] = {0x00, 0x00, 0x00, 0xC0};  // -2.0f
  EXPECT_EQ(std::memcmp(raw.data() + 4, minus_two, 4), 0);
  const unsigned char one[4] = {0x00, 0x00, 0x80, 0x3F};  // 1.0f: the first normal's z
  EXPECT_EQ(std::memcmp(raw.data() + 24 + 8, one, 4), 0);
  EXPECT_EQ(code_of([&] {
              wire::decode_raw_points(std::string_view(raw).substr(1), 2, true,
                                      wire::RawPrecision::kFloat32);
            }),
            grpc::StatusCode::INVALID_ARGUMENT);
  // A count whose byte size wraps around to the payload's (2^60 * 48 = 0 mod 2^64).
  EXPECT_EQ(code_of([&] {
              wire::decode_raw_points("", std::size_t(1) << 60, true,
                                      wire::RawPrecision::kFloat64);
            }),
            grpc::StatusCode::INVALID_ARGUMENT);
}

TEST_F(ServiceLogic, EncodingNegotiationRefusesWhatCannotFit) {
  const Model& model = *outcome_->model;
  v1::StreamLevelsRequest request;
  EXPECT_EQ(plan_stream(model, request).points_encoding, v1::LEVEL_ENCODING_DRACO);
  request.mutable_quantization()->set_lossless(true);
  request.add_accepted_encodings(v1::LEVEL_ENCODING_RAW_FLOAT32);
  EXPECT_EQ(code_of([&] { plan_stream(model, request); }), grpc::StatusCode::INVALID_ARGUMENT)
      << "float32 is not lossless";
  request.add_accepted_encodings(v1::LEVEL_ENCODING_DRACO);
  EXPECT_EQ(plan_stream(model, request).points_encoding, v1::LEVEL_ENCODING_DRACO);
  request.set_mode(v1::TRANSFER_MODE_DETAILS);
  EXPECT_EQ(code_of([&] { plan_stream(model, request); }), grpc::StatusCode::INVALID_ARGUMENT)
      << "details mode needs DETAILS";
  request.add_accepted_encodings(v1::LEVEL_ENCODING_DETAILS);
  EXPECT_EQ(code_of([&] { plan_stream(model, request); }), grpc::StatusCode::OK);
  request.add_accepted_encodings(v1::LevelEncoding(77));
  EXPECT_EQ(code_of([&] { plan_stream(model, request); }), grpc::StatusCode::INVALID_ARGUMENT);
}

TEST_F(ServiceLogic, UnspecifiedEnumsMeanTheDocumentedDefaults) {
  v1::StreamLevelsRequest request;
  request.set_mode(v1::TRANSFER_MODE_UNSPECIFIED);
  EXPECT_EQ(plan_stream(*outcome_->model, request).mode, v1::TRANSFER_MODE_POINTS);
  EXPECT_EQ(wire::detail_scaling(v1::DETAIL_SCALING_UNSPECIFIED), DetailScaling::kNone);
  EXPECT_EQ(wire::synthesis_variant(v1::SYNTHESIS_VARIANT_UNSPECIFIED), SynthesisVariant::kExact);
  EXPECT_EQ(wire::normal_mode(v1::NORMAL_MODE_UNSPECIFIED), NormalMode::kAuto);
  // What the server sends is always explicit.
  v1::SynthesisParameters parameters;
  wire::to_proto(outcome_->model->hierarchy(), outcome_->model->synthesis_options(), &parameters);
  EXPECT_NE(parameters.scaling(), v1::DETAIL_SCALING_UNSPECIFIED);
  EXPECT_NE(parameters.variant(), v1::SYNTHESIS_VARIANT_UNSPECIFIED);
  EXPECT_NE(parameters.mls().normal_mode(), v1::NORMAL_MODE_UNSPECIFIED);
}

TEST(ListPages, EveryHierarchyOnceInCreationOrderAcrossPagesAndDeletes) {
  Registry registry(Limits{});
  std::vector<std::string> ids;
  for (int i = 0; i < 7; ++i) ids.push_back(registry.add("h", test::sphere(20)));
  v1::ListRequest request;
  request.set_page_size(3);
  std::vector<std::string> seen;
  int pages = 0;
  do {
    v1::ListResponse page;
    list_page(registry.list(), request, &page);
    ++pages;
    EXPECT_LE(page.hierarchies_size(), 3);
    for (const auto& info : page.hierarchies()) seen.push_back(info.id());
    if (pages == 1) registry.remove(ids[4]);  // deleted between pages: not listed
    request.set_page_token(page.next_page_token());
  } while (!request.page_token().empty());
  std::vector<std::string> expected = ids;
  expected.erase(expected.begin() + 4);
  EXPECT_EQ(seen, expected);
  EXPECT_EQ(pages, 2);
  request.set_page_token("garbage");
  v1::ListResponse page;
  EXPECT_EQ(code_of([&] { list_page(registry.list(), request, &page); }),
            grpc::StatusCode::INVALID_ARGUMENT);
  request.clear_page_token();
  request.set_page_size(-1);
  EXPECT_EQ(code_of([&] { list_page(registry.list(), request, &page); }),
            grpc::StatusCode::INVALID_ARGUMENT);
  request.set_page_size(0);  // the default, 100
  page.Clear();
  list_page(registry.list(), request, &page);
  EXPECT_EQ(page.hierarchies_size(), 6);
  EXPECT_TRUE(page.next_page_token().empty());
}

TEST_F(ServiceLogic, FollowersWakeOnANewVersionAndOnDelete) {
  Registry registry(Limits{});
  const std::string id = registry.add("h", *input_);
  registry.install(id, 0, outcome_->model);
  EXPECT_FALSE(registry.wait_for_change(id, 1, std::chrono::milliseconds(1)).has_value());
  // The install comes once the follower waits (fault point registry.waiting-for-change, reached
  // under the registry's lock): it wakes a waiting follower, whatever the scheduling (a sleep
  // before the install hoped the follower would be waiting by then).
  fault::Armed counted("registry.waiting-for-change=pause(0)");
  std::thread editor([&] {
    if (fault::wait_for_hits("registry.waiting-for-change", 1, std::chrono::seconds(60))) {
      registry.install(id, 1, outcome_->model);
    }
  });
  const auto next = registry.wait_for_change(id, 1, std::chrono::seconds(120));
  editor.join();
  ASSERT_TRUE(next.has_value());
  EXPECT_EQ(next->version, 2u);
  registry.remove(id);
  EXPECT_EQ(code_of([&] { registry.wait_for_change(id, 2, std::chrono::seconds(1)); }),
            grpc::StatusCode::NOT_FOUND);
  EXPECT_EQ(code_of([&] { registry.install(id, 2, outcome_->model); }), grpc::StatusCode::ABORTED);
  const v1::ErrorInfo deleted =
      info_of(status_of([&] { registry.install(id, 2, outcome_->model); }));
  EXPECT_EQ(deleted.reason(), v1::ErrorInfo::CONCURRENT_CHANGE);
  EXPECT_EQ(deleted.id(), id);
}

v1::EditRequest affine_edit(const std::string& id, int level, const Affine3x4& m) {
  v1::EditRequest edit;
  edit.set_id(id);
  edit.mutable_affine()->set_level(std::uint32_t(level));
  wire::to_proto(m, edit.mutable_affine()->mutable_transform());
  return edit;
}

TEST_F(ServiceLogic, AnEditThatMovesNothingCreatesNoVersion) {
  const Model& model = *outcome_->model;
  // apply_edit: every kind of edit that changes nothing says so.
  const EditOutcome identity = apply_edit(model, affine_edit("h1", 1, identity_affine()));
  EXPECT_EQ(identity.model, nullptr);
  EXPECT_EQ(identity.points_moved, 0u);
  v1::EditRequest region = affine_edit("h1", 0, identity_affine());
  {
    Affine3x4 shift = identity_affine();
    shift(2, 3) = 0.3;
    v1::RegionEdit* r = region.mutable_region();
    r->set_level(0);
    wire::to_proto(shift, r->mutable_transform());
    r->mutable_center()->set_x(50);  // far from every point
    r->mutable_center()->set_y(50);
    r->mutable_center()->set_z(50);
    r->set_radius(0.5);
  }
  EXPECT_EQ(apply_edit(model, region).model, nullptr);
  v1::EditRequest same_positions;
  same_positions.mutable_positions()->set_level(0);
  for (Index i : {Index(3), Index(7)}) {
    same_positions.mutable_positions()->add_indices(i);
    for (int c = 0; c < 3; ++c) {
      same_positions.mutable_positions()->add_positions(model.level(0).positions[i][c]);
    }
  }
  EXPECT_EQ(apply_edit(model, same_positions).model, nullptr);
  v1::EditRequest ones;
  for (int i = 0; i < model.level_count() - 1; ++i) ones.mutable_band_scaling()->add_factors(1);
  EXPECT_EQ(apply_edit(model, ones).model, nullptr);
  // A real move counts only the points that moved.
  Affine3x4 lift = identity_affine();
  lift(2, 3) = 0.01;
  const EditOutcome moved = apply_edit(model, affine_edit("h1", 0, lift));
  ASSERT_NE(moved.model, nullptr);
  EXPECT_EQ(moved.points_moved, model.level(0).size());

  // The service answers OK with points_moved 0 and the same version, and installs nothing.
  Registry registry(Limits{});
  const std::string id = registry.add("h", *input_);
  registry.install(id, 0, outcome_->model);
  MpsService service(registry);
  v1::EditRequest request = affine_edit(id, 0, identity_affine());
  request.set_expected_version(1);
  v1::EditResponse response;
  ASSERT_TRUE(service.Edit(nullptr, &request, &response).ok());
  EXPECT_EQ(response.version(), 1u);
  EXPECT_EQ(response.points_moved(), 0u);
  EXPECT_EQ(registry.snapshot(id).version, 1u);
  EXPECT_EQ(registry.snapshot(id).model, outcome_->model);
  EXPECT_FALSE(registry.wait_for_change(id, 1, std::chrono::milliseconds(1)).has_value());
  // A stale expected version is still refused, moving or not.
  request.set_expected_version(5);
  EXPECT_EQ(service.Edit(nullptr, &request, &response).error_code(),
            grpc::StatusCode::ABORTED);
  v1::EditRequest real = affine_edit(id, 0, lift);
  ASSERT_TRUE(service.Edit(nullptr, &real, &response).ok());
  EXPECT_EQ(response.version(), 2u);
  EXPECT_EQ(response.points_moved(), model.level(0).size());
}

TEST_F(ServiceLogic, PositionsOnlyStreamsLeaveTheNormalsOut) {
  const Model& model = *outcome_->model;
  const Snapshot snapshot{outcome_->model, 1};
  v1::StreamLevelsRequest request;
  std::size_t with_normals = 0, without = 0;
  const auto full = receive(snapshot, request, &with_normals);
  request.set_positions_only(true);
  const auto bare = receive(snapshot, request, &without);
  ASSERT_EQ(bare.size(), full.size());
  for (std::size_t l = 0; l < bare.size(); ++l) {
    EXPECT_FALSE(bare[l].points.has_normals());
    EXPECT_TRUE(full[l].points.has_normals());
    EXPECT_EQ(bare[l].points.positions, full[l].points.positions);
  }
  EXPECT_LT(without, with_normals);
  request.set_mode(v1::TRANSFER_MODE_DETAILS);
  EXPECT_EQ(code_of([&] { plan_stream(model, request); }), grpc::StatusCode::INVALID_ARGUMENT);
}

TEST_F(ServiceLogic, CachedPayloadsAreTheBytesAStreamEncodesItself) {
  Registry registry(Limits{});
  const std::string id = registry.add("h", *input_);
  registry.install(id, 0, outcome_->model);
  PayloadCache& cache = registry.payloads();
  const Snapshot snapshot = registry.snapshot(id);
  std::vector<v1::StreamLevelsRequest> requests(4);
  requests[1].mutable_quantization()->set_lossless(true);
  requests[2].set_mode(v1::TRANSFER_MODE_DETAILS);
  requests[3].set_positions_only(true);
  std::size_t encoded = 0;
  for (const auto& request : requests) {
    std::string uncached, first, second;
    receive(snapshot, request, nullptr, {}, nullptr, &uncached);
    receive(snapshot, request, nullptr, {}, &cache, &first);
    const std::uint64_t misses = cache.encoded();
    receive(snapshot, request, nullptr, {}, &cache, &second);
    EXPECT_EQ(first, uncached);
    EXPECT_EQ(second, uncached);
    EXPECT_EQ(cache.encoded(), misses) << "the second stream encoded again";
    encoded = misses;
  }
  // One entry per level and encoding: points (quantized, lossless, positions only) at every
  // level, details mode's points level and its detail levels.
  EXPECT_EQ(cache.entries(), encoded);
  EXPECT_GT(cache.hits(), 0u);
  EXPECT_GT(cache.bytes(), 0u);

  // Concurrent first demands encode once. The first encoder of level 0 is held (fault point
  // payload.encoding) until all 8 streams have come to the cache for it: the other 7 wait for
  // its payload on any machine (unheld, each might come after the last one finished).
  Registry crowd_registry(Limits{});
  const std::string crowd_id = crowd_registry.add("h", *input_);
  crowd_registry.install(crowd_id, 0, outcome_->model);
  std::vector<std::thread> viewers;
  {
    fault::Armed held("payload.encoding=hold;payload.waiting=pause(0)");
    for (int v = 0; v < 8; ++v) {
      viewers.emplace_back([&] {
        receive(crowd_registry.snapshot(crowd_id), requests[0], nullptr, {},
                &crowd_registry.payloads());
      });
    }
    EXPECT_TRUE(fault::wait_for_hits("payload.waiting", 8, std::chrono::seconds(60)));
    EXPECT_EQ(fault::hits("payload.encoding"), 1u);
  }  // released
  for (auto& t : viewers) t.join();
  EXPECT_EQ(crowd_registry.payloads().encoded(), std::uint64_t(outcome_->model->level_count()));

  // A new version drops the old one's payloads; payloads of a version no longer current are
  // sent but not kept; a delete drops everything.
  registry.install(id, 1, outcome_->model);
  EXPECT_EQ(cache.entries(), 0u);
  EXPECT_EQ(cache.bytes(), 0u);
  receive(snapshot, requests[0], nullptr, {}, &cache);  // version 1, no longer held
  EXPECT_EQ(cache.entries(), 0u);
  receive(registry.snapshot(id), requests[0], nullptr, {}, &cache);
  EXPECT_EQ(cache.entries(), std::size_t(outcome_->model->level_count()));
  registry.remove(id);
  EXPECT_EQ(cache.entries(), 0u);
  EXPECT_EQ(cache.bytes(), 0u);
}

// Issue 28: the first viewer of a version reads prepared payloads. A preparer encodes the
// any-order details stream of every installed version in the background; the viewer's stream then
// encodes nothing, and its bytes are those a stream made on demand (on a registry without a
// preparer) sends.
TEST_F(ServiceLogic, PreparedPayloadsAreTheBytesOfAStreamMadeOnDemand) {
  v1::StreamLevelsRequest request;
  request.set_mode(v1::TRANSFER_MODE_DETAILS);
  request.set_any_order(true);
  const std::vector<v1::StreamLevelsRequest> prepared_requests =
      prepared_stream_requests({"any-order-details"});
  ASSERT_EQ(prepared_requests.size(), 1u);
  EXPECT_TRUE(prepared_stream_requests({"any-order-details", "no-such-stream"}).empty());

  Registry on_demand(Limits{});
  ASSERT_EQ(on_demand.add("h", *input_), "h1");  // receive() streams as "h1"
  on_demand.install("h1", 0, outcome_->model);
  std::string made_on_demand;
  receive(on_demand.snapshot("h1"), request, nullptr, {}, &on_demand.payloads(), &made_on_demand);

  Registry registry(Limits{});
  StreamPreparer preparer(registry, prepared_requests);
  ASSERT_EQ(registry.add("h", *input_), "h1");
  for (std::uint64_t version = 1; version <= 2; ++version) {
    // Version 2 is an edit's: the same hierarchy, installed again.
    registry.install("h1", version - 1, outcome_->model);
    preparer.wait_idle();
    EXPECT_EQ(preparer.prepared(), version);
    const std::uint64_t encoded = registry.payloads().encoded();
    EXPECT_GT(encoded, 0u);
    std::string first_viewer;
    receive(registry.snapshot("h1"), request, nullptr, {}, &registry.payloads(), &first_viewer);
    EXPECT_EQ(registry.payloads().encoded(), encoded) << "the first viewer encoded a payload";
    EXPECT_EQ(first_viewer, made_on_demand);
  }
}

// A preparation gives way: a version replaced while it is prepared stops between levels (the
// preparation is held at its first level's encoding until the next version is queued), and only
// the newest is prepared to its end.
TEST_F(ServiceLogic, APreparationStopsForANewerVersion) {
  Registry registry(Limits{});
  StreamPreparer preparer(registry, prepared_stream_requests({"any-order-details"}));
  const std::string id = registry.add("h", *input_);
  {
    fault::Armed held("payload.encoding=hold");
    registry.install(id, 0, outcome_->model);
    ASSERT_TRUE(fault::wait_for_hits("payload.encoding", 1, std::chrono::seconds(60)));
    registry.install(id, 1, outcome_->model);
  }  // released
  preparer.wait_idle();
  EXPECT_EQ(preparer.prepared(), 1u);
}

TEST_F(ServiceLogic, PayloadCacheStaysWithinTheMemoryBudget) {
  // A budget that holds the hierarchy and a little more: the cache keeps what fits and gives way
  // to the hierarchies.
  Limits limits;
  const std::size_t model = model_bytes(*outcome_->model) +
                            (input_->positions.size() + input_->normals.size()) * sizeof(Vec3);
  limits.memory_budget_bytes = model + 40'000;
  Registry registry(limits);
  const std::string id = registry.add("h", *input_);
  registry.install(id, 0, outcome_->model);
  v1::StreamLevelsRequest lossless;
  lossless.mutable_quantization()->set_lossless(true);
  std::string bytes;
  receive(registry.snapshot(id), lossless, nullptr, {}, &registry.payloads(), &bytes);
  ASSERT_GT(bytes.size(), 40'000u);  // the whole stream does not fit
  EXPECT_LE(registry.payloads().bytes(), 40'000u);
  EXPECT_LT(registry.payloads().entries(), std::size_t(outcome_->model->level_count()));
  // Streams still get every byte, cached or not.
  std::string again;
  receive(registry.snapshot(id), lossless, nullptr, {}, &registry.payloads(), &again);
  EXPECT_EQ(again, bytes);
  // An upload that needs the room evicts the payloads.
  PointSet small;
  small.positions.assign(1000, Vec3(0, 0, 1));
  EXPECT_GT(registry.payloads().bytes(), 0u);
  registry.add("small", small);
  EXPECT_LE(registry.payloads().bytes(), 40'000u - 1000 * sizeof(Vec3));
  // So does any other reservation against the one memory budget (an edit's, a stream's), and the
  // cache keeps within what the reservations leave.
  const MemoryBudget::Reservation held = registry.budget().reserve(10'000, "a test");
  EXPECT_LE(registry.payloads().bytes(), 40'000u - 1000 * sizeof(Vec3) - 10'000);
  EXPECT_LE(registry.budget().used() + registry.payloads().bytes(), limits.memory_budget_bytes);
}

// The fault points tests use to make a moment happen on purpose (fault_points.h): counts, a
// hold its caller's cancellation ends, a hold arming again ends, a stall that never asks, an
// error, and malformed specifications refused with the entry named.
TEST(FaultPoints, CountHoldStallErrorAndMalformedSpecifications) {
  using namespace std::chrono_literals;
  fault::arm("counted=pause(0)");
  fault::hit("counted");
  fault::hit("counted");
  fault::hit("not armed");
  EXPECT_EQ(fault::hits("counted"), 2u);
  EXPECT_EQ(fault::hits("not armed"), 0u);
  EXPECT_TRUE(fault::wait_for_hits("counted", 2, 0ms));
  EXPECT_FALSE(fault::wait_for_hits("counted", 3, 0ms));

  // A hold ends when its caller's cancellation answers true ...
  fault::arm("held=hold");
  std::atomic<bool> cancel{false};
  std::thread until_cancelled([&] { fault::hit("held", [&] { return cancel.load(); }); });
  ASSERT_TRUE(fault::wait_for_hits("held", 1, 60s));
  cancel = true;
  until_cancelled.join();
  // ... or when the points are armed again (in process), which resets the counts.
  std::thread until_rearmed([] { fault::hit("held"); });
  ASSERT_TRUE(fault::wait_for_hits("held", 2, 60s));
  fault::arm("");
  until_rearmed.join();
  EXPECT_EQ(fault::hits("held"), 0u);

  // A stall never asks its caller whether to stop: only arming again ends it.
  fault::arm("stalled=stall");
  std::atomic<int> asked{0};
  std::thread stalled([&] { fault::hit("stalled", [&] { return ++asked > 0; }); });
  ASSERT_TRUE(fault::wait_for_hits("stalled", 1, 60s));
  fault::arm("");
  stalled.join();
  EXPECT_EQ(asked.load(), 0);

  fault::arm("failing=error");
  try {
    fault::hit("failing");
    ADD_FAILURE() << "no error";
  } catch (const ServiceError& e) {
    EXPECT_EQ(e.code(), grpc::StatusCode::INTERNAL);
    EXPECT_NE(std::string(e.what()).find("failing"), std::string::npos) << e.what();
  }
  for (const std::string bad : {"no-action", "=hold", "x=pause(abc)", "x=pause(-1)", "x=wait"}) {
    try {
      fault::arm(bad);
      ADD_FAILURE() << bad << " accepted";
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(bad), std::string::npos) << e.what();
    }
  }
  fault::arm("");
  fault::hit("failing");  // disarmed: nothing happens
}

}  // namespace
}  // namespace mps::server
