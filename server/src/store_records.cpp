// The records every store backend keeps, and the checks and counts they share (store_records.h).

#include "store_records.h"

#include <cstring>
#include <iostream>
#include <string_view>
#include <utility>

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
constexpr std::string_view kVersionMagic = "MPSV1";

const wire::PointEncoding kLossless{.precision = wire::Precision::kFloat64};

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
  for (int l = 0; l <= model.anchor_level(); ++l) {
    put_section(out, wire::encode_points(model.level(l), kLossless));
  }
  return out;
}

std::string encode_input(const PointSet& input) { return wire::encode_points(input, kLossless); }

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

PointSet decode_input(const std::string& bytes) { return wire::decode_points(bytes); }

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
