#pragma once
// What every store backend says alike, whatever its SQL: the byte forms of the records it keeps,
// the checks put_version makes before it writes, what counts as a hierarchy's stored bytes and
// when a write goes over its tenant's quota. A backend (store.cpp: SQLite, store_postgres.cpp:
// PostgreSQL) keeps only its SQL and its locking.

#include <cstdint>
#include <exception>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <string_view>

#include "store.h"

namespace mps::server {

// --- the byte forms: lossless, so that a restored version synthesizes bit for bit what the
// saved one held ---------------------------------------------------------------------------------

std::string encode_hierarchy(const Hierarchy& hierarchy, const SynthesisOptions& synthesis);
std::shared_ptr<const Hierarchy> decode_hierarchy(const std::string& bytes,
                                                  SynthesisOptions* synthesis);
/// A version's own state: its band factors and levels 0..anchor (what edits changed).
std::string encode_version_state(const Model& model);
Model decode_version_state(const std::string& bytes, std::shared_ptr<const Hierarchy> hierarchy,
                           SynthesisOptions synthesis);
/// Analysis statistics as a store keeps them (a serialized v1::AnalysisSummary).
std::string encode_analysis(const AnalysisStats& stats);
AnalysisStats decode_analysis(const std::string& bytes);
/// A point set in the lossless byte form a store keeps inputs in.
std::string encode_input(const PointSet& input);
PointSet decode_input(const std::string& bytes);
/// Points first .. first + count of `points` (fewer at its end).
PointSet input_slice(const PointSet& points, std::size_t first, std::size_t count);

// --- put_version --------------------------------------------------------------------------------

/// The records of one version row, encoded before the backend takes its lock (encoding a large
/// hierarchy takes a while, and needs no database).
struct VersionRecord {
  std::string state;      ///< encode_version_state: always stored
  std::string structure;  ///< encode_hierarchy, only for a version an analysis made
  std::string analysis;   ///< encode_analysis, only when statistics came with it
  bool analysed = false;
  bool has_analysis = false;
};
VersionRecord encode_version_record(const Model& model, bool analysed,
                                    const AnalysisStats* analysis);

/// put_version's compare-and-set, once the backend has read (under its lock) whether `id` is
/// still stored and which version is its latest: StoreConflict unless `version` comes next.
void check_next_version(const std::string& id, bool exists, std::uint64_t latest,
                        std::uint64_t version);

/// The oldest version kept once `newest` is the latest and `keep` are kept (1 while newest <=
/// keep).
inline std::uint64_t oldest_kept_version(std::uint64_t newest, std::uint64_t keep) {
  return keep > 0 && newest > keep ? newest - keep + 1 : 1;
}
/// Whether put_version of `version` prunes older versions (then up to oldest_kept_version).
inline bool prunes_versions(std::uint64_t version, std::uint64_t keep) {
  return keep > 0 && version > keep;
}

// --- stored bytes and the quota -----------------------------------------------------------------

/// The SQL sum of one version row's bytes, the same columns in every backend: its state, its
/// structure and its statistics (NULL counts 0). `length` is the backend's byte length function
/// ("length", "octet_length"), `row` a table alias with its dot ("v.") or empty.
std::string version_bytes_sql(std::string_view length, std::string_view row);

/// Inside a write's transaction, after its rows are in: QuotaExceeded (the transaction then rolls
/// back) when the tenant went over its quota and grew. `after` (the backend's count of the
/// tenant's bytes now) is asked only when there is a quota.
template <typename CountBytes>
void check_quota(const ByteQuota& quota, std::uint64_t before, CountBytes&& after) {
  if (quota.max_bytes == 0) return;
  const std::uint64_t now = after();
  if (now > quota.max_bytes && now > before) throw QuotaExceeded(before, now);
}

// --- load_version -------------------------------------------------------------------------------

/// Whether load_version must read and decode the structure of `analysis_version`: unless `known`
/// (a version already in memory) reads the same analysis, whose hierarchy it then shares.
bool needs_structure(const StoredVersion* known, std::uint64_t analysis_version);

/// The statistics stored with an analysis, from `record` (empty: none) as `open` (the backend's
/// reading of its record: unsealing, or none) gives its bytes; damaged ones are dropped with a
/// note (they describe the analysis, serving it does not need them).
std::optional<AnalysisStats> read_analysis(
    std::string_view record, const std::string& id,
    const std::function<std::string(std::string_view record, const std::string& what)>& open);

/// A store error's message without its "store: " prefix, to be said inside another.
std::string reason_of(const std::exception& error);

/// load_version's last step in every backend: version `version` from its state and the structure
/// of the analysis it reads (`structure`, or, when that is empty, `known`'s hierarchy).
StoredVersion assemble_version(std::uint64_t version, std::uint64_t analysis_version,
                               const std::string& state, const std::string& structure,
                               const StoredVersion* known);

}  // namespace mps::server
