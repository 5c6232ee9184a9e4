#pragma once
// Who may call what: bearer tokens read from mps-server's --tokens file, each naming a tenant and
// a role, and the one table of the role each RPC needs. Nothing here reads gRPC metadata: the
// service passes the values of a call's `authorization` header, so tests feed every hostile
// header straight in. What the registry and the logic layer receive is a Caller (a tenant).

#include <array>
#include <cstddef>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace mps::server {

/// The tenant of every caller when the server runs without --tokens, and the owner of the
/// hierarchies a store kept from before hierarchies had owners.
inline constexpr std::string_view kDefaultTenant = "default";

/// reader: the RPCs that read (GetInfo, List, StreamLevels, ExportLevel); editor: every RPC.
enum class Role { kReader, kEditor };

/// The caller of one call, as the layers below the service see it.
struct Caller {
  std::string tenant{kDefaultTenant};
  Role role = Role::kEditor;
};

/// The role an RPC of mps.v1.Mps needs, by its method name ("Upload"); nullopt for a name the
/// table lacks (nobody may call it: a new RPC is refused until it has its line in auth.cpp).
std::optional<Role> required_role(std::string_view method);

/// Longest authorization value read; a longer one is refused unread.
inline constexpr std::size_t kMaxAuthorizationBytes = 4096;

/// Token lengths the tokens file accepts (printable ASCII, no spaces).
inline constexpr std::size_t kMinTokenBytes = 16;
inline constexpr std::size_t kMaxTokenBytes = 1024;

/// The tokens of a --tokens file, kept as SHA-256 digests (the tokens themselves are not held).
class TokenTable {
 public:
  /// Parses a tokens file: one `TOKEN TENANT ROLE` a line, fields separated by spaces or tabs;
  /// blank lines and lines starting with `#` are skipped. TOKEN: kMinTokenBytes..kMaxTokenBytes
  /// printable ASCII characters; TENANT: 1..64 of [A-Za-z0-9._-]; ROLE: `reader` or `editor`.
  /// Throws std::invalid_argument naming the line (never quoting it: it may hold a token) for a
  /// malformed line, an unknown role, a token given twice, or a file without tokens.
  static TokenTable parse(std::string_view text);
  /// Reads and parses `path`: std::invalid_argument naming the file if it cannot be read, is over
  /// 16 MiB, or does not parse.
  static TokenTable load(const std::string& path);

  std::size_t size() const { return entries_.size(); }

  /// The caller named by `authorization`, every value of the call's authorization metadata: it
  /// must be exactly one value, `Bearer TOKEN` (the scheme in any case, one or more spaces), with
  /// a token of the table. Anything else (none, several, another scheme, over
  /// kMaxAuthorizationBytes, non-ASCII, an unknown token) throws ServiceError UNAUTHENTICATED,
  /// whose message never quotes the value. Every entry is compared, digest against digest in
  /// constant time, so the time taken does not depend on which token matches or how much of it.
  Caller authenticate(const std::vector<std::string_view>& authorization) const;

 private:
  using Digest = std::array<unsigned char, 32>;
  struct Entry {
    Digest digest;
    Caller caller;
  };
  std::vector<Entry> entries_;
};

/// What the service asks of every call before it reads the request.
class Access {
 public:
  /// Without a table every caller is the default tenant's editor (the server without --tokens).
  explicit Access(std::shared_ptr<const TokenTable> tokens = nullptr)
      : tokens_(std::move(tokens)) {}
  bool enabled() const { return tokens_ != nullptr; }

  /// The caller of a call of `method` carrying `authorization` (see TokenTable::authenticate):
  /// UNAUTHENTICATED without a valid token, PERMISSION_DENIED when the caller's role may not call
  /// `method` (ServiceError).
  Caller admit(std::string_view method, const std::vector<std::string_view>& authorization) const;

 private:
  std::shared_ptr<const TokenTable> tokens_;
};

/// Whether a --listen host reaches this machine only: 127.0.0.0/8, ::1 (bracketed or not, or
/// IPv4-mapped 127/8) or `localhost`. Anything else, a name or a wildcard, is not.
bool loopback_host(std::string_view host);

}  // namespace mps::server
