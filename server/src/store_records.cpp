// The records every store backend keeps, and the checks and counts they share (store_records.h).

#include "store_records.h"

#include <algorithm>
#include <cstring>
#include <iostream>
#include <string_view>
#include <utility>
#include <vector>

#include "mps/error.h"
#include "mps/v1/mps.pb.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"

namespace mps::server {
namespace {

// --- byte forms: length-prefixed sections after a magic word --------------------------------

void put_u64(std::string& out, std::uint64_t v) {
  char b[8];
  std::memcpy(b, &v, 8);
  out.append(b, 8);
}
void put_section(std::string& out, std::string_view bytes) {
  put_u64(out, bytes.size());
  out.append(bytes);
}

class Reader {
 public:
  Reader(std::string_view bytes, std::string_view magic) : bytes_(bytes) {
    if (bytes_.substr(0, magic.size()) != magic) {
      throw StoreError("store: a record is not a " + std::string(magic) + " record");
    }
    at_ = magic.size();
  }
  std::uint64_t u64() {
    need(8);
    std::uint64_t v = 0;
    std::memcpy(&v, bytes_.data() + at_, 8);
    at_ += 8;
    return v;
  }
  bool at_end() const { return at_ == bytes_.size(); }
  /// `n` bytes that follow, without a length of their own.
  std::string_view section_of(std::uint64_t n) {
    need(n);
    const std::string_view s = bytes_.substr(at_, n);
    at_ += n;
    return s;
  }
  std::string_view section() {
    const std::uint64_t n = u64();
    need(n);
    const std::string_view s = bytes_.substr(at_, n);
    at_ += n;
    return s;
  }

