#pragma once
// End-to-end harness: starts mps-server as a child process on a free loopback port, runs the mps
// client binary with captured output, and parses its --json output.

#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <memory>
#include <stdexcept>
#include <string>
#include <thread>
#include <variant>
#include <vector>

extern char** environ;

namespace mps::test {

// --- a small JSON reader (objects, arrays, numbers, strings, booleans, null) ------------------

class JsonValue {
 public:
  using Object = std::map<std::string, JsonValue>;
  using Array = std::vector<JsonValue>;

  bool is_null() const { return std::holds_alternative<std::nullptr_t>(v_); }
  double num() const { return std::get<double>(v_); }
  long long integer() const { return static_cast<long long>(num()); }
  const std::string& str() const { return std::get<std::string>(v_); }
  bool boolean() const { return std::get<bool>(v_); }
  const Array& arr() const { return std::get<Array>(v_); }
  const Object& obj() const { return std::get<Object>(v_); }
  bool has(const std::string& key) const {
    return std::holds_alternative<Object>(v_) && obj().count(key) > 0;
  }
  const JsonValue& operator[](const std::string& key) const {
    const auto it = obj().find(key);
    if (it == obj().end()) throw std::runtime_error("json: no key '" + key + "'");
    return it->second;
  }
  const JsonValue& operator[](std::size_t i) const { return arr().at(i); }
  std::size_t size() const { return arr().size(); }

  static JsonValue parse(const std::string& text) {
    std::size_t pos = 0;
    JsonValue v = parse_value(text, pos);
    skip(text, pos);
    if (pos != text.size()) throw std::runtime_error("json: trailing characters in: " + text);
    return v;
  }

 private:
  static void skip(const std::string& s, std::size_t& p) {
    while (p < s.size() && std::isspace(static_cast<unsigned char>(s[p]))) ++p;
  }
  static std::string parse_string(const std::string& s, std::size_t& p) {
    std::string out;
    ++p;  // opening quote
    while (p < s.size() && s[p] != '"') {
      if (s[p] == '\\') {
        ++p;
        switch (s.at(p)) {
          case 'n': out += '\n'; break;
          case 't': out += '\t'; break;
          case 'r': out += '\r'; break;
          case 'u': out += '?'; p += 4; break;
          default: out += s[p];
        }
        ++p;
      } else {
        out += s[p++];
      }
    }
    ++p;
    return out;
  }
  static JsonValue parse_value(const std::string& s, std::size_t& p) {
    skip(s, p);
    if (p >= s.size()) throw std::runtime_error("json: unexpected end");
    JsonValue v;
    const char c = s[p];
    if (c == '{') {
      Object o;
      ++p;
      skip(s, p);
      if (s.at(p) == '}') { ++p; v.v_ = o; return v; }
      for (;;) {
        skip(s, p);
        std::string key = parse_string(s, p);
        skip(s, p);
        if (s.at(p++) != ':') throw std::runtime_error("json: expected ':'");
        o[key] = parse_value(s, p);
        skip(s, p);
        if (s.at(p) == ',') { ++p; continue; }
        if (s.at(p++) != '}') throw std::runtime_error("json: expected '}'");
        break;
      }
      v.v_ = std::move(o);
    } else if (c == '[') {
      Array a;
      ++p;
      skip(s, p);
      if (s.at(p) == ']') { ++p; v.v_ = a; return v; }
      for (;;) {
        a.push_back(parse_value(s, p));
        skip(s, p);
        if (s.at(p) == ',') { ++p; continue; }
        if (s.at(p++) != ']') throw std::runtime_error("json: expected ']'");
        break;
      }
      v.v_ = std::move(a);
    } else if (c == '"') {
      v.v_ = parse_string(s, p);
    } else if (s.compare(p, 4, "true") == 0) {
      v.v_ = true; p += 4;
    } else if (s.compare(p, 5, "false") == 0) {
      v.v_ = false; p += 5;
    } else if (s.compare(p, 4, "null") == 0) {
      v.v_ = nullptr; p += 4;
    } else {
      std::size_t used = 0;
      v.v_ = std::stod(s.substr(p), &used);
      p += used;
    }
    return v;
  }
  std::variant<std::nullptr_t, bool, double, std::string, Object, Array> v_ = nullptr;
};

// --- processes --------------------------------------------------------------------------------

inline std::string slurp(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
}

/// A child process with stdout and stderr redirected to files.
class Child {
 public:
  /// `environment` (NAME=VALUE) is added to this process's own.
  Child(const std::vector<std::string>& argv, const std::string& out_path,
        const std::string& err_path, const std::vector<std::string>& environment = {})
      : out_path_(out_path), err_path_(err_path) {
    posix_spawn_file_actions_t actions;
    posix_spawn_file_actions_init(&actions);
    posix_spawn_file_actions_addopen(&actions, 1, out_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC,
                                     0644);
    posix_spawn_file_actions_addopen(&actions, 2, err_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC,
                                     0644);
    std::vector<char*> args;
    for (const std::string& a : argv) args.push_back(const_cast<char*>(a.c_str()));
    args.push_back(nullptr);
    std::vector<char*> env;
    for (char** e = environ; *e != nullptr; ++e) env.push_back(*e);
    for (const std::string& e : environment) env.push_back(const_cast<char*>(e.c_str()));
    env.push_back(nullptr);
    if (posix_spawn(&pid_, args[0], &actions, nullptr, args.data(), env.data()) != 0) {
      posix_spawn_file_actions_destroy(&actions);
      throw std::runtime_error("cannot start " + argv[0]);
    }
    posix_spawn_file_actions_destroy(&actions);
  }
  Child(const Child&) = delete;
  Child& operator=(const Child&) = delete;
  ~Child() {
    if (pid_ > 0) {
      kill(pid_, SIGKILL);
      waitpid(pid_, nullptr, 0);
    }
  }

