#pragma once
// Durable hierarchies: what the registry writes before it acknowledges a change, and reads back
// after a restart. A small interface, so that a second backend (PostgreSQL, say) needs no change
// to the registry or the RPC code; open_store() picks one by the --store URL's scheme.

#include <cstdint>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "mps/editing.h"

namespace mps::server {

/// A store failed (disk full, corrupt file): the change it was asked to keep did not happen.
class StoreError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// One hierarchy as a store lists it at start (its data is read later, on first use).
struct StoredEntry {
  std::string id;
  std::string name;
  std::uint64_t order = 0;    ///< creation order; ids are "h" + order
  std::uint64_t version = 0;  ///< latest stored version (0: not analysed)
  std::string tenant;         ///< the owner (kDefaultTenant for hierarchies stored before owners)
};

/// A stored version: the hierarchy it reads (its analysis) and its own state.
struct StoredVersion {
  std::uint64_t version = 0;
  std::shared_ptr<const Model> model;
  /// The version whose analysis `model` reads (the row that holds its structure): two versions
  /// with the same one share a hierarchy.
  std::uint64_t analysis_version = 0;
};

class Store {
 public:
  virtual ~Store() = default;

  /// Every hierarchy held, in creation order.
  virtual std::vector<StoredEntry> list() = 0;
  /// The highest order ever handed out (deleted ones included), so ids are never reused.
  virtual std::uint64_t last_order() = 0;

  /// Each write is durable when it returns (it throws StoreError otherwise, having changed nothing).
  virtual void put_input(const StoredEntry& entry, const PointSet& input) = 0;
  /// `analysed` says whether `model`'s hierarchy is new (an analysis, or a revert to an older
  /// analysis) rather than the previous version's (an edit), so that an edit stores only its own
  /// state. Versions older than the newest `keep_versions` are dropped in the same transaction
  /// (the structure they share with a kept version stays).
  virtual void put_version(const std::string& id, std::uint64_t version, const Model& model,
                           bool analysed, std::uint64_t keep_versions) = 0;
  virtual void remove(const std::string& id) = 0;

  virtual PointSet load_input(const std::string& id) = 0;
  /// The versions held, oldest first (empty before analysis).
  virtual std::vector<std::uint64_t> versions(const std::string& id) = 0;
  /// One held version (0: the latest), or nullopt when it is not held. With `known` (a version
  /// already in memory), a version of the same analysis shares its hierarchy instead of decoding
  /// another copy.
  virtual std::optional<StoredVersion> load_version(const std::string& id,
                                                    std::uint64_t version,
                                                    const StoredVersion* known = nullptr) = 0;
};

/// "sqlite:PATH": an embedded SQLite database (WAL, synchronous=FULL), created if absent.
/// Throws std::invalid_argument for an unknown scheme, StoreError if it cannot open.
std::unique_ptr<Store> open_store(const std::string& url);

/// The byte forms a store keeps (independent of the backend): lossless, so that a restored
/// version synthesizes bit for bit what the saved one held.
std::string encode_hierarchy(const Hierarchy& hierarchy, const SynthesisOptions& synthesis);
std::shared_ptr<const Hierarchy> decode_hierarchy(const std::string& bytes,
                                                  SynthesisOptions* synthesis);
/// A version's own state: its band factors and levels 0..anchor (what edits changed).
std::string encode_version_state(const Model& model);
Model decode_version_state(const std::string& bytes, std::shared_ptr<const Hierarchy> hierarchy,
                           SynthesisOptions synthesis);

}  // namespace mps::server
