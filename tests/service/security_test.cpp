// Issue 17 §2: TLS, bearer tokens, roles and tenants. The token table, the role table and the
// store's migration without a network; the rest against a real mps-server on loopback, through
// the mps CLI and through gRPC stubs that send what the CLI never would. Certificates are made
// here with openssl (a throwaway CA, a server certificate for 127.0.0.1 and localhost, client
// certificates); nothing private is committed.

#include <arpa/inet.h>
#include <google/protobuf/descriptor.h>
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <sqlite3.h>
#include <stdlib.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <future>
#include <memory>
#include <optional>
#include <set>
#include <string>
#include <vector>

#include "auth.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "harness.h"
#include "logic.h"
#include "mps/v1/mps.grpc.pb.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "registry.h"
#include "shapes.h"
#include "store.h"

namespace mps::test {
namespace {

namespace fs = std::filesystem;
using server::Caller;
using server::Role;
using server::TokenTable;

// --- tokens ----------------------------------------------------------------------------------

constexpr const char* kAliceEditor = "alice-editor-token-0001";
constexpr const char* kAliceReader = "alice-reader-token-0002";
constexpr const char* kBobEditor = "bob-editor-token-000003";
constexpr const char* kBobReader = "bob-reader-token-000004";

const std::string kTokensFile = std::string("# tenants alice and bob\n\n") + kAliceEditor +
                                " alice editor\n" + kAliceReader + "\talice reader\n" + "  " +
                                kBobEditor + " bob editor  \r\n" + kBobReader + " bob reader\n";

std::string write(const fs::path& path, const std::string& text) {
  std::ofstream(path, std::ios::binary) << text;
  fs::permissions(path, fs::perms::owner_read | fs::perms::owner_write);
  return path.string();
}

// The status of `f`, which throws ServiceError (or returns) like the service's layers do.
grpc::StatusCode code_of(const std::function<void()>& f, std::string* message = nullptr) {
  try {
    f();
  } catch (const server::ServiceError& e) {
    if (message) *message = e.what();
    return e.code();
  }
  return grpc::StatusCode::OK;
}

TEST(TokenFile, ParsesTokensTenantsAndRolesSkippingCommentsAndBlankLines) {
  const TokenTable table = TokenTable::parse(kTokensFile);
  EXPECT_EQ(table.size(), 4u);
  const auto caller = [&](const std::string& value) { return table.authenticate({value}); };
  EXPECT_EQ(caller(std::string("Bearer ") + kAliceEditor).tenant, "alice");
  EXPECT_EQ(caller(std::string("Bearer ") + kAliceEditor).role, Role::kEditor);
  EXPECT_EQ(caller(std::string("Bearer ") + kAliceReader).role, Role::kReader);
  EXPECT_EQ(caller(std::string("Bearer ") + kBobEditor).tenant, "bob");  // CRLF, spaces
  EXPECT_EQ(caller(std::string("Bearer ") + kBobReader).role, Role::kReader);
  // The scheme is case-insensitive, and more than one space may follow it (RFC 6750, 9110).
  EXPECT_EQ(caller(std::string("bearer ") + kBobReader).tenant, "bob");
  EXPECT_EQ(caller(std::string("BEARER   ") + kBobReader).tenant, "bob");
}

// A refused file names the line and the problem, and never repeats a field: the line may hold a
// token in any position.
TEST(TokenFile, RefusesMalformedLinesDuplicatesAndUnknownRolesNamingTheLineNotTheToken) {
  const std::string token = "secret-token-that-must-not-leak";
  const std::vector<std::pair<std::string, std::string>> bad = {
      {"# only a comment\n\n", "no tokens"},
      {"", "no tokens"},
      {token + " alice\n", "line 1: expected TOKEN TENANT ROLE, found 2 fields"},
      {"\n" + token + " alice editor extra\n", "line 2: expected TOKEN TENANT ROLE, found 4"},
      {token + " alice admin\n", "line 1: unknown role"},
      {token + " alice Editor\n", "line 1: unknown role"},
      {"alice editor " + token + "\n", "line 1: "},
      {token + " alice editor\n# x\n" + token + " bob reader\n",
       "line 3: the same token as line 1"},
      {"short alice editor\n", "line 1: a token must have 16"},
      {token + " al/ice editor\n", "line 1: a tenant"},
      {token + " " + std::string(65, 't') + " editor\n", "line 1: a tenant"},
      {token + " alice\xc3\xa9 editor\n", "line 1: a control or non-ASCII"},
      {token + std::string(1, '\0') + " alice editor\n", "line 1: a control or non-ASCII"},
      {std::string(2000, 'x') + " alice editor\n", "line 1: a token must have"},
  };
  for (const auto& [text, expected] : bad) {
    std::string message;
    try {
      TokenTable::parse(text);
    } catch (const std::invalid_argument& e) {
      message = e.what();
    }
    EXPECT_NE(message.find(expected), std::string::npos) << "'" << message << "' for " << expected;
    EXPECT_EQ(message.find(token), std::string::npos) << message;
    EXPECT_EQ(message.find("secret"), std::string::npos) << message;
  }
}

// Whatever arrives as authorization is UNAUTHENTICATED unless it is exactly one Bearer value with
// a known token; the message never quotes it.
TEST(TokenFile, HostileAuthorizationValuesAreUnauthenticated) {
  const TokenTable table = TokenTable::parse(kTokensFile);
  const std::string good = std::string("Bearer ") + kAliceEditor;
  const std::vector<std::vector<std::string>> hostile = {
      {},
      {good, good},
      {good, "Bearer nothing-like-it-0000"},
      {std::string("Basic ") + kAliceEditor},
      {kAliceEditor},
      {"Bearer"},
      {"Bearer "},
      {"Bearer    "},
      {"Bearer" + std::string(kAliceEditor)},
      {std::string("Bearer ") + kAliceEditor + " "},
      {std::string("Bearer ") + kAliceEditor + "x"},
      {std::string("Bearer ") + std::string(kAliceEditor).substr(0, 20)},
      {std::string("Bearer ") + kAliceEditor + std::string(1, '\0')},
      {std::string("Bearer ") + "\xff\xfe" + kAliceEditor},
      {"Bearer \xe2\x82\xac\xe2\x82\xac\xe2\x82\xac\xe2\x82\xac\xe2\x82\xac\xe2\x82\xac"},
      {"Bearer " + std::string(1 << 20, 'a')},
      {"Bearer " + std::string(server::kMaxAuthorizationBytes, 'a')},
      {std::string(1 << 20, '\x80')},
      {"Bearer tokén-with-accent-0000"},
  };
  for (const auto& values : hostile) {
    std::vector<std::string_view> views(values.begin(), values.end());
    std::string message;
    EXPECT_EQ(code_of([&] { table.authenticate(views); }, &message),
              grpc::StatusCode::UNAUTHENTICATED)
        << (values.empty() ? "(none)" : values[0].substr(0, 60));
    EXPECT_EQ(message.find(kAliceEditor), std::string::npos) << message;
    EXPECT_LT(message.size(), 400u) << "the message quotes the value";
  }
  EXPECT_EQ(code_of([&] { table.authenticate({good}); }), grpc::StatusCode::OK);
}

// One table says which RPC needs which role; every method of the service has its line (a new
// RPC without one is refused to everyone, so this test names it).
TEST(Roles, EveryMethodOfTheServiceHasARoleAndReadersOnlyRead) {
  const auto* service = v1::UploadRequest::descriptor()->file()->FindServiceByName("Mps");
  ASSERT_NE(service, nullptr);
  const std::set<std::string> writing = {"Upload", "Analyze",   "Edit",       "Delete",
                                         "Revert", "AddPoints", "ErasePoints"};
  for (int i = 0; i < service->method_count(); ++i) {
    const std::string method = service->method(i)->name();
    const auto role = server::required_role(method);
    ASSERT_TRUE(role.has_value()) << method << " has no line in auth.cpp's kRpcRoles";
    EXPECT_EQ(*role, writing.count(method) ? Role::kEditor : Role::kReader) << method;
  }
  EXPECT_FALSE(server::required_role("NoSuchMethod").has_value());
  const server::Access open;  // no tokens: the default tenant's editor
  const Caller caller = open.admit("Delete", {});
  EXPECT_EQ(caller.tenant, server::kDefaultTenant);
  EXPECT_EQ(code_of([&] { open.admit("NoSuchMethod", {}); }), grpc::StatusCode::PERMISSION_DENIED);
  const server::Access tokens(std::make_shared<const TokenTable>(TokenTable::parse(kTokensFile)));
  const std::string reader = std::string("Bearer ") + kBobReader;
  EXPECT_EQ(code_of([&] { tokens.admit("GetInfo", {reader}); }), grpc::StatusCode::OK);
  EXPECT_EQ(code_of([&] { tokens.admit("Edit", {reader}); }), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_EQ(code_of([&] { tokens.admit("Edit", {}); }), grpc::StatusCode::UNAUTHENTICATED);
}

TEST(Listen, OnlyLoopbackHostsCountAsLoopback) {
  for (const char* host : {"127.0.0.1", "127.1.2.3", "localhost", "[::1]", "::1",
                           "::ffff:127.0.0.1", "[::ffff:127.9.9.9]"}) {
    EXPECT_TRUE(server::loopback_host(host)) << host;
  }
  for (const char* host : {"0.0.0.0", "[::]", "::", "", "10.0.0.1", "128.0.0.1", "example.com",
                           "localhost.example.com", "127.0.0.1.example.com", "[::2]",
                           "::ffff:10.0.0.1", "ipv4:127.0.0.1", "[127.0.0.1]x"}) {
    EXPECT_FALSE(server::loopback_host(host)) << host;
  }
}

// Quotas hold per tenant: one tenant at its limits leaves another its own.
TEST(Quotas, HierarchiesAndStreamsCountPerTenant) {
  server::Limits limits;
  limits.max_hierarchies = 1;
  limits.max_concurrent_streams = 2;
  limits.max_follow_streams = 1;
  server::Registry registry(limits);
  const PointSet points = sphere(100);
  const std::string a = registry.add("a", points, "alice");
  std::string message;
  EXPECT_EQ(code_of([&] { registry.add("a2", points, "alice"); }, &message),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_NE(message.find("tenant 'alice'"), std::string::npos) << message;
  const std::string b = registry.add("b", points, "bob");
  EXPECT_EQ(registry.list("alice").size(), 1u);
  EXPECT_EQ(registry.list("alice")[0].id, a);
  EXPECT_EQ(registry.list("bob").size(), 1u);
  EXPECT_EQ(registry.list("bob")[0].id, b);
  EXPECT_TRUE(registry.list("carol").empty());
  EXPECT_EQ(code_of([&] { registry.check_owner(a, "alice"); }), grpc::StatusCode::OK);
  EXPECT_EQ(code_of([&] { registry.check_owner(a, "bob"); }), grpc::StatusCode::NOT_FOUND);

  auto alice1 = registry.acquire_stream(true, "alice");
  EXPECT_EQ(code_of([&] { registry.acquire_stream(true, "alice"); }),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
  auto alice2 = registry.acquire_stream(false, "alice");
  EXPECT_EQ(code_of([&] { registry.acquire_stream(false, "alice"); }),
            grpc::StatusCode::RESOURCE_EXHAUSTED);
  auto bob1 = registry.acquire_stream(true, "bob");
  auto bob2 = registry.acquire_stream(false, "bob");
}

// --- the store: owners persist, and a database from before owners is upgraded in place ------

TEST(StoreOwners, AnOldDatabaseIsUpgradedAndItsHierarchiesBelongToTheDefaultTenant) {
  const fs::path dir = scratch_dir("old-store");
  const std::string path = (dir / "old.db").string();
  const PointSet points = sphere(64);
  {
    // The schema of the store before owners (user_version 0), with one hierarchy in it.
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
    const char* schema =
        "CREATE TABLE counters(name TEXT PRIMARY KEY, value INTEGER NOT NULL);"
        "CREATE TABLE hierarchies(id TEXT PRIMARY KEY, ord INTEGER NOT NULL, name TEXT NOT NULL, "
        "input BLOB NOT NULL);"
        "CREATE TABLE versions(id TEXT NOT NULL, version INTEGER NOT NULL, structure BLOB, "
        "state BLOB NOT NULL, PRIMARY KEY(id, version));"
        "INSERT INTO counters VALUES('last_order', 3);";
    ASSERT_EQ(sqlite3_exec(db, schema, nullptr, nullptr, nullptr), SQLITE_OK);
    const std::string input = wire::encode_points(points, {.precision = wire::Precision::kFloat64});
    sqlite3_stmt* insert = nullptr;
    ASSERT_EQ(sqlite3_prepare_v2(db, "INSERT INTO hierarchies VALUES('h3', 3, 'old', ?)", -1,
                                 &insert, nullptr),
              SQLITE_OK);
    sqlite3_bind_blob(insert, 1, input.data(), int(input.size()), SQLITE_TRANSIENT);
    ASSERT_EQ(sqlite3_step(insert), SQLITE_DONE);
    sqlite3_finalize(insert);
    sqlite3_close(db);
  }
  {
    auto store = server::open_store("sqlite:" + path);
    const auto listed = store->list();
    ASSERT_EQ(listed.size(), 1u);
    EXPECT_EQ(listed[0].id, "h3");
    EXPECT_EQ(listed[0].tenant, server::kDefaultTenant);
    EXPECT_EQ(store->load_input("h3").size(), points.size());
    store->put_input({"h4", "new", 4, 0, "alice"}, points, {});
  }
  {
    auto store = server::open_store("sqlite:" + path);  // opening again changes nothing
    const auto listed = store->list();
    ASSERT_EQ(listed.size(), 2u);
    EXPECT_EQ(listed[0].tenant, server::kDefaultTenant);
    EXPECT_EQ(listed[1].tenant, "alice");
    EXPECT_EQ(store->last_order(), 4u);
    // Schema 3: the hierarchy from before summaries has none, and List reads it once.
    EXPECT_TRUE(listed[0].summary.empty());
    EXPECT_GT(listed[0].stored_bytes, 0u);
    server::Registry registry(server::Limits{}, store.get());
    const auto views = registry.list();
    ASSERT_EQ(views.size(), 1u);
    ASSERT_NE(views[0].input, nullptr);
    EXPECT_EQ(views[0].input->size(), points.size());
  }
  {
    // ... and wrote its summary: the next start lists it without reading it.
    auto store = server::open_store("sqlite:" + path);
    EXPECT_FALSE(store->list()[0].summary.empty());
    server::Registry registry(server::Limits{}, store.get());
    const auto views = registry.list();
    ASSERT_EQ(views.size(), 1u);
    EXPECT_EQ(views[0].input, nullptr);
    EXPECT_EQ(registry.budget().used(), 0u);
    v1::HierarchyInfo info;
    server::fill_info(views[0], &info, false);
    EXPECT_EQ(info.id(), "h3");
    EXPECT_EQ(info.name(), "old");
    EXPECT_EQ(info.input_points(), points.size());
    EXPECT_GT(info.stored_bytes(), 0u);
    EXPECT_TRUE(info.damage().empty());
  }
  {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
    sqlite3_stmt* version = nullptr;
    ASSERT_EQ(sqlite3_prepare_v2(db, "PRAGMA user_version", -1, &version, nullptr), SQLITE_OK);
    ASSERT_EQ(sqlite3_step(version), SQLITE_ROW);
    EXPECT_EQ(sqlite3_column_int(version, 0), 4);  // schema 4: inputs in chunks (issue 29)
    sqlite3_finalize(version);
    sqlite3_close(db);
  }
  // A file of a newer schema is refused, not guessed at.
  sqlite3* db = nullptr;
  ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
  ASSERT_EQ(sqlite3_exec(db, "PRAGMA user_version = 99", nullptr, nullptr, nullptr), SQLITE_OK);
  sqlite3_close(db);
  try {
    server::open_store("sqlite:" + path);
    ADD_FAILURE() << "a schema version 99 was opened";
  } catch (const server::StoreError& e) {
    EXPECT_NE(std::string(e.what()).find("newer"), std::string::npos) << e.what();
  }
  fs::remove_all(dir);
}

// --- certificates ----------------------------------------------------------------------------

bool have_openssl() { return std::system("openssl version >/dev/null 2>&1") == 0; }

// Runs openssl with `args`, quietly; fails the test if it fails.
void openssl(const fs::path& dir, std::vector<std::string> args) {
  args.insert(args.begin(), "/usr/bin/openssl");
  if (!fs::exists(args[0])) args[0] = "openssl";
  Child child(args, (dir / "openssl.out").string(), (dir / "openssl.err").string());
  const int status = child.wait();
  ASSERT_EQ(status, 0) << args[1] << ": " << child.err();
}

// A throwaway PKI: the CA that signs the server's certificate (127.0.0.1 and localhost), another
// CA nobody trusts, a client CA with one client certificate, and a client certificate of the
// untrusted CA.
struct Pki {
  explicit Pki(const fs::path& dir) : dir(dir) {
    fs::create_directories(dir);
    authority("ca");
    authority("other");
    authority("clients");
    leaf("server", "ca",
         "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n");
    leaf("client", "clients", "extendedKeyUsage=clientAuth\n");
    leaf("stranger", "other", "extendedKeyUsage=clientAuth\n");
  }
  std::string pem(const std::string& name) const { return (dir / (name + ".pem")).string(); }
  std::string key(const std::string& name) const { return (dir / (name + ".key")).string(); }

  fs::path dir;
  int serial = 1;

 private:
  void authority(const std::string& name) {
    openssl(dir, {"req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                  "-keyout", key(name), "-out", pem(name), "-days", "2", "-subj",
                  "/CN=mps test " + name, "-addext", "basicConstraints=critical,CA:TRUE", "-addext",
                  "keyUsage=critical,keyCertSign,cRLSign"});
  }
  void leaf(const std::string& name, const std::string& ca, const std::string& extensions) {
    const std::string csr = (dir / (name + ".csr")).string();
    const std::string ext = (dir / (name + ".ext")).string();
    std::ofstream(ext) << extensions;
    openssl(dir, {"req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                  "-keyout", key(name), "-out", csr, "-subj", "/CN=" + name});
    openssl(dir, {"x509", "-req", "-in", csr, "-CA", pem(ca), "-CAkey", key(ca), "-set_serial",
                  std::to_string(++serial), "-days", "2", "-out", pem(name), "-extfile", ext});
  }
};

// --- a real server ---------------------------------------------------------------------------

void deadline(grpc::ClientContext& context, double seconds = 30) {
  context.set_deadline(std::chrono::system_clock::now() +
                       std::chrono::milliseconds(static_cast<long long>(seconds * 1000)));
}

// A context with a deadline and, when `token` is set, its authorization.
void prepare(grpc::ClientContext& context, const char* token) {
  deadline(context);
  if (token != nullptr) context.AddMetadata("authorization", std::string("Bearer ") + token);
}

v1::ErrorInfo error_info_of(const grpc::Status& status) {
  v1::RpcStatus details;
  v1::ErrorInfo info;
  if (details.ParseFromString(status.error_details()) && details.details_size() == 1) {
    details.details(0).UnpackTo(&info);
  }
  return info;
}

// One call of each RPC that names a hierarchy, through a typed stub.
struct NamedCall {
  std::string name;
  std::function<grpc::Status(v1::Mps::Stub&, grpc::ClientContext&, const std::string&)> call;
};

std::vector<NamedCall> calls_naming_a_hierarchy() {
  const auto stream = [](bool follow) {
    return [follow](v1::Mps::Stub& stub, grpc::ClientContext& context, const std::string& id) {
      v1::StreamLevelsRequest request;
      request.set_id(id);
      request.set_follow(follow);
      auto reader = stub.StreamLevels(&context, request);
      v1::StreamLevelsResponse message;
      while (reader->Read(&message)) {
      }
      return reader->Finish();
    };
  };
  const auto edit = [](bool scale) {
    return [scale](v1::Mps::Stub& stub, grpc::ClientContext& context, const std::string& id) {
      v1::EditRequest request;
      request.set_id(id);
      if (scale) {
        request.mutable_band_scaling()->add_factors(2);
      } else {
        request.mutable_affine()->set_level(0);
        Affine3x4 m = identity_affine();
        m(0, 3) = 0.1;
        wire::to_proto(m, request.mutable_affine()->mutable_transform());
      }
      v1::EditResponse response;
      return stub.Edit(&context, request, &response);
    };
  };
  return {
      {"Analyze",
       [](v1::Mps::Stub& stub, grpc::ClientContext& context, const std::string& id) {
         v1::AnalyzeRequest request;
         request.set_id(id);
         request.mutable_options()->set_levels(2);
         request.mutable_options()->set_min_level_points(50);
         auto reader = stub.Analyze(&context, request);
         v1::AnalyzeResponse message;
         while (reader->Read(&message)) {
         }
         return reader->Finish();
       }},
      {"StreamLevels", stream(false)},
      {"StreamLevels(follow)", stream(true)},
      {"Edit(affine)", edit(false)},
      {"Edit(band scaling)", edit(true)},
      {"GetInfo",
       [](v1::Mps::Stub& stub, grpc::ClientContext& context, const std::string& id) {
         v1::GetInfoRequest request;
         request.set_id(id);
         v1::HierarchyInfo response;
         return stub.GetInfo(&context, request, &response);
       }},
      {"ExportLevel",
       [](v1::Mps::Stub& stub, grpc::ClientContext& context, const std::string& id) {
         v1::ExportLevelRequest request;
         request.set_id(id);
         auto reader = stub.ExportLevel(&context, request);
         v1::ExportLevelResponse message;
         while (reader->Read(&message)) {
         }
         return reader->Finish();
       }},
      {"Delete",
       [](v1::Mps::Stub& stub, grpc::ClientContext& context, const std::string& id) {
         v1::DeleteRequest request;
         request.set_id(id);
         v1::DeleteResponse response;
         return stub.Delete(&context, request, &response);
       }},
  };
}

// "\x41" for bytes outside printable ASCII, for failure messages.
std::string printable_bytes(const std::string& bytes) {
  std::string out;
  char hex[8];
  for (const unsigned char c : bytes) {
    if (c >= ' ' && c <= '~') {
      out += char(c);
    } else {
      std::snprintf(hex, sizeof hex, "\\x%02x", c);
      out += hex;
    }
  }
  return out;
}

// One gRPC call in HTTP/2 frames written here (HPACK literals, no Huffman), so that headers gRPC's
// own client would refuse to send reach the server: a request with an empty message, then every
// byte the server sends back until it ends the stream or 5 s pass.
std::string raw_grpc_call(int port, const std::string& path,
                          const std::vector<std::pair<std::string, std::string>>& headers) {
  const auto frame = [](std::uint8_t type, std::uint8_t flags, std::uint32_t stream,
                        const std::string& payload) {
    std::string f;
    for (const int shift : {16, 8, 0}) f += char((payload.size() >> shift) & 0xff);
    f += char(type);
    f += char(flags);
    for (const int shift : {24, 16, 8, 0}) f += char((stream >> shift) & 0xff);
    return f + payload;
  };
  const auto string_literal = [](const std::string& s) {  // 7-bit prefixed length, H = 0
    std::string out;
    std::size_t n = s.size();
    if (n < 127) {
      out += char(n);
    } else {
      out += char(127);
      for (n -= 127; n >= 128; n >>= 7) out += char(0x80 | (n & 0x7f));
      out += char(n);
    }
    return out + s;
  };
  std::vector<std::pair<std::string, std::string>> all = {
      {":method", "POST"},
      {":scheme", "http"},
      {":path", path},
      {":authority", "127.0.0.1:" + std::to_string(port)},
      {"content-type", "application/grpc"},
      {"te", "trailers"}};
  all.insert(all.end(), headers.begin(), headers.end());
  std::string block;
  for (const auto& [name, value] : all) {
    block += '\0';  // a literal header field without indexing, with a literal name
    block += string_literal(name) + string_literal(value);
  }
  std::string request = "PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
  request += frame(0x4, 0, 0, "");                      // SETTINGS
  request += frame(0x1, 0x4, 1, block);                 // HEADERS, END_HEADERS
  request += frame(0x0, 0x1, 1, std::string(5, '\0'));  // DATA: an empty message, END_STREAM

  const int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in address{};
  address.sin_family = AF_INET;
  address.sin_port = htons(std::uint16_t(port));
  address.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  std::string reply;
  if (connect(fd, reinterpret_cast<sockaddr*>(&address), sizeof address) == 0 &&
      send(fd, request.data(), request.size(), MSG_NOSIGNAL) == ssize_t(request.size())) {
    timeval timeout{0, 100'000};
    setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &timeout, sizeof timeout);
    // Until the status's value has come (its name and two digits: a read can end anywhere in
    // the frame), or the server hangs up; 60 s holds on a loaded machine.
    const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(60);
    const auto has_status = [&] {
      const std::size_t at = reply.find("grpc-status");
      return at != std::string::npos && reply.size() >= at + std::strlen("grpc-status") + 3;
    };
    char buffer[4096];
    while (std::chrono::steady_clock::now() < end && !has_status()) {
      const ssize_t n = recv(fd, buffer, sizeof buffer, 0);
      if (n == 0) break;
      if (n > 0) reply.append(buffer, std::size_t(n));
    }
    // Whatever trails the status (its message) comes in the same frame or the next read.
    const ssize_t n = recv(fd, buffer, sizeof buffer, 0);
    if (n > 0) reply.append(buffer, std::size_t(n));
  }
  close(fd);
  return reply;
}

// mps-server with the four tokens above (alice and bob, an editor and a reader each).
class Secured : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = scratch_dir(::testing::UnitTest::GetInstance()->current_test_info()->name());
    tokens_ = write(dir_ / "tokens", kTokensFile);
  }
  void TearDown() override {
    stub_.reset();
    channel_.reset();
    if (server_) {
      EXPECT_EQ(server_->stop(), 0) << "the server did not stop cleanly";
    }
    server_.reset();
    std::error_code ignored;
    if (!dir_.empty()) fs::remove_all(dir_, ignored);
  }
  void start(std::vector<std::string> extra = {},
             std::shared_ptr<grpc::ChannelCredentials> credentials = nullptr) {
    extra.insert(extra.begin(), {"--tokens", tokens_});
    server_ = std::make_unique<Server>(dir_, extra);
    channel_ = grpc::CreateChannel(server_->address(),
                                   credentials ? credentials : grpc::InsecureChannelCredentials());
    stub_ = v1::Mps::NewStub(channel_);
  }
  // The CLI against the server, with `options` before the subcommand.
  Client cli(std::vector<std::string> options = {}) const {
    return Client(*server_, dir_, std::move(options));
  }

  grpc::Status upload(const char* token, std::string* id, std::size_t side = 30) {
    grpc::ClientContext context;
    prepare(context, token);
    v1::UploadResponse response;
    auto writer = stub_->Upload(&context, &response);
    const std::string payload =
        wire::encode_points(height_field(side, 0.1), {.precision = wire::Precision::kFloat64});
    v1::UploadRequest header;
    header.mutable_header()->set_name("field");
    header.mutable_header()->set_total_bytes(payload.size());
    writer->Write(header);
    v1::UploadRequest chunk;
    chunk.set_chunk(payload);
    writer->Write(chunk);
    writer->WritesDone();
    const grpc::Status status = writer->Finish();
    if (id != nullptr) *id = response.id();
    return status;
  }
  // Uploads and analyses (two levels) as `token`; returns the id.
  std::string prepared(const char* token) {
    std::string id;
    const grpc::Status up = upload(token, &id);
    EXPECT_TRUE(up.ok()) << up.error_message();
    for (const NamedCall& c : calls_naming_a_hierarchy()) {
      if (c.name != "Analyze") continue;
      grpc::ClientContext context;
      prepare(context, token);
      const grpc::Status analysed = c.call(*stub_, context, id);
      EXPECT_TRUE(analysed.ok()) << analysed.error_message();
    }
    return id;
  }
  grpc::Status call(const std::string& name, const char* token, const std::string& id) {
    for (const NamedCall& c : calls_naming_a_hierarchy()) {
      if (c.name != name) continue;
      grpc::ClientContext context;
      prepare(context, token);
      return c.call(*stub_, context, id);
    }
    ADD_FAILURE() << "no call " << name;
    return grpc::Status::CANCELLED;
  }
  std::vector<std::string> listed(const char* token) {
    grpc::ClientContext context;
    prepare(context, token);
    v1::ListResponse response;
    const grpc::Status status = stub_->List(&context, v1::ListRequest{}, &response);
    EXPECT_TRUE(status.ok()) << status.error_message();
    std::vector<std::string> ids;
    for (const auto& h : response.hierarchies()) ids.push_back(h.id());
    return ids;
  }
  // A unary call of `method` of any service with a raw request, metadata as given.
  grpc::Status generic(const std::string& method, const std::string& request_bytes,
                       const std::vector<std::pair<std::string, std::string>>& metadata = {},
                       std::string* response_bytes = nullptr) {
    grpc::GenericStub stub(channel_);
    grpc::ClientContext context;
    deadline(context);
    for (const auto& [key, value] : metadata) context.AddMetadata(key, value);
    grpc::Slice slice(request_bytes);
    grpc::ByteBuffer request(&slice, 1);
    grpc::ByteBuffer response;
    std::promise<grpc::Status> done;
    stub.UnaryCall(&context, method, grpc::StubOptions(), &request, &response,
                   [&](grpc::Status s) { done.set_value(std::move(s)); });
    const grpc::Status status = done.get_future().get();
    if (response_bytes != nullptr) {
      std::vector<grpc::Slice> slices;
      response_bytes->clear();
      if (response.Dump(&slices).ok()) {
        for (const auto& s : slices)
          response_bytes->append(reinterpret_cast<const char*>(s.begin()), s.size());
      }
    }
    return status;
  }

  fs::path dir_;
  std::string tokens_;
  std::unique_ptr<Server> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::Mps::Stub> stub_;
};

// Every method of mps.v1.Mps, called with an empty request and no token, answers
// UNAUTHENTICATED with its ErrorInfo: a handler that forgot the check would answer otherwise.
TEST_F(Secured, EveryMethodAnswersUnauthenticatedWithoutAToken) {
  start();
  const auto* service = v1::UploadRequest::descriptor()->file()->FindServiceByName("Mps");
  for (int i = 0; i < service->method_count(); ++i) {
    const std::string method = "/mps.v1.Mps/" + service->method(i)->name();
    const grpc::Status status = generic(method, "");
    EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAUTHENTICATED)
        << method << ": " << status.error_message();
    EXPECT_EQ(error_info_of(status).reason(), v1::ErrorInfo::AUTHENTICATION_REQUIRED) << method;
  }
}

// Missing, garbage, wrong-scheme, doubled, huge and non-ASCII authorization: UNAUTHENTICATED
// each time (or, past gRPC's own header limit, a refusal by gRPC), and the server serves the
// next caller as before.
TEST_F(Secured, HostileAuthorizationHeadersAnswerUnauthenticated) {
  start();
  const std::string list = "/mps.v1.Mps/List";
  const std::string good = std::string("Bearer ") + kAliceReader;
  using Metadata = std::vector<std::pair<std::string, std::string>>;
  const std::vector<std::pair<std::string, Metadata>> hostile = {
      {"none", {}},
      {"garbage", {{"authorization", "garbage"}}},
      {"basic", {{"authorization", std::string("Basic ") + kAliceReader}}},
      {"bare token", {{"authorization", kAliceReader}}},
      {"unknown token", {{"authorization", "Bearer not-a-token-of-this-server"}}},
      {"empty bearer", {{"authorization", "Bearer "}}},
      {"two values", {{"authorization", good}, {"authorization", good}}},
      {"5 KiB", {{"authorization", "Bearer " + std::string(5 << 10, 'a')}}},
      {"binary header", {{"authorization-bin", good}}},
  };
  for (const auto& [what, metadata] : hostile) {
    const grpc::Status status = generic(list, "", metadata);
    EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAUTHENTICATED)
        << what << ": " << status.error_message();
    EXPECT_EQ(status.error_message().find(kAliceReader), std::string::npos) << what;
  }
  // Headers up to the server's 64 KiB reach it and are refused as above; past that, gRPC
  // itself answers RESOURCE_EXHAUSTED before any handler runs. The server lives on either way.
  const grpc::Status large =
      generic(list, "", {{"authorization", "Bearer " + std::string(60 << 10, 'a')}});
  EXPECT_EQ(large.error_code(), grpc::StatusCode::UNAUTHENTICATED) << large.error_message();
  const grpc::Status huge =
      generic(list, "", {{"authorization", "Bearer " + std::string(1 << 20, 'a')}});
  EXPECT_EQ(huge.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << huge.error_message();
  // gRPC's client refuses to send non-ASCII in a text header (it aborts), so those go by hand,
  // in HTTP/2 frames of our own.
  const std::string port = server_->address().substr(server_->address().rfind(':') + 1);
  for (const std::string& value :
       {std::string("Bearer tok\xc3\xa9n-0000000000"),
        std::string("Bearer \xff\xfe\x80\x01\x7f") + kAliceReader, std::string(200, '\xe9')}) {
    const std::string reply = raw_grpc_call(std::stoi(port), list, {{"authorization", value}});
    EXPECT_NE(reply.find("grpc-status\x02"
                         "16"),
              std::string::npos)
        << "no UNAUTHENTICATED in " << printable_bytes(reply);
  }
  EXPECT_EQ(generic(list, "", {{"authorization", good}}).error_code(), grpc::StatusCode::OK);
}

// A reader is refused every RPC that writes, before the request is read, and served the rest;
// what it tried leaves the hierarchy as it was.
TEST_F(Secured, AReaderIsDeniedEveryWritingRpcAndServedTheReadingOnes) {
  start();
  const std::string id = prepared(kAliceEditor);
  const auto denied = [&](const grpc::Status& status, const std::string& what) {
    EXPECT_EQ(status.error_code(), grpc::StatusCode::PERMISSION_DENIED)
        << what << ": " << status.error_message();
    EXPECT_EQ(error_info_of(status).reason(), v1::ErrorInfo::ROLE_NOT_PERMITTED) << what;
  };
  denied(upload(kAliceReader, nullptr), "Upload");
  for (const char* name : {"Analyze", "Edit(affine)", "Edit(band scaling)", "Delete"}) {
    denied(call(name, kAliceReader, id), name);
  }
  for (const char* name : {"GetInfo", "StreamLevels", "ExportLevel"}) {
    const grpc::Status status = call(name, kAliceReader, id);
    EXPECT_TRUE(status.ok()) << name << ": " << status.error_message();
  }
  EXPECT_EQ(listed(kAliceReader), std::vector<std::string>{id});
  grpc::ClientContext context;
  prepare(context, kAliceReader);
  v1::GetInfoRequest request;
  request.set_id(id);
  v1::HierarchyInfo info;
  ASSERT_TRUE(stub_->GetInfo(&context, request, &info).ok());
  EXPECT_EQ(info.version(), 1u);
  // The editor of the same tenant may do all of it.
  EXPECT_TRUE(call("Edit(band scaling)", kAliceEditor, id).ok());
}

// Tenant x every RPC x someone else's id: NOT_FOUND, the very answer an id never issued gets
// (message and ErrorInfo, up to the id itself), and List shows each tenant its own alone.
TEST_F(Secured, AnotherTenantsHierarchyIsNotFoundExactlyAsAnUnknownId) {
  start();
  const std::string alices = prepared(kAliceEditor);
  const std::string bobs = prepared(kBobEditor);
  const std::string unknown = "h" + std::to_string(1000 + std::stoi(bobs.substr(1)));
  const auto normalized = [](std::string message, const std::string& id) {
    for (std::size_t at; (at = message.find(id)) != std::string::npos;)
      message.replace(at, id.size(), "ID");
    return message;
  };
  struct Probe {
    const char* token;
    const std::string* foreign;
  };
  for (const Probe probe : {Probe{kBobEditor, &alices}, Probe{kBobReader, &alices},
                            Probe{kAliceEditor, &bobs}, Probe{kAliceReader, &bobs}}) {
    const bool reader = probe.token == kBobReader || probe.token == kAliceReader;
    for (const NamedCall& c : calls_naming_a_hierarchy()) {
      const std::optional<Role> role = server::required_role(c.name.substr(0, c.name.find('(')));
      if (reader && role == Role::kEditor) continue;  // PERMISSION_DENIED first, whatever the id
      const grpc::Status foreign = call(c.name, probe.token, *probe.foreign);
      const grpc::Status never = call(c.name, probe.token, unknown);
      const std::string what = c.name + " as " + probe.token;
      EXPECT_EQ(foreign.error_code(), grpc::StatusCode::NOT_FOUND)
          << what << ": " << foreign.error_message();
      EXPECT_EQ(never.error_code(), grpc::StatusCode::NOT_FOUND) << what;
      EXPECT_EQ(normalized(foreign.error_message(), *probe.foreign),
                normalized(never.error_message(), unknown))
          << what;
      const v1::ErrorInfo a = error_info_of(foreign), b = error_info_of(never);
      EXPECT_EQ(a.reason(), v1::ErrorInfo::HIERARCHY_NOT_FOUND) << what;
      EXPECT_EQ(a.reason(), b.reason()) << what;
      EXPECT_EQ(a.id(), *probe.foreign) << what;
      EXPECT_EQ(a.current_version(), b.current_version()) << what;
      EXPECT_EQ(a.limit(), b.limit()) << what;
    }
  }
  EXPECT_EQ(listed(kAliceReader), std::vector<std::string>{alices});
  EXPECT_EQ(listed(kBobReader), std::vector<std::string>{bobs});
  // Nothing of that touched either hierarchy.
  for (const auto& [token, id] : {std::pair{kAliceReader, alices}, std::pair{kBobReader, bobs}}) {
    grpc::ClientContext context;
    prepare(context, token);
    v1::GetInfoRequest request;
    request.set_id(id);
    v1::HierarchyInfo info;
    ASSERT_TRUE(stub_->GetInfo(&context, request, &info).ok());
    EXPECT_EQ(info.version(), 1u) << id;
  }
}

// --max-hierarchies holds per tenant: alice at her limit leaves bob his.
TEST_F(Secured, TheHierarchyLimitHoldsPerTenant) {
  start({"--max-hierarchies", "1"});
  std::string id;
  ASSERT_TRUE(upload(kAliceEditor, &id).ok());
  const grpc::Status full = upload(kAliceEditor, nullptr);
  EXPECT_EQ(full.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << full.error_message();
  EXPECT_EQ(error_info_of(full).limit(), "max-hierarchies");
  EXPECT_TRUE(upload(kBobEditor, nullptr).ok());
}

// Health and reflection answer without a token.
TEST_F(Secured, HealthAndReflectionAnswerWithoutAToken) {
  start();
  auto health = grpc::health::v1::Health::NewStub(channel_);
  for (const std::string service : {"", "mps.v1.Mps"}) {
    grpc::ClientContext context;
    deadline(context);
    grpc::health::v1::HealthCheckRequest request;
    request.set_service(service);
    grpc::health::v1::HealthCheckResponse response;
    const grpc::Status status = health->Check(&context, request, &response);
    ASSERT_TRUE(status.ok()) << status.error_message();
    EXPECT_EQ(response.status(), grpc::health::v1::HealthCheckResponse::SERVING);
  }
  // ServerReflectionRequest{list_services: ""} (field 7) by hand; the reply names mps.v1.Mps.
  std::string reply;
  const grpc::Status status =
      generic("/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
              std::string("\x3a\x00", 2), {}, &reply);
  ASSERT_TRUE(status.ok()) << status.error_code() << " " << status.error_message();
  EXPECT_NE(reply.find("mps.v1.Mps"), std::string::npos);
  EXPECT_TRUE(cli().ok({"health"})["serving"].boolean());
}

// The CLI sends --token, or $MPS_TOKEN; without one it exits with UNAUTHENTICATED, and a reader's
// upload with PERMISSION_DENIED.
TEST_F(Secured, TheCliSendsTheTokenFromTheFlagOrTheEnvironment) {
  start();
  const std::string model = (dir_ / "m.ply").string();
  Client plain = cli();
  plain.ok({"generate", "--shape", "bumps", "--points", "800", "--out", model});
  Result r = plain.run({"list"});
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("UNAUTHENTICATED"), std::string::npos) << r.err;
  r = cli({"--token", kAliceReader}).run({"upload", model});
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("PERMISSION_DENIED"), std::string::npos) << r.err;
  const std::string id = cli({"--token", kAliceEditor}).ok({"upload", model})["id"].str();
  cli({"--token", kAliceEditor}).ok({"analyze", id, "--levels", "2", "--min-points", "50"});
  // $MPS_TOKEN, and --token wins over it.
  setenv("MPS_TOKEN", kAliceReader, 1);
  const JsonValue list = cli().ok({"list"});
  EXPECT_EQ(list["hierarchies"].size(), 1u);
  r = cli().run({"scale", id, "--factors", "1,2"});
  EXPECT_NE(r.err.find("PERMISSION_DENIED"), std::string::npos) << r.err;
  EXPECT_EQ(cli({"--token", kBobReader}).ok({"list"})["hierarchies"].size(), 0u);
  r = cli({"--token", kBobReader}).run({"info", id});
  EXPECT_NE(r.err.find("NOT_FOUND"), std::string::npos) << r.err;
  unsetenv("MPS_TOKEN");
  r = cli({"--token", "has space in it"}).run({"list"});
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.err.find("printable ASCII"), std::string::npos) << r.err;
}

// --- starting the server ---------------------------------------------------------------------

struct Started {
  bool listened = false;  ///< said "listening on", and was then stopped with SIGTERM
  int status = -1;        ///< the exit status
  std::string out, err;
};
// Runs mps-server with `args` until it exits or says it listens (then SIGTERM).
Started run_server(const fs::path& dir, const std::vector<std::string>& args) {
  std::vector<std::string> argv = {MPS_SERVER_BIN};
  const std::vector<std::string> own = test::with_own_store(args);
  argv.insert(argv.end(), own.begin(), own.end());
  Child child(argv, (dir / "start.out").string(), (dir / "start.err").string());
  Started s;
  const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(20);
  while (s.status == -1 && std::chrono::steady_clock::now() < end) {
    if (child.out().find("listening on") != std::string::npos) {
      s.listened = true;
      child.signal(SIGTERM);
      s.status = child.wait_for(std::chrono::seconds(10));
      break;
    }
    s.status = child.wait_for(std::chrono::milliseconds(20));
  }
  s.out = child.out();
  s.err = child.err();
  return s;
}

// Without --tokens, a non-loopback address is refused in one line on stderr, exit 2, unless
// --insecure-no-auth; with tokens (or on loopback) the server listens.
TEST(ServerStart, RefusesANonLoopbackAddressWithoutTokens) {
  const fs::path dir = scratch_dir("non-loopback");
  for (const char* listen : {"0.0.0.0:0", "[::]:0", "localhost.example.com:0"}) {
    const Started s = run_server(dir, {"--listen", listen});
    EXPECT_FALSE(s.listened) << listen;
    EXPECT_EQ(s.status, 2) << listen;
    // One line: the refusal (the in-memory notice comes later, so it is not there).
    EXPECT_EQ(std::count(s.err.begin(), s.err.end(), '\n'), 1) << s.err;
    EXPECT_NE(s.err.find("--insecure-no-auth"), std::string::npos) << s.err;
    EXPECT_NE(s.err.find("--tokens"), std::string::npos) << s.err;
  }
  const Started insecure = run_server(dir, {"--listen", "0.0.0.0:0", "--insecure-no-auth"});
  EXPECT_TRUE(insecure.listened) << insecure.err;
  EXPECT_EQ(insecure.status, 0);
  const std::string tokens = write(dir / "tokens", kTokensFile);
  const Started tokened = run_server(dir, {"--listen", "0.0.0.0:0", "--tokens", tokens});
  EXPECT_TRUE(tokened.listened) << tokened.err;
  EXPECT_EQ(tokened.status, 0);
  // Tokens sent in plaintext beyond loopback: served, with a warning.
  EXPECT_NE(tokened.err.find("unencrypted"), std::string::npos) << tokened.err;
  // The two flags contradict each other.
  const Started both = run_server(dir, {"--tokens", tokens, "--insecure-no-auth"});
  EXPECT_FALSE(both.listened);
  EXPECT_EQ(both.status, 2) << both.err;
  fs::remove_all(dir);
}

// A tokens file that does not parse stops the server at start: exit 2, the line named, the token
// never printed.
TEST(ServerStart, RefusesAMalformedTokensFile) {
  const fs::path dir = scratch_dir("bad-tokens");
  const std::string secret = "a-secret-that-stays-secret";
  const std::vector<std::pair<std::string, std::string>> bad = {
      {secret + " alice editor\n" + secret + " bob reader\n", "line 2: the same token as line 1"},
      {"# header\n" + secret + " alice owner\n", "line 2: unknown role"},
      {secret + " alice\n", "line 1: expected TOKEN TENANT ROLE"},
      {"\n\n# nothing\n", "no tokens"},
  };
  for (const auto& [text, expected] : bad) {
    const std::string file = write(dir / "tokens", text);
    const Started s = run_server(dir, {"--listen", "127.0.0.1:0", "--tokens", file});
    EXPECT_FALSE(s.listened) << expected;
    EXPECT_EQ(s.status, 2) << expected;
    EXPECT_NE(s.err.find(expected), std::string::npos) << s.err;
    EXPECT_EQ(s.err.find(secret), std::string::npos) << s.err;
  }
  const Started missing =
      run_server(dir, {"--listen", "127.0.0.1:0", "--tokens", (dir / "absent").string()});
  EXPECT_EQ(missing.status, 2);
  EXPECT_NE(missing.err.find("cannot read"), std::string::npos) << missing.err;
  fs::remove_all(dir);
}

// --- TLS -------------------------------------------------------------------------------------

class Tls : public Secured {
 protected:
  void SetUp() override {
    if (!have_openssl()) GTEST_SKIP() << "openssl is not installed";
    Secured::SetUp();
    pki_ = std::make_unique<Pki>(dir_ / "pki");
  }
  std::shared_ptr<grpc::ChannelCredentials> trusting(const std::string& ca,
                                                     const std::string& client = "") const {
    grpc::SslCredentialsOptions options;
    options.pem_root_certs = slurp(pki_->pem(ca));
    if (!client.empty()) {
      options.pem_cert_chain = slurp(pki_->pem(client));
      options.pem_private_key = slurp(pki_->key(client));
    }
    return grpc::SslCredentials(options);
  }
  std::vector<std::string> server_tls() const {
    return {"--tls-cert", pki_->pem("server"), "--tls-key", pki_->key("server")};
  }
  std::unique_ptr<Pki> pki_;
};

TEST(ServerStart, RefusesUnusableTlsFiles) {
  if (!have_openssl()) GTEST_SKIP() << "openssl is not installed";
  const fs::path dir = scratch_dir("bad-tls");
  fs::create_directories(dir / "pki");
  const Pki pki(dir / "pki");
  const std::vector<std::pair<std::vector<std::string>, std::string>> bad = {
      {{"--tls-cert", pki.pem("server"), "--tls-key", pki.key("client")}, "is not the key of"},
      {{"--tls-cert", pki.key("server"), "--tls-key", pki.key("server")}, "no PEM certificate"},
      {{"--tls-cert", pki.pem("server"), "--tls-key", pki.pem("server")}, "no unencrypted PEM"},
      {{"--tls-cert", pki.pem("server")}, "--tls-key"},
      {{"--tls-client-ca", pki.pem("clients")}, "--tls-cert"},
      {{"--tls-cert", pki.pem("server"), "--tls-key", pki.key("server"), "--tls-client-ca",
        pki.key("clients")},
       "no PEM certificate"},
      {{"--tls-cert", (dir / "absent.pem").string(), "--tls-key", pki.key("server")}, "absent"},
  };
  for (const auto& [flags, expected] : bad) {
    std::vector<std::string> args = {"--listen", "127.0.0.1:0"};
    args.insert(args.end(), flags.begin(), flags.end());
    const Started s = run_server(dir, args);
    EXPECT_FALSE(s.listened) << expected;
    EXPECT_EQ(s.status, 2) << expected << ": " << s.err;
    EXPECT_NE(s.err.find(expected), std::string::npos) << s.err;
  }
  fs::remove_all(dir);
}

// TLS with the test CA: the CLI and a stub reach the server with that CA, and fail cleanly (an
// error line, UNAVAILABLE) in plaintext, with another CA, or with the system's roots.
TEST_F(Tls, ServesTlsThatVerifiesWithTheTestCaOnly) {
  start(server_tls(), trusting("ca"));
  EXPECT_TRUE(cli({"--ca", pki_->pem("ca")}).ok({"health"})["serving"].boolean());
  const std::string model = (dir_ / "m.ply").string();
  Client editor = cli({"--ca", pki_->pem("ca"), "--token", kAliceEditor});
  editor.ok({"generate", "--shape", "bumps", "--points", "800", "--out", model});
  const std::string id = editor.ok({"upload", model})["id"].str();
  EXPECT_EQ(listed(kAliceReader), std::vector<std::string>{id});
  for (const std::vector<std::string>& options :
       {std::vector<std::string>{"--token", kAliceEditor},
        std::vector<std::string>{"--ca", pki_->pem("other"), "--token", kAliceEditor},
        std::vector<std::string>{"--tls", "--token", kAliceEditor}}) {
    std::vector<std::string> args = options;
    args.insert(args.begin(), {"--timeout", "5"});
    const Result r = cli(args).run({"list"});
    EXPECT_EQ(r.code, 1) << options[0];
    EXPECT_NE(r.err.find("mps: error: UNAVAILABLE"), std::string::npos) << options[0] << r.err;
  }
}

// Mutual TLS: a client without a certificate, or with one the client CA did not sign, is refused
// in the handshake; with its certificate it is served (and still needs its token).
TEST_F(Tls, MutualTlsRefusesAClientWithoutATrustedCertificate) {
  std::vector<std::string> flags = server_tls();
  flags.insert(flags.end(), {"--tls-client-ca", pki_->pem("clients")});
  start(flags, trusting("ca", "client"));
  const std::vector<std::string> verified = {
      "--ca", pki_->pem("ca"), "--cert", pki_->pem("client"), "--key", pki_->key("client")};
  std::vector<std::string> with_token = verified;
  with_token.insert(with_token.end(), {"--token", kBobReader});
  EXPECT_EQ(cli(with_token).ok({"list"})["hierarchies"].size(), 0u);
  Result r = cli(verified).run({"list"});
  EXPECT_NE(r.err.find("UNAUTHENTICATED"), std::string::npos) << r.err;
  for (const std::vector<std::string>& options :
       {std::vector<std::string>{"--ca", pki_->pem("ca")},
        std::vector<std::string>{"--ca", pki_->pem("ca"), "--cert", pki_->pem("stranger"), "--key",
                                 pki_->key("stranger")}}) {
    std::vector<std::string> args = {"--timeout", "5", "--token", kBobReader};
    args.insert(args.end(), options.begin(), options.end());
    r = cli(args).run({"list"});
    EXPECT_EQ(r.code, 1) << options.size();
    EXPECT_NE(r.err.find("mps: error: UNAVAILABLE"), std::string::npos) << r.err;
  }
  // The stub with the client certificate is served.
  EXPECT_TRUE(listed(kBobReader).empty());
}

// --- owners across a restart -----------------------------------------------------------------

// With --store sqlite:, each hierarchy keeps its owner through a restart: List is still filtered
// and another tenant's id still NOT_FOUND.
TEST_F(Secured, OwnersSurviveARestartWithTheSqliteStore) {
  const std::vector<std::string> store = {"--store", "sqlite:" + (dir_ / "mps.db").string()};
  start(store);
  const std::string alices = prepared(kAliceEditor);
  std::string bobs;
  ASSERT_TRUE(upload(kBobEditor, &bobs).ok());
  EXPECT_EQ(server_->stop(), 0);
  server_.reset();
  start(store);
  EXPECT_EQ(listed(kAliceReader), std::vector<std::string>{alices});
  EXPECT_EQ(listed(kBobReader), std::vector<std::string>{bobs});
  EXPECT_EQ(call("GetInfo", kBobReader, alices).error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_EQ(call("Delete", kBobEditor, alices).error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_TRUE(call("StreamLevels", kAliceReader, alices).ok());
  EXPECT_EQ(listed(kAliceReader), std::vector<std::string>{alices});
}

// The byte quota of each tenant (--max-tenant-mb), counted from what the store keeps: alice fills
// hers and is refused with the quota named, nothing written; bob still uploads; a delete frees
// room; after a restart on the same store the quota holds as before.
TEST_F(Secured, ATenantsByteQuotaRefusesItsWritesAloneAndHoldsAfterARestart) {
  const std::vector<std::string> flags = {"--store", "sqlite:" + (dir_ / "mps.db").string(),
                                          "--max-tenant-mb", "1"};
  start(flags);
  const auto stored = [&](const char* token) {
    grpc::ClientContext context;
    prepare(context, token);
    v1::ListResponse response;
    EXPECT_TRUE(stub_->List(&context, v1::ListRequest{}, &response).ok());
    std::uint64_t bytes = 0;
    for (const auto& h : response.hierarchies()) bytes += h.stored_bytes();
    return bytes;
  };
  // Height fields of 60 x 60 points: about 170 KB each, losslessly.
  std::vector<std::string> alices;
  grpc::Status refused;
  for (int i = 0; i < 16 && refused.ok(); ++i) {
    std::string id;
    refused = upload(kAliceEditor, &id, 60);
    if (refused.ok()) alices.push_back(id);
  }
  ASSERT_EQ(refused.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << refused.error_message();
  ASSERT_GE(alices.size(), 2u);
  std::cerr << "alice's quota of 1 MiB took " << alices.size()
            << " uploads: " << refused.error_message() << "\n";
  EXPECT_NE(refused.error_message().find("tenant 'alice'"), std::string::npos);
  EXPECT_NE(refused.error_message().find("--max-tenant-mb"), std::string::npos);
  EXPECT_EQ(error_info_of(refused).limit(), "max-tenant-mb");
  EXPECT_EQ(error_info_of(refused).limit_value(), 1u);
  // Nothing of the refused upload is kept, and what is kept is within the quota.
  EXPECT_EQ(listed(kAliceReader), alices);
  const std::uint64_t full = stored(kAliceReader);
  EXPECT_LE(full, std::uint64_t(1) << 20);
  EXPECT_GT(full + full / alices.size(), std::uint64_t(1) << 20);

  // Another tenant's quota is its own.
  std::string bobs;
  ASSERT_TRUE(upload(kBobEditor, &bobs, 60).ok());
  // A delete frees its bytes: one more upload fits, and then no more.
  ASSERT_TRUE(call("Delete", kAliceEditor, alices.back()).ok());
  alices.pop_back();
  std::string again;
  ASSERT_TRUE(upload(kAliceEditor, &again, 60).ok());
  alices.push_back(again);
  EXPECT_EQ(upload(kAliceEditor, nullptr, 60).error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_EQ(stored(kAliceReader), full);

  // After a restart the store's records are counted again: the same answers.
  EXPECT_EQ(server_->stop(), 0);
  server_.reset();
  start(flags);
  EXPECT_EQ(stored(kAliceReader), full);
  EXPECT_EQ(upload(kAliceEditor, nullptr, 60).error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_EQ(listed(kAliceReader), alices);
  EXPECT_TRUE(upload(kBobEditor, nullptr, 60).ok());
}

}  // namespace
}  // namespace mps::test
