#include "data_dir.h"

#include <fcntl.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <stdexcept>
#include <string>

namespace mps::server {

std::string default_data_dir() {
  const auto set = [](const char* name) {
    const char* value = std::getenv(name);
    return value != nullptr && *value != '\0' ? std::string(value) : std::string();
  };
  if (std::string dir = set("MPS_SERVER_DATA_DIR"); !dir.empty()) return dir;
  if (std::string xdg = set("XDG_DATA_HOME"); !xdg.empty()) return xdg + "/mps";
  if (std::string home = set("HOME"); !home.empty()) return home + "/.local/share/mps";
  throw std::invalid_argument(
      "no data directory: set --data-dir, $MPS_SERVER_DATA_DIR or $HOME (or give --store)");
}

DataDir::DataDir(std::string path) : path_(std::move(path)) {
  namespace fs = std::filesystem;
  std::error_code error;
  if (!fs::exists(path_, error)) {
    // Its parents as the umask makes them; the folder itself readable by its owner alone.
    fs::create_directories(path_, error);
    if (error) {
      throw std::runtime_error("cannot create the data directory " + path_ + ": " +
                               error.message());
    }
    ::chmod(path_.c_str(), 0700);
  } else if (!fs::is_directory(path_, error)) {
    throw std::runtime_error("the data directory " + path_ + " is not a folder");
  }
  const std::string lock = path_ + "/mps.lock";
  lock_fd_ = ::open(lock.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0600);
  if (lock_fd_ < 0) {
    throw std::runtime_error("cannot open " + lock + ": " + std::strerror(errno));
  }
  if (::flock(lock_fd_, LOCK_EX | LOCK_NB) != 0) {
    const int why = errno;
    char pid[32] = {};
    const ssize_t n = ::pread(lock_fd_, pid, sizeof pid - 1, 0);
    ::close(lock_fd_);
    lock_fd_ = -1;
    std::string holder = n > 0 ? std::string(pid, std::size_t(n)) : std::string();
    while (!holder.empty() && (holder.back() == '\n' || holder.back() == ' ')) holder.pop_back();
    if (why == EWOULDBLOCK) {
      throw std::runtime_error("the data directory " + path_ + " is in use by another mps-server" +
                               (holder.empty() ? std::string() : " (pid " + holder + ")") +
                               "; stop it, or give this one another --data-dir");
    }
    throw std::runtime_error("cannot lock " + lock + ": " + std::strerror(why));
  }
  // The holder's pid, for the message a second server prints.
  const std::string pid = std::to_string(::getpid()) + "\n";
  if (::ftruncate(lock_fd_, 0) == 0) {
    [[maybe_unused]] const ssize_t written = ::pwrite(lock_fd_, pid.data(), pid.size(), 0);
  }
}

DataDir::~DataDir() {
  if (lock_fd_ >= 0) ::close(lock_fd_);
}

}  // namespace mps::server