  /// Waits for the exit; returns the exit status (128 + signal if killed).
  int wait() {
    int status = 0;
    waitpid(pid_, &status, 0);
    pid_ = -1;
    return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  }
  /// Waits up to `timeout`; -1 if still running.
  int wait_for(std::chrono::milliseconds timeout) {
    const auto end = std::chrono::steady_clock::now() + timeout;
    while (std::chrono::steady_clock::now() < end) {
      int status = 0;
      const pid_t r = waitpid(pid_, &status, WNOHANG);
      if (r == pid_) {
        pid_ = -1;
        return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    return -1;
  }
  void signal(int sig) const { kill(pid_, sig); }
  pid_t pid() const { return pid_; }
  std::string out() const { return slurp(out_path_); }
  std::string err() const { return slurp(err_path_); }

 private:
  pid_t pid_ = -1;
  std::string out_path_, err_path_;
};

struct Result {
  int code = -1;
  std::string out;
  std::string err;
  JsonValue json() const { return JsonValue::parse(out); }
};

/// A per-test scratch folder.
/// The peak resident memory of a process, in bytes (VmHWM of /proc/PID/status; 0 if unreadable).
inline std::size_t peak_rss(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(in, line)) {
    if (line.rfind("VmHWM:", 0) == 0) return std::stoull(line.substr(6)) * 1024;
  }
  return 0;
}

inline std::filesystem::path scratch_dir(const std::string& name) {
  const auto dir = std::filesystem::temp_directory_path() /
                   ("mps-service-" + std::to_string(getpid()) + "-" + name);
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir;
}

/// `args` of mps-server with `--store memory` added unless they name a store or a data directory:
/// a test's server never writes to (or locks) the user's default data directory.
inline std::vector<std::string> with_own_store(std::vector<std::string> args) {
  for (const std::string& a : args) {
    if (a == "--store" || a == "--data-dir" || a.rfind("--store=", 0) == 0 ||
        a.rfind("--data-dir=", 0) == 0) {
      return args;
    }
  }
  args.push_back("--store");
  args.push_back("memory");
  return args;
}

/// `args` of mps-server with `--prepare-streams none` added unless they name it: a test's server
/// encodes in the background only where the test asks, so that nothing beside the test's own calls
/// holds the memory budget or fills the payload cache (the preparer's own tests turn it on).
inline std::vector<std::string> without_preparation(std::vector<std::string> args) {
  for (const std::string& a : args) {
    if (a == "--prepare-streams" || a.rfind("--prepare-streams=", 0) == 0) return args;
  }
  args.push_back("--prepare-streams");
  args.push_back("none");
  return args;
}

/// mps-server on 127.0.0.1, port 0; the address is read from its first stdout line. Without a
/// --store or --data-dir in `extra`, it holds its hierarchies in memory (with_own_store), unless
/// `default_store` asks for the server's default (the data directory its environment names).
/// It prepares no streams unless `extra` names --prepare-streams (without_preparation).
class Server {
 public:
  /// `environment` (NAME=VALUE) is added to the server's: MPS_FAULT_POINTS=... for instance.
  explicit Server(const std::filesystem::path& dir, std::vector<std::string> extra = {},
                  const std::string& tag = "server", bool default_store = false,
                  const std::vector<std::string>& environment = {}) {
    std::vector<std::string> argv = {MPS_SERVER_BIN, "--listen", "127.0.0.1:0"};
    if (!default_store) extra = with_own_store(std::move(extra));
    extra = without_preparation(std::move(extra));
    argv.insert(argv.end(), extra.begin(), extra.end());
    out_ = (dir / (tag + ".out")).string();
    child_ = std::make_unique<Child>(argv, out_, (dir / (tag + ".err")).string(), environment);
    const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(20);
    while (std::chrono::steady_clock::now() < end) {
      const std::string text = slurp(out_);
      const auto nl = text.find('\n');
      if (nl != std::string::npos) {
        const std::string line = text.substr(0, nl);
        const std::string prefix = "listening on ";
        if (line.rfind(prefix, 0) != 0) throw std::runtime_error("server said: " + line);
        address_ = line.substr(prefix.size());
        return;
      }
      if (child_->wait_for(std::chrono::milliseconds(20)) >= 0) {
        throw std::runtime_error("mps-server exited: " + child_->err());
      }
    }
    throw std::runtime_error("mps-server did not report its port");
  }
  const std::string& address() const { return address_; }
  Child& process() { return *child_; }
  /// SIGTERM, then the exit status (-1 if it did not stop within `timeout`).
  int stop(std::chrono::milliseconds timeout = std::chrono::seconds(10)) {
    child_->signal(SIGTERM);
    return child_->wait_for(timeout);
  }

