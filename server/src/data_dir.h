#pragma once
// The server's data directory: where the default store (an SQLite file) lives when --store is not
// given, so that a server started with no options keeps what it was given across a restart.

#include <string>

namespace mps::server {

/// $MPS_SERVER_DATA_DIR, else ${XDG_DATA_HOME:-$HOME/.local/share}/mps. std::invalid_argument
/// when none of them is set. (Not $MPS_DATA_DIR: that names the folder of scans mps-bench reads.)
std::string default_data_dir();

/// A data directory held by this process: created (mode 0700) if absent, and locked (flock on
/// DIR/mps.lock, which holds the holder's pid) until destroyed, so that a second server on the
/// same directory refuses to start instead of writing beside the first.
class DataDir {
 public:
  /// std::runtime_error, naming the folder (and the pid holding it), if it cannot be created or
  /// another process holds it.
  explicit DataDir(std::string path);
  ~DataDir();
  DataDir(const DataDir&) = delete;
  DataDir& operator=(const DataDir&) = delete;

  const std::string& path() const { return path_; }
  /// The store's file: DIR/mps.db.
  std::string store_path() const { return path_ + "/mps.db"; }

 private:
  std::string path_;
  int lock_fd_ = -1;
};

}  // namespace mps::server