 private:
  void need(std::uint64_t n) const {
    if (n > bytes_.size() - at_) throw StoreError("store: a record is truncated");
  }
  std::string_view bytes_;
  std::size_t at_ = 0;
};

constexpr std::string_view kHierarchyMagic = "MPSH1";
// An input with attributes (issue 26): the magic, then its points (wire::encode_points) and its
// attributes. An input without them stays the bare points, as every input before issue 26.
constexpr std::string_view kAttributedInputMagic = "MPSI1";
constexpr std::string_view kVersionMagic = "MPSV1";
// After a version's attributes (issue 26): its band factors scale the attribute residuals too
// (SynthesisOptions::scale_attributes). No channel count comes near it, and records without it
// end after the attributes, as every record before it.
constexpr std::uint64_t kScaleAttributesTag = 0x5343414C45415454;  // "SCALEATT"

const wire::PointEncoding kLossless{.precision = wire::Precision::kFloat64};

// --- attributes (issue 26): appended after what a record held before, and only when there are
// any, so that a record without them keeps its bytes and every older record still reads --------

void put_doubles(std::string& out, const std::vector<double>& values) {
  put_u64(out, values.size());
  out.append(reinterpret_cast<const char*>(values.data()), values.size() * sizeof(double));
}

std::vector<double> read_doubles(Reader& in) {
  const std::uint64_t n = in.u64();
  if (n > (std::uint64_t(1) << 40)) throw StoreError("store: a record has a bad value count");
  const std::string_view bytes = in.section_of(n * sizeof(double));
  std::vector<double> out(n);
  std::memcpy(out.data(), bytes.data(), bytes.size());
  return out;
}

std::string encode_attributes(const PointAttributes& attributes) {
  std::string out;
  put_u64(out, attributes.size());
  for (const PointAttribute& a : attributes) {
    put_section(out, a.name);
    put_u64(out, std::uint64_t(a.type));
    put_u64(out, std::uint64_t(a.components));
    put_doubles(out, a.values);
  }
  return out;
}

PointAttributes read_attributes(Reader& in, std::size_t points) {
  const std::uint64_t count = in.u64();
  if (count > 256) throw StoreError("store: a record has a bad attribute count");
  PointAttributes out(count);
  for (PointAttribute& a : out) {
    a.name = std::string(in.section());
    const std::uint64_t type = in.u64();
    const std::uint64_t components = in.u64();
    if (type > std::uint64_t(AttributeType::kFloat64) || components < 1 || components > 4) {
      throw StoreError("store: a record has a bad attribute channel");
    }
    a.type = AttributeType(type);
    a.components = int(components);
    a.values = read_doubles(in);
  }
  try {
    validate_attributes(out, points, "store: stored attributes");
  } catch (const InvalidInput& e) {
    throw StoreError(e.what());
  }
  return out;
}

}  // namespace

std::string encode_hierarchy(const Hierarchy& hierarchy, const SynthesisOptions& synthesis) {
  std::string out(kHierarchyMagic);
  v1::SynthesisParameters parameters;
  wire::to_proto(hierarchy, synthesis, &parameters);
  put_section(out, parameters.SerializeAsString());
  put_section(out, wire::encode_points(hierarchy.base, kLossless));
  put_u64(out, hierarchy.details.size());
  for (std::size_t l = 1; l < hierarchy.details.size(); ++l) {
    wire::DetailEncoding encoding;
    encoding.lossless = true;
    encoding.with_delta_tilde = hierarchy.details[l].has_delta_tilde();
    put_section(out, wire::encode_details(hierarchy.details[l], encoding));
  }
  if (hierarchy.base.has_attributes()) {
    out += encode_attributes(hierarchy.base.attributes);
    for (std::size_t l = 1; l < hierarchy.details.size(); ++l) {
      const std::vector<std::vector<double>>& residuals = hierarchy.details[l].attribute_residuals;
      put_u64(out, residuals.size());
      for (const std::vector<double>& r : residuals) put_doubles(out, r);
    }
  }
  return out;
}

std::shared_ptr<const Hierarchy> decode_hierarchy(const std::string& bytes,
                                                  SynthesisOptions* synthesis) {
  Reader in(bytes, kHierarchyMagic);
  auto hierarchy = std::make_shared<Hierarchy>();
  v1::SynthesisParameters parameters;
  const std::string_view p = in.section();
  if (!parameters.ParseFromArray(p.data(), int(p.size()))) {
    throw StoreError("store: unreadable synthesis parameters");
  }
  wire::from_proto(parameters, hierarchy.get(), synthesis);
  hierarchy->base = wire::decode_points(in.section());
  const std::uint64_t levels = in.u64();
  if (levels < 1 || levels > 64) throw StoreError("store: a hierarchy with a bad level count");
  hierarchy->details.resize(levels);
  std::size_t coarse = hierarchy->base.size();
  for (std::size_t l = 1; l < levels; ++l) {
    hierarchy->details[l] = wire::decode_details(in.section(), coarse);
    coarse = hierarchy->details[l].size();
  }
  if (!in.at_end()) {  // a hierarchy with attributes (issue 26); older records end here
    hierarchy->base.attributes = read_attributes(in, hierarchy->base.size());
    for (std::size_t l = 1; l < levels; ++l) {
      const std::uint64_t channels = in.u64();
      if (channels != hierarchy->base.attributes.size()) {
        throw StoreError("store: a hierarchy's attribute details do not fit its attributes");
      }
      auto& residuals = hierarchy->details[l].attribute_residuals;
      for (std::uint64_t k = 0; k < channels; ++k) residuals.push_back(read_doubles(in));
    }
  }
  return hierarchy;
}

std::string encode_version_state(const Model& model) {
  std::string out(kVersionMagic);
  const std::vector<Scalar>& factors = model.synthesis_options().band_factors;
  put_u64(out, factors.size());
  for (Scalar f : factors) {
    std::uint64_t bits = 0;
    std::memcpy(&bits, &f, 8);
    put_u64(out, bits);
  }
  put_u64(out, std::uint64_t(model.anchor_level()) + 1);
  bool attributes = false;
  for (int l = 0; l <= model.anchor_level(); ++l) {
    put_section(out, wire::encode_points(model.level(l), kLossless));
    attributes = attributes || model.level(l).has_attributes();
  }
  if (attributes) {
    for (int l = 0; l <= model.anchor_level(); ++l) {
      out += encode_attributes(model.level(l).attributes);
    }
    if (model.synthesis_options().scale_attributes) put_u64(out, kScaleAttributesTag);
  }
  return out;
}

std::string encode_input(const PointSet& input) {
  if (!input.has_attributes()) return wire::encode_points(input, kLossless);
  std::string out(kAttributedInputMagic);
  put_section(out, wire::encode_points(input, kLossless));
  out += encode_attributes(input.attributes);
  return out;
}

std::string encode_analysis(const AnalysisStats& stats) {
  v1::AnalysisSummary summary;
  wire::to_proto(stats, &summary);
  return summary.SerializeAsString();
}

AnalysisStats decode_analysis(const std::string& bytes) {
  v1::AnalysisSummary summary;
  if (!summary.ParseFromString(bytes)) throw StoreError("store: unreadable analysis statistics");
  return wire::analysis_stats(summary);
}

PointSet decode_input(const std::string& bytes) {
  if (bytes.substr(0, kAttributedInputMagic.size()) != kAttributedInputMagic) {
    return wire::decode_points(bytes);
  }
  Reader in(bytes, kAttributedInputMagic);
  PointSet out = wire::decode_points(in.section());
  out.attributes = read_attributes(in, out.size());
  return out;
}

PointSet input_slice(const PointSet& points, std::size_t first, std::size_t count) {
  PointSet out;
  const std::size_t end = std::min(points.size(), first + count);
  if (first >= end) return out;
  out.positions.assign(points.positions.begin() + std::ptrdiff_t(first),
                       points.positions.begin() + std::ptrdiff_t(end));
  if (points.has_normals()) {
    out.normals.assign(points.normals.begin() + std::ptrdiff_t(first),
                       points.normals.begin() + std::ptrdiff_t(end));
  }
  // Attributes too (issue 26): a chunk is a point set of its own.
  out.attributes = attribute_layout(points.attributes);
  for (std::size_t k = 0; k < points.attributes.size(); ++k) {
    const auto m = std::ptrdiff_t(points.attributes[k].components);
    const auto& values = points.attributes[k].values;
    out.attributes[k].values.assign(values.begin() + std::ptrdiff_t(first) * m,
                                    values.begin() + std::ptrdiff_t(end) * m);
  }
  return out;
}

Model decode_version_state(const std::string& bytes, std::shared_ptr<const Hierarchy> hierarchy,
                           SynthesisOptions synthesis) {
  Reader in(bytes, kVersionMagic);
  const std::uint64_t count = in.u64();
  if (count > 64) throw StoreError("store: a version with a bad band factor count");
  synthesis.band_factors.resize(count);
  for (Scalar& f : synthesis.band_factors) {
    const std::uint64_t bits = in.u64();
    std::memcpy(&f, &bits, 8);
  }
  const std::uint64_t levels = in.u64();
  if (levels < 1 || levels > 64) throw StoreError("store: a version with a bad level count");
  std::vector<PointSet> stored(levels);
  for (PointSet& level : stored) level = wire::decode_points(in.section());
  // The record says whether its factors scale attributes; `synthesis` may come from another
  // version of the hierarchy (assemble_version's `known`).
  synthesis.scale_attributes = false;
  if (!in.at_end()) {  // levels with attributes (issue 26)
    for (PointSet& level : stored) level.attributes = read_attributes(in, level.size());
    if (!in.at_end()) {
      if (in.u64() != kScaleAttributesTag) throw StoreError("store: a version with a bad tail");
      synthesis.scale_attributes = true;
      if (!in.at_end()) throw StoreError("store: a version with a bad tail");
    }
  }
  return Model::restored(std::move(hierarchy), std::move(synthesis), std::move(stored));
}

StoredVersion assemble_version(std::uint64_t version, std::uint64_t analysis_version,
                               const std::string& state, const std::string& structure,
                               const StoredVersion* known) {
  StoredVersion out;
  out.version = version;
  out.analysis_version = analysis_version;
  std::shared_ptr<const Hierarchy> hierarchy;
  SynthesisOptions synthesis;
  if (structure.empty()) {
    if (needs_structure(known, analysis_version)) {
      throw StoreError("store: version " + std::to_string(version) + " lost its analysis");
    }
    hierarchy = known->model->hierarchy_ptr();
    synthesis = known->model->synthesis_options();
  } else {
    hierarchy = decode_hierarchy(structure, &synthesis);
    synthesis.lazy_normals = true;  // as run_analysis makes its models (logic.cpp)
  }
  out.model = std::make_shared<const Model>(
      decode_version_state(state, std::move(hierarchy), std::move(synthesis)));
  return out;
}

VersionRecord encode_version_record(const Model& model, bool analysed,
                                    const AnalysisStats* analysis) {
  VersionRecord out;
  out.state = encode_version_state(model);
  out.analysed = analysed;
  if (analysed) out.structure = encode_hierarchy(model.hierarchy(), model.synthesis_options());
  out.has_analysis = analysis != nullptr;
  if (analysis != nullptr) out.analysis = encode_analysis(*analysis);
  return out;
}

void check_next_version(const std::string& id, bool exists, std::uint64_t latest,
                        std::uint64_t version) {
  if (!exists) throw StoreConflict("store: '" + id + "' was deleted", 0, true);
  if (latest + 1 != version) {
    throw StoreConflict("store: '" + id + "' is at version " + std::to_string(latest), latest,
                        false);
  }
}

std::string version_bytes_sql(std::string_view length, std::string_view row) {
  std::string out;
  const auto column = [&](std::string_view name) {
    out += length;
    out += '(';
    out += row;
    out += name;
    out += ')';
  };
  column("state");
  out += " + COALESCE(";
  column("structure");
  out += ", 0) + COALESCE(";
  column("analysis");
  out += ", 0)";
  return out;
}

bool needs_structure(const StoredVersion* known, std::uint64_t analysis_version) {
  return known == nullptr || !known->model || known->analysis_version != analysis_version;
}

std::optional<AnalysisStats> read_analysis(
    std::string_view record, const std::string& id,
    const std::function<std::string(std::string_view record, const std::string& what)>& open) {
  if (record.empty()) return std::nullopt;
  const std::string what = "the analysis statistics of '" + id + "'";
  std::string bytes;
  try {
    bytes = open(record, what);  // its errors name `what`
  } catch (const std::exception& e) {
    std::cerr << "mps-server: " << e.what() << "; its Info leaves them out\n";
    return std::nullopt;
  }
  try {
    return decode_analysis(bytes);
  } catch (const std::exception& e) {
    std::cerr << "mps-server: " << what << ": " << e.what() << "; its Info leaves them out\n";
    return std::nullopt;
  }
}

std::string reason_of(const std::exception& error) {
  std::string why = error.what();
  if (why.rfind("store: ", 0) == 0) why.erase(0, 7);
  return why;
}

}  // namespace mps::server