 private:
  std::string out_;
  std::string address_;
  std::unique_ptr<Child> child_;
};

/// Runs the client against `server` with --json, waits, captures output. `options` go before
/// the subcommand on every run (--token T, --ca FILE ...).
class Client {
 public:
  Client(const Server& server, std::filesystem::path dir, std::vector<std::string> options = {})
      : address_(server.address()), dir_(std::move(dir)), options_(std::move(options)) {}
  /// A client of any address (a replica, a proxy); `tag` keeps its output files apart from other
  /// clients' in the same folder.
  Client(std::string address, std::filesystem::path dir, std::string tag,
         std::vector<std::string> options = {})
      : address_(std::move(address)),
        dir_(std::move(dir)),
        options_(std::move(options)),
        tag_(std::move(tag) + "-") {}

  std::unique_ptr<Child> start(const std::vector<std::string>& args, bool json = true) {
    std::vector<std::string> argv = {MPS_CLIENT_BIN, "--server", address_, "--timeout", "60"};
    argv.insert(argv.end(), options_.begin(), options_.end());
    if (json) argv.push_back("--json");
    argv.insert(argv.end(), args.begin(), args.end());
    const std::string stem = (dir_ / ("client-" + tag_ + std::to_string(next_++))).string();
    return std::make_unique<Child>(argv, stem + ".out", stem + ".err");
  }
  Result run(const std::vector<std::string>& args, bool json = true) {
    auto child = start(args, json);
    Result r;
    r.code = child->wait();
    r.out = child->out();
    r.err = child->err();
    return r;
  }
  /// Runs and requires success; returns the parsed JSON.
  JsonValue ok(const std::vector<std::string>& args) {
    const Result r = run(args);
    if (r.code != 0) {
      std::string joined;
      for (const auto& a : args) joined += a + " ";
      throw std::runtime_error("mps " + joined + "failed (" + std::to_string(r.code) +
                               "): " + r.err);
    }
    return r.json();
  }

 private:
  std::string address_;
  std::filesystem::path dir_;
  std::vector<std::string> options_;
  std::string tag_;
  int next_ = 0;
};

}  // namespace mps::test
