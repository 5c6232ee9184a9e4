#include "auth.h"

#include <arpa/inet.h>
#include <openssl/crypto.h>
#include <openssl/evp.h>

#include <algorithm>
#include <fstream>
#include <iterator>
#include <stdexcept>
#include <utility>

#include "registry.h"

namespace mps::server {
namespace {

// The role each RPC of mps.v1.Mps needs: one line per RPC. Edit covers deformations and band
// scaling alike. A method missing here is refused to everyone (required_role answers nullopt),
// and the security tests check that every method of the service descriptor has its line.
struct RpcRole {
  std::string_view method;
  Role role;
};
// clang-format off
constexpr RpcRole kRpcRoles[] = {
    {"Upload",       Role::kEditor},
    {"Analyze",      Role::kEditor},
    {"StreamLevels", Role::kReader},
    {"Edit",         Role::kEditor},
    {"GetInfo",      Role::kReader},
    {"List",         Role::kReader},
    {"Delete",       Role::kEditor},
    {"Revert",       Role::kEditor},
    {"ExportLevel",  Role::kReader},
    {"AddPoints",    Role::kEditor},
    {"ErasePoints",  Role::kEditor},
};
// clang-format on

bool permits(Role have, Role need) { return have == Role::kEditor || need == Role::kReader; }

ServiceError unauthenticated(const std::string& why) {
  v1::ErrorInfo info;
  info.set_reason(v1::ErrorInfo::AUTHENTICATION_REQUIRED);
  return ServiceError(grpc::StatusCode::UNAUTHENTICATED,
                      why +
                          "; every call needs the metadata 'authorization: Bearer TOKEN' with "
                          "a token of the server's --tokens file",
                      std::move(info));
}

std::array<unsigned char, 32> sha256(std::string_view bytes) {
  std::array<unsigned char, 32> out{};
  unsigned int size = 0;
  if (EVP_Digest(bytes.data(), bytes.size(), out.data(), &size, EVP_sha256(), nullptr) != 1 ||
      size != out.size()) {
    throw std::runtime_error("auth: SHA-256 failed");
  }
  return out;
}

bool printable(char c) { return c > ' ' && c <= '~'; }

bool tenant_char(char c) {
  return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '.' ||
         c == '_' || c == '-';
}

std::vector<std::string_view> fields(std::string_view line) {
  std::vector<std::string_view> out;
  std::size_t at = 0;
  while (at < line.size()) {
    const std::size_t start = line.find_first_not_of(" \t", at);
    if (start == std::string_view::npos) break;
    const std::size_t end = std::min(line.find_first_of(" \t", start), line.size());
    out.push_back(line.substr(start, end - start));
    at = end;
  }
  return out;
}

}  // namespace

std::optional<Role> required_role(std::string_view method) {
  for (const RpcRole& r : kRpcRoles) {
    if (r.method == method) return r.role;
  }
  return std::nullopt;
}

TokenTable TokenTable::parse(std::string_view text) {
  TokenTable table;
  std::vector<std::size_t> lines;  // the line of each entry, for a duplicate's message
  std::size_t number = 0;
  std::size_t at = 0;
  while (at < text.size()) {
    const std::size_t end = std::min(text.find('\n', at), text.size());
    std::string_view line = text.substr(at, end - at);
    at = end + 1;
    ++number;
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    const std::string where = "line " + std::to_string(number) + ": ";
    // No field is ever quoted: a line written out of order may hold a token anywhere.
    for (const char c : line) {
      if (c != ' ' && c != '\t' && !printable(c)) {
        throw std::invalid_argument(where + "a control or non-ASCII character");
      }
    }
    const std::vector<std::string_view> f = fields(line);
    if (f.empty() || f[0][0] == '#') continue;
    if (f.size() != 3) {
      throw std::invalid_argument(where + "expected TOKEN TENANT ROLE, found " +
                                  std::to_string(f.size()) + " fields");
    }
    const std::string_view token = f[0], tenant = f[1], role = f[2];
    if (token.size() < kMinTokenBytes || token.size() > kMaxTokenBytes) {
      throw std::invalid_argument(where + "a token must have " + std::to_string(kMinTokenBytes) +
                                  " to " + std::to_string(kMaxTokenBytes) +
                                  " characters (openssl rand -hex 32 makes one)");
    }
    if (tenant.size() > 64 || !std::all_of(tenant.begin(), tenant.end(), tenant_char)) {
      throw std::invalid_argument(where + "a tenant is 1 to 64 of A-Z a-z 0-9 . _ -");
    }
    Entry entry;
    if (role == "reader") {
      entry.caller.role = Role::kReader;
    } else if (role == "editor") {
      entry.caller.role = Role::kEditor;
    } else {
      throw std::invalid_argument(where + "unknown role: the role is reader or editor");
    }
    entry.caller.tenant = std::string(tenant);
    entry.digest = sha256(token);
    for (std::size_t i = 0; i < table.entries_.size(); ++i) {
      if (table.entries_[i].digest == entry.digest) {
        throw std::invalid_argument(where + "the same token as line " + std::to_string(lines[i]));
      }
    }
    table.entries_.push_back(std::move(entry));
    lines.push_back(number);
  }
  if (table.entries_.empty())
    throw std::invalid_argument("no tokens (one TOKEN TENANT ROLE a line)");
  return table;
}

TokenTable TokenTable::load(const std::string& path) {
  constexpr std::size_t kMaxFileBytes = std::size_t(16) << 20;
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::invalid_argument("--tokens: cannot read " + path);
  std::string text;
  char buffer[65536];
  while (in.read(buffer, sizeof buffer) || in.gcount() > 0) {
    text.append(buffer, std::size_t(in.gcount()));
    if (text.size() > kMaxFileBytes) {
      throw std::invalid_argument("--tokens: " + path + " is over 16 MiB");
    }
  }
  if (in.bad()) throw std::invalid_argument("--tokens: cannot read " + path);
  try {
    return parse(text);
  } catch (const std::invalid_argument& e) {
    throw std::invalid_argument("--tokens " + path + ": " + e.what());
  }
}

Caller TokenTable::authenticate(const std::vector<std::string_view>& authorization) const {
  if (authorization.empty()) throw unauthenticated("the call carries no authorization");
  if (authorization.size() > 1) {
    throw unauthenticated("the call carries " + std::to_string(authorization.size()) +
                          " authorization values; exactly one is accepted");
  }
  const std::string_view value = authorization.front();
  if (value.size() > kMaxAuthorizationBytes) {
    throw unauthenticated("the authorization value is longer than " +
                          std::to_string(kMaxAuthorizationBytes) + " bytes");
  }
  // RFC 6750: "Bearer" 1*SP token; the scheme is case-insensitive (RFC 9110).
  constexpr std::string_view kScheme = "bearer";
  bool bearer = value.size() > kScheme.size() && value[kScheme.size()] == ' ';
  for (std::size_t i = 0; bearer && i < kScheme.size(); ++i) {
    bearer = (value[i] | 0x20) == kScheme[i];
  }
  if (!bearer) throw unauthenticated("the authorization is not a Bearer token");
  std::string_view token = value.substr(kScheme.size());
  token.remove_prefix(std::min(token.find_first_not_of(' '), token.size()));
  if (token.empty() || !std::all_of(token.begin(), token.end(), printable)) {
    throw unauthenticated("the Bearer token is empty or not printable ASCII");
  }
  // Every entry is compared, without an early exit, digest against digest (CRYPTO_memcmp takes
  // the same time whatever the bytes): the time taken says nothing about the tokens held.
  const Digest presented = sha256(token);
  const Entry* found = nullptr;
  for (const Entry& entry : entries_) {
    const bool same = CRYPTO_memcmp(entry.digest.data(), presented.data(), presented.size()) == 0;
    found = same ? &entry : found;
  }
  if (found == nullptr) throw unauthenticated("the Bearer token is not known to this server");
  return found->caller;
}

Caller Access::admit(std::string_view method,
                     const std::vector<std::string_view>& authorization) const {
  const Caller caller = tokens_ ? tokens_->authenticate(authorization) : Caller{};
  const std::optional<Role> need = required_role(method);
  if (!need) {
    throw ServiceError(grpc::StatusCode::PERMISSION_DENIED,
                       "method " + std::string(method) + " has no role in the server's table");
  }
  if (!permits(caller.role, *need)) {
    v1::ErrorInfo info;
    info.set_reason(v1::ErrorInfo::ROLE_NOT_PERMITTED);
    throw ServiceError(grpc::StatusCode::PERMISSION_DENIED,
                       std::string(method) + " needs the editor role; this token's role is reader",
                       std::move(info));
  }
  return caller;
}

bool loopback_host(std::string_view host) {
  if (host == "localhost") return true;
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') {
    host = host.substr(1, host.size() - 2);
  }
  const std::string text(host);
  in_addr v4{};
  if (inet_pton(AF_INET, text.c_str(), &v4) == 1) {
    return (ntohl(v4.s_addr) >> 24) == 127;
  }
  in6_addr v6{};
  if (inet_pton(AF_INET6, text.c_str(), &v6) == 1) {
    if (IN6_IS_ADDR_LOOPBACK(&v6)) return true;
    return IN6_IS_ADDR_V4MAPPED(&v6) && v6.s6_addr[12] == 127;
  }
  return false;
}

}  // namespace mps::server
